//! Training the verifier from recorded rollouts and keeping it on disk: encoder φ on nominal
//! observations, world model Ψ on nominal windows, span statistics on held-out successes, risk
//! head R on nominal : natural : perturbed episodes (2 : 1 : 1), each frozen in turn. The
//! bundle folder holds one safetensors file per model and `monitor.json` (configs, versions).

use std::path::Path;

use anyhow::{Context, Result};
use checkvla_obs::{Trajectory, TrajectoryLabel};
use checkvla_verifier::config::VerifierConfig;
use checkvla_verifier::discrepancy::SpanStats;
use checkvla_verifier::encoder::Encoder;
use checkvla_verifier::monitor::{MonitorModels, MonitorVariant};
use checkvla_verifier::onset::OnsetRule;
use checkvla_verifier::risk_head::RiskHead;
use checkvla_verifier::train::{
    fit_span_stats, risk_episodes, train_encoder, train_risk_head, train_world_model,
    EncoderTrainConfig, Progress, RiskTrainConfig, TrainReport, WorldModelTrainConfig,
};
use checkvla_verifier::world_model::WorldModel;
use serde::{Deserialize, Serialize};

/// Sizes and steps of the three trainers plus the variant being trained.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VerifierTrainConfig {
    pub variant: MonitorVariant,
    pub encoder: EncoderTrainConfig,
    pub world_model: WorldModelTrainConfig,
    pub risk_head: RiskTrainConfig,
}

impl VerifierTrainConfig {
    /// Tiny sizes for tests and the smoke preset.
    pub fn tiny() -> Self {
        VerifierTrainConfig {
            variant: MonitorVariant::Full,
            encoder: EncoderTrainConfig::tiny(),
            world_model: WorldModelTrainConfig::tiny(),
            risk_head: RiskTrainConfig::tiny(),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct VerifierTrainReport {
    pub encoder: TrainReport,
    pub world_model: TrainReport,
    pub risk_head: TrainReport,
    pub n_nominal: usize,
    pub n_natural: usize,
    pub n_perturbed: usize,
    pub n_heldout: usize,
}

/// The nominal successes among `train`: what φ and Ψ learn from.
pub fn nominal_successes(train: &[Trajectory]) -> Result<Vec<Trajectory>> {
    let nominal: Vec<Trajectory> = train
        .iter()
        .filter(|t| t.success && matches!(t.label, TrajectoryLabel::Nominal))
        .cloned()
        .collect();
    if nominal.is_empty() {
        anyhow::bail!("no nominal successes among {} rollouts: the policy must succeed sometimes to train the verifier", train.len());
    }
    Ok(nominal)
}

/// Ψ's training configuration under `cfg`'s variant: action-shuffled pairs for the
/// action-shuffled control, no action input for the observation-only one.
pub fn world_model_config(cfg: &VerifierTrainConfig) -> WorldModelTrainConfig {
    let mut wm_cfg = cfg.world_model.clone();
    wm_cfg.shuffle_actions = cfg.variant == MonitorVariant::ActionShuffled;
    if cfg.variant == MonitorVariant::ObservationOnly {
        wm_cfg.model.conditioning = checkvla_verifier::world_model::Conditioning::ObservationOnly;
    }
    wm_cfg
}

/// With φ and Ψ trained and frozen: span statistics on `heldout`'s successes (on the nominal
/// successes of `train` when there are none), then R on every class of `train` (a window of
/// one tick for the instantaneous variant). Returns the validated bundle, R's report and the
/// number of held-out successes used.
#[allow(clippy::too_many_arguments)]
pub fn complete_monitor(
    encoder: Encoder,
    world_model: WorldModel,
    train: &[Trajectory],
    heldout: &[Trajectory],
    memory: Option<&[Vec<Vec<f32>>]>,
    verifier: &VerifierConfig,
    chunk_len: usize,
    cfg: &VerifierTrainConfig,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<(MonitorModels, TrainReport, usize)> {
    let mut models = MonitorModels {
        encoder,
        world_model,
        span_stats: None,
        risk_head: None,
        verifier: verifier.clone(),
        chunk_len,
        variant: cfg.variant,
    };
    let held: Vec<Trajectory> = heldout.iter().filter(|t| t.success).cloned().collect();
    let fallback;
    let span_source: &[Trajectory] = if held.is_empty() {
        fallback = nominal_successes(train)?;
        &fallback
    } else {
        &held
    };
    models.span_stats = Some(fit_span_stats(&models, span_source)?);
    let episodes = risk_episodes(&models, train, memory, &cfg.risk_head.onset)?;
    let mut risk_cfg = cfg.risk_head.clone();
    risk_cfg.model.memory_dim = memory
        .and_then(|m| m.iter().flatten().next())
        .map_or(0, |m| m.len());
    if cfg.variant == MonitorVariant::Instantaneous {
        risk_cfg.model.window = 1;
    }
    let (risk_head, risk_rep) = train_risk_head(&episodes, &risk_cfg, progress)?;
    models.risk_head = Some(risk_head);
    models.validate()?;
    Ok((models, risk_rep, held.len()))
}

/// Train φ, Ψ, span statistics and R. `train` holds every class of rollout; `heldout` holds
/// nominal successes not used for Ψ (the span statistics are fitted on them); `memory` holds
/// m(ρ_t) per tick of every `train` trajectory (R then reads it; None: R ignores memory).
/// `checkvla train encoder | world-model | risk-head` run the same three steps one at a time.
pub fn train_verifier(
    train: &[Trajectory],
    heldout: &[Trajectory],
    memory: Option<&[Vec<Vec<f32>>]>,
    verifier: &VerifierConfig,
    chunk_len: usize,
    cfg: &VerifierTrainConfig,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<(MonitorModels, VerifierTrainReport)> {
    let nominal = nominal_successes(train)?;
    let (encoder, enc_rep) = train_encoder(&nominal, &cfg.encoder, progress)?;
    let (world_model, wm_rep) =
        train_world_model(&nominal, &encoder, &world_model_config(cfg), progress)?;
    let (models, risk_rep, n_heldout) = complete_monitor(
        encoder,
        world_model,
        train,
        heldout,
        memory,
        verifier,
        chunk_len,
        cfg,
        progress,
    )?;
    let count = |f: fn(&TrajectoryLabel) -> bool| train.iter().filter(|t| f(&t.label)).count();
    let report = VerifierTrainReport {
        encoder: enc_rep,
        world_model: wm_rep,
        risk_head: risk_rep,
        n_nominal: nominal.len(),
        n_natural: count(|l| matches!(l, TrajectoryLabel::NaturalFailure { .. })),
        n_perturbed: count(|l| matches!(l, TrajectoryLabel::Perturbed { .. })),
        n_heldout,
    };
    Ok((models, report))
}

/// `monitor.json` of a bundle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BundleManifest {
    pub format_version: u32,
    pub variant: MonitorVariant,
    pub verifier: VerifierConfig,
    pub chunk_len: usize,
    pub span_stats: SpanStats,
    /// content hashes of the three checkpoints
    pub encoder_version: String,
    pub world_model_version: String,
    pub risk_head_version: String,
}

pub const BUNDLE_FORMAT_VERSION: u32 = 1;

/// Write the monitor's models into `dir`.
pub fn save_bundle(models: &MonitorModels, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let risk = models
        .risk_head
        .as_ref()
        .context("the monitor has no risk head yet")?;
    let spans = models
        .span_stats
        .clone()
        .context("the monitor has no span statistics yet")?;
    let write = |name: &str, bytes: Vec<u8>| -> Result<String> {
        let path = dir.join(name);
        std::fs::write(&path, &bytes).with_context(|| format!("writing {}", path.display()))?;
        Ok(checkvla_nn::content_hash(&bytes))
    };
    let encoder_version = write("encoder.safetensors", models.encoder.to_bytes())?;
    let world_model_version = write("world_model.safetensors", models.world_model.to_bytes())?;
    let risk_head_version = write("risk_head.safetensors", risk.to_bytes())?;
    let manifest = BundleManifest {
        format_version: BUNDLE_FORMAT_VERSION,
        variant: models.variant,
        verifier: models.verifier.clone(),
        chunk_len: models.chunk_len,
        span_stats: spans,
        encoder_version,
        world_model_version,
        risk_head_version,
    };
    std::fs::write(
        dir.join("monitor.json"),
        serde_json::to_string_pretty(&manifest)?,
    )?;
    Ok(())
}

/// Load a bundle; refuses checkpoints whose content no longer matches the manifest.
pub fn load_bundle(dir: &Path) -> Result<MonitorModels> {
    let mpath = dir.join("monitor.json");
    let text = std::fs::read_to_string(&mpath).with_context(|| {
        format!(
            "reading {} (train the verifier with `checkvla train`)",
            mpath.display()
        )
    })?;
    let m: BundleManifest = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a monitor manifest", mpath.display()))?;
    if m.format_version != BUNDLE_FORMAT_VERSION {
        anyhow::bail!(
            "{}: bundle format {} is not {BUNDLE_FORMAT_VERSION}; retrain",
            mpath.display(),
            m.format_version
        );
    }
    let read = |name: &str, want: &str| -> Result<Vec<u8>> {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let got = checkvla_nn::content_hash(&bytes);
        if got != want {
            anyhow::bail!("{} has content hash {got}, the manifest expects {want}: the bundle is mixed up, retrain", path.display());
        }
        Ok(bytes)
    };
    let encoder = Encoder::from_bytes(&read("encoder.safetensors", &m.encoder_version)?)?;
    let world_model =
        WorldModel::from_bytes(&read("world_model.safetensors", &m.world_model_version)?)?;
    let risk_head = RiskHead::from_bytes(&read("risk_head.safetensors", &m.risk_head_version)?)?;
    let models = MonitorModels {
        encoder,
        world_model,
        span_stats: Some(m.span_stats),
        risk_head: Some(risk_head),
        verifier: m.verifier,
        chunk_len: m.chunk_len,
        variant: m.variant,
    };
    models.validate()?;
    Ok(models)
}

/// The onset rule the metrics use (the same one the risk head trains with).
pub fn onset_rule(cfg: &VerifierTrainConfig) -> OnsetRule {
    cfg.risk_head.onset.clone()
}

#[cfg(test)]
mod tests {
    use super::*;
    use checkvla_verifier::world_model::Conditioning;

    #[test]
    fn the_controls_world_model_configurations_follow_the_variant() {
        let cfg = |variant| VerifierTrainConfig {
            variant,
            ..VerifierTrainConfig::tiny()
        };
        let full = world_model_config(&cfg(MonitorVariant::Full));
        assert!(!full.shuffle_actions);
        assert_eq!(
            full.model.conditioning,
            cfg(MonitorVariant::Full).world_model.model.conditioning
        );
        assert_ne!(full.model.conditioning, Conditioning::ObservationOnly);
        let shuffled = world_model_config(&cfg(MonitorVariant::ActionShuffled));
        assert!(shuffled.shuffle_actions);
        assert_eq!(shuffled.model.conditioning, full.model.conditioning);
        let obs_only = world_model_config(&cfg(MonitorVariant::ObservationOnly));
        assert!(!obs_only.shuffle_actions);
        assert_eq!(obs_only.model.conditioning, Conditioning::ObservationOnly);
    }
}
