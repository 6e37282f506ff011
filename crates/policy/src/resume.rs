//! What a policy training run needs to continue from the start of a round, bit for bit as if
//! it had never stopped: the weights, the AdamW moments and step count, the EMA of the weights,
//! the step, the loss history and the random generator's position. A round begins by
//! recomputing the demonstrations' features from the current weights and drawing its samples
//! from the generator, so nothing else carries over from one round to the next.
//!
//! The state carries a fingerprint of what the run was started with (the training
//! configuration without the thread count, the demonstrations' identities and actions, the
//! initial checkpoint, the generator's state at entry), and a run refuses a state with another
//! fingerprint. Serialised as `CVLATRN2`, a little-endian u64 header length, a JSON header,
//! then the f32 weights, first moments, second moments and (if any) EMA, the f64 loss
//! history and the f32 per-channel loss history (`CVLATRN1`, the format before the
//! per-channel history, is refused by name). Like the rest of the crate it does no IO: the
//! caller stores the bytes.

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use checkvla_obs::Trajectory;

use crate::checkpoint::PolicyCheckpoint;
use crate::config::PolicyTrainConfig;
use crate::train::LossHistory;
use crate::PolicyError;

const MAGIC: &[u8; 8] = b"CVLATRN2";
/// The format before the per-channel loss history.
const MAGIC_V1: &[u8; 8] = b"CVLATRN1";

/// A training run saved at the start of a round (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct TrainState {
    pub(crate) header: Header,
    pub(crate) values: Vec<f32>,
    pub(crate) m: Vec<f32>,
    pub(crate) v: Vec<f32>,
    pub(crate) ema: Option<Vec<f32>>,
    pub(crate) history: LossHistory,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Header {
    pub fingerprint: String,
    pub step: usize,
    pub refresh_s: f64,
    pub adam_t: u64,
    pub rng: RngState,
    pub n_params: usize,
    pub ema: bool,
    pub history_len: usize,
    /// action channels per step of the per-channel history
    pub channels: usize,
}

/// A ChaCha8 generator's exact position.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    /// u128 word position, as a decimal string (JSON numbers stop at 2^53)
    pub word_pos: String,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> RngState {
        RngState {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub fn restore(&self) -> Result<ChaCha8Rng, PolicyError> {
        use rand::SeedableRng;
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|_| bad(format!("generator position `{}`", self.word_pos)))?;
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

fn bad(why: String) -> PolicyError {
    PolicyError::Resume(format!("unreadable training state: {why}"))
}

impl TrainState {
    /// The step the run continues from.
    pub fn step(&self) -> usize {
        self.header.step
    }

    /// Wall seconds spent preparing rounds before the state was saved.
    pub fn refresh_s(&self) -> f64 {
        self.header.refresh_s
    }

    pub fn fingerprint(&self) -> &str {
        &self.header.fingerprint
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let header = serde_json::to_vec(&self.header).expect("header serialises");
        let floats = self.values.len() + self.m.len() + self.v.len();
        let floats = floats + self.ema.as_ref().map_or(0, Vec::len);
        let floats = floats + self.history.channel_loss.len();
        let mut out = Vec::with_capacity(16 + header.len() + 4 * floats + 8 * self.history.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        for x in self.values.iter().chain(&self.m).chain(&self.v) {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in self.ema.iter().flatten() {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in &self.history.loss {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in &self.history.channel_loss {
            out.extend_from_slice(&x.to_le_bytes());
        }
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<TrainState, PolicyError> {
        if bytes.len() >= 8 && &bytes[..8] == MAGIC_V1 {
            return Err(bad(
                "it was written by an earlier checkvla, before the per-channel loss history".into(),
            ));
        }
        if bytes.len() < 16 || &bytes[..8] != MAGIC {
            return Err(bad("not a checkvla policy training state".into()));
        }
        let hlen = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
        let rest = &bytes[16..];
        if hlen > rest.len() {
            return Err(bad(format!(
                "header of {hlen} bytes, {} follow",
                rest.len()
            )));
        }
        let header: Header =
            serde_json::from_slice(&rest[..hlen]).map_err(|e| bad(format!("header: {e}")))?;
        let body = &rest[hlen..];
        let n = header.n_params;
        let arrays = if header.ema { 4 } else { 3 };
        let want = n
            .checked_mul(4 * arrays)
            .and_then(|b| b.checked_add(header.history_len.checked_mul(8)?))
            .and_then(|b| {
                b.checked_add(
                    header
                        .history_len
                        .checked_mul(header.channels)?
                        .checked_mul(4)?,
                )
            });
        if want != Some(body.len()) {
            return Err(bad(format!(
                "{} bytes of tensors and history, the header describes {}",
                body.len(),
                want.map_or("more than fit in memory".to_string(), |w| w.to_string())
            )));
        }
        let f32s = |k: usize| -> Vec<f32> {
            body[4 * n * k..4 * n * (k + 1)]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let (values, m, v) = (f32s(0), f32s(1), f32s(2));
        let ema = header.ema.then(|| f32s(3));
        let (loss, channel_loss) = body[4 * n * arrays..].split_at(8 * header.history_len);
        let history = LossHistory {
            loss: loss
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            channels: header.channels,
            channel_loss: channel_loss
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        };
        Ok(TrainState {
            header,
            values,
            m,
            v,
            ema,
            history,
        })
    }
}

/// The fingerprint of a training run: what it was started with, except the thread count (the
/// results do not depend on it).
pub(crate) fn fingerprint(
    demos: &[Trajectory],
    cfg: &PolicyTrainConfig,
    init: Option<&PolicyCheckpoint>,
    rng: &ChaCha8Rng,
) -> String {
    let mut c = cfg.clone();
    c.threads = 0;
    let mut bytes = serde_json::to_vec(&c).expect("config serialises");
    bytes.extend_from_slice(&serde_json::to_vec(&RngState::of(rng)).expect("state serialises"));
    if let Some(i) = init {
        bytes.extend_from_slice(i.to_bytes().1.as_bytes());
    }
    for d in demos {
        bytes.extend_from_slice(d.task.as_bytes());
        for x in [
            d.kitchen_seed,
            d.episode_seed,
            d.observations.len() as u64,
            d.actions.len() as u64,
        ] {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        for x in d.actions.iter().flatten() {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
    }
    checkvla_nn::content_hash(&bytes)
}
