//! Diagnostic: what the paper's regular-transition guidance does to a chunk, paired on the same
//! observation, bank and noise. Episodes run as `checkvla evaluate` runs them (open loop, the
//! guidance on). At every regular chunk boundary the policy is also asked for the unguided
//! chunk (no reference, no prefix, zero weights) from a copy of the call's noise stream; the
//! guided chunk is executed. Printed per channel group: how far the guided chunk's commands
//! have taken the hand target (end-effector dx, dy, dz) and the base (forward, lateral)
//! beyond where the unguided chunk's take them, by chunk position 5, 10, 25 and 49: the RMS
//! over boundaries and the mean of the offset's component along the last executed command.
//!
//! `cargo run --release --example transition_offset -- EPISODES [ASSETS] TASK...`
//! (`GUIDANCE_ON_POSITIONS=1` mixes on the running sums, `[policy] guidance_on_positions`)
use std::sync::Arc;

use anyhow::Context;
use checkvla::experiments::assets::AssetPaths;
use checkvla::experiments::episode::{run_in_env, Recording};
use checkvla::experiments::run::Models;
use checkvla::kitchen::layout::Split;
use checkvla::kitchen::world::KitchenWorld;
use checkvla_control::toy::ScriptedMonitor;
use checkvla_control::{BoxError, Chunk, ChunkPolicy, ExecutionMode, RequestKind, SampleRequest};
use checkvla_memory::KeyframeBank;
use checkvla_obs::{action, Observation};
use rand_chacha::ChaCha8Rng;

/// Chunk positions the offsets are read at.
const AT: [usize; 4] = [5, 10, 25, 49];

/// The policy, also drawing the unguided chunk at every regular boundary.
struct Paired<P> {
    inner: P,
    /// per boundary: (guided chunk, unguided chunk, last executed action)
    pairs: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>,
}

impl<P: ChunkPolicy<Observation>> ChunkPolicy<Observation> for Paired<P> {
    fn features(&mut self, obs: &Observation, out: &mut Vec<f32>) -> Result<(), BoxError> {
        self.inner.features(obs, out)
    }
    fn token_dim(&self) -> usize {
        self.inner.token_dim()
    }
    fn commit(
        &mut self,
        obs: &Observation,
        bank: &KeyframeBank,
        request: &SampleRequest,
        rng: &mut ChaCha8Rng,
    ) -> Result<Chunk, BoxError> {
        if request.kind != RequestKind::RegularTransition || request.reference_len == 0 {
            return self.inner.commit(obs, bank, request, rng);
        }
        let m = request.action_dim;
        let unguided = SampleRequest {
            reference: Vec::new(),
            reference_len: 0,
            prefix_len: 0,
            weights: vec![0.0; request.horizon * m],
            ..request.clone()
        };
        let mut copy = rng.clone();
        let u = self.inner.commit(obs, bank, &unguided, &mut copy)?;
        let g = self.inner.commit(obs, bank, request, rng)?;
        self.pairs.push((
            g.as_slice().to_vec(),
            u.as_slice().to_vec(),
            request.reference[..m].to_vec(),
        ));
        Ok(g)
    }
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let usage = "arguments: EPISODES [ASSETS] TASK...";
    let n: usize = a.get(1).context(usage)?.parse().context(usage)?;
    let (assets, tasks) = match a.get(2) {
        Some(p) if std::path::Path::new(p).is_dir() => (p.clone(), &a[3..]),
        _ => ("assets".to_string(), &a[2..]),
    };
    // `GUIDANCE_ON_POSITIONS=1`: the mix on running sums ([policy] guidance_on_positions)
    let mut settings = checkvla::settings::Settings::default();
    settings.policy.guidance_on_positions = std::env::var_os("GUIDANCE_ON_POSITIONS").is_some();
    let models = Models::load(
        &AssetPaths::new(assets.as_ref()),
        ExecutionMode::OpenLoop,
        &settings,
    )?;
    let groups: [(&str, [usize; 3], [f32; 3]); 2] = [
        ("hand target", [3, 4, 5], [action::EE_STEP_M; 3]),
        (
            "base",
            [0, 1, 1],
            [
                action::BASE_LIN_MPS * action::DT_S,
                action::BASE_LIN_MPS * action::DT_S,
                0.0,
            ],
        ),
    ];
    println!("task | group | boundaries | RMS offset (cm) at h = {AT:?} | mean along the last command (cm)");
    for task in tasks {
        let specs = checkvla::experiments::run::episode_specs(
            task,
            ExecutionMode::OpenLoop,
            n,
            0,
            None,
            Split::Test,
        )?;
        let mut pairs = Vec::new();
        for spec in &specs {
            let world = Arc::new(KitchenWorld::build(spec.kitchen_seed)?);
            let mut policy = Paired {
                inner: models.new_policy(),
                pairs: Vec::new(),
            };
            let mut monitor = ScriptedMonitor::new([], 0.0);
            run_in_env(
                &world,
                spec,
                &settings,
                &mut policy,
                &mut monitor,
                Recording::default(),
            )?;
            pairs.extend(policy.pairs);
        }
        let m = action::DIM;
        for (name, ch, scale) in &groups {
            let mut sq = [0.0f64; AT.len()];
            let mut along = [0.0f64; AT.len()];
            for (g, u, last) in &pairs {
                let mut off = [0.0f64; 3];
                let mut k = 0;
                for h in 0..=AT[AT.len() - 1] {
                    for i in 0..3 {
                        off[i] += ((g[h * m + ch[i]] - u[h * m + ch[i]]) * scale[i]) as f64;
                    }
                    if h == AT[k] {
                        sq[k] += off.iter().map(|x| x * x).sum::<f64>();
                        let dir: Vec<f64> =
                            (0..3).map(|i| (last[ch[i]] * scale[i]) as f64).collect();
                        let norm = dir.iter().map(|x| x * x).sum::<f64>().sqrt();
                        if norm > 1e-9 {
                            along[k] += (0..3).map(|i| off[i] * dir[i]).sum::<f64>() / norm;
                        }
                        k += 1;
                    }
                }
            }
            let cnt = pairs.len().max(1) as f64;
            let rms: Vec<String> = sq
                .iter()
                .map(|s| format!("{:.1}", 100.0 * (s / cnt).sqrt()))
                .collect();
            let al: Vec<String> = along
                .iter()
                .map(|s| format!("{:+.1}", 100.0 * s / cnt))
                .collect();
            println!(
                "{task} | {name} | {} | {} | {}",
                pairs.len(),
                rms.join(" / "),
                al.join(" / ")
            );
        }
    }
    Ok(())
}
