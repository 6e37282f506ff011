//! Diagnostic: how much each expert's velocity field depends on the observation. For pairs of
//! observations of one demonstration, the same flow state y and time u, the RMS difference of
//! the predicted velocity per expert against the RMS of the velocity itself, and the RMS of the
//! flow-matching target difference (what a perfect model would show).
//! `cargo run --release --example policy_sensitivity -- ASSETS_DIR DEMOS_DIR TASK`
use checkvla::experiments::assets::AssetPaths;
use checkvla_policy::encode::encode_observation;
use checkvla_policy::{chunk_target, BankTokens};
use rand::Rng;
use rand::SeedableRng;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&AssetPaths::new(a[1].as_ref()))?;
    let demos = checkvla::dataset::read_task(std::path::Path::new(&a[2]), &a[3])?;
    let model = ckpt.model()?;
    let cfg = model.cfg.clone();
    let (h, m) = (cfg.horizon, cfg.action_dim);
    let p = ckpt.store.params();
    let mut acts = model.acts::<f32>(64);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mob = cfg.mobility_channels;
    let mut sums = [[0.0f64; 4]; 2]; // per expert: dv², v², dtarget², n
    for d in demos.iter().take(8) {
        let len = d.actions.len().min(d.observations.len());
        let normed: Vec<Vec<f32>> = d
            .actions
            .iter()
            .map(|x| {
                let mut x = x.clone();
                ckpt.normalizer.normalize(&mut x);
                x
            })
            .collect();
        for t in (0..len.saturating_sub(40)).step_by(20) {
            let t2 = t + 40;
            let y: Vec<f32> = (0..h * m).map(|_| rng.gen_range(-1.7f32..1.7)).collect();
            let u = 0.5f32;
            let mut vs = Vec::new();
            for &tt in &[t, t2] {
                let inputs = encode_observation(&cfg, &d.observations[tt])?;
                model.prefix_forward(&p, &mut acts.prefix, &inputs, &BankTokens::empty())?;
                let mut v = vec![0.0f32; h * m];
                let checkvla_policy::model::ModelActs { prefix, expert, .. } = &mut acts;
                model.expert_forward(&p, prefix, expert, &inputs.proprio, &y, u, &mut v);
                vs.push(v);
            }
            let ta = chunk_target(&normed, t, h, m);
            let tb = chunk_target(&normed, t2, h, m);
            for i in 0..h * m {
                let e = if i % m < mob { 0 } else { 1 };
                let dv = (vs[0][i] - vs[1][i]) as f64;
                sums[e][0] += dv * dv;
                sums[e][1] += (vs[0][i] as f64).powi(2);
                // target A − ε with y = u A + (1 − u) ε: v* = (A − y) / (1 − u)
                let dt = ((ta[i] - tb[i]) / (1.0 - u)) as f64;
                sums[e][2] += dt * dt;
                sums[e][3] += 1.0;
            }
        }
    }
    for (e, name) in ["mobility", "manipulation"].iter().enumerate() {
        let n = sums[e][3].max(1.0);
        println!(
            "{name:<13} rms Δv between observations 40 ticks apart {:.3}, rms v {:.3}, rms Δ(ideal v) {:.3}",
            (sums[e][0] / n).sqrt(),
            (sums[e][1] / n).sqrt(),
            (sums[e][2] / n).sqrt()
        );
    }
    Ok(())
}
