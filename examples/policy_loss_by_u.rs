//! Diagnostic: a policy checkpoint's flow-matching loss on demonstrations, split by flow time
//! u (u = 0 is pure noise, where the loss measures how well the chunk is predicted from the
//! observation; u → 1 is nearly clean). Empty keyframe banks; windows with noise-burst ticks
//! skipped as in training.
//! A second line per task splits the u < 0.1 loss by the window's start tick (25-tick buckets,
//! sample counts in brackets): which phase of a demonstration the observation fails to pin down.
//! A third line splits the u < 0.1 error by action channel: each channel's squared error of
//! the clean chunk the network implies (x̂ = y + (1 − u) v), in the flow model's space (after
//! the checkpoint's running sums and anchors), over the channel's spread around the mean chunk
//! of the same windows (the error of a policy that ignores the observation): 0 is a perfect
//! fit, 1 no better than the mean chunk. The velocity loss averages all channels, so one
//! channel that is fitted poorly hides among constant ones.
//! `cargo run --release --example policy_loss_by_u -- ASSETS_DIR DEMOS_DIR TASK [TASK...]`
//! reads each task's first 12 demonstrations, or 12 from index `LOSS_SKIP` (an environment
//! variable): with `collect --demos 140 --kitchens 140` the demonstrations from 70 on are in
//! kitchens a policy collected with the default 70 has not seen.
use checkvla::experiments::assets::AssetPaths;
use checkvla_policy::encode::{chunk_anchor, encode_observation};
use checkvla_policy::model::FlowTarget;
use checkvla_policy::{chunk_target, BankTokens};
use rand::Rng;
use rand::SeedableRng;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&AssetPaths::new(a[1].as_ref()))?;
    let model = ckpt.model()?;
    let cfg = model.cfg.clone();
    let (h, m) = (cfg.horizon, cfg.action_dim);
    let p = ckpt.store.params();
    let mut acts = model.acts::<f32>(64);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    const BINS: usize = 10;
    for task in &a[3..] {
        let demos = checkvla::dataset::read_task(std::path::Path::new(&a[2]), task)?;
        let mut sum = [0.0f64; BINS];
        let mut n = [0usize; BINS];
        // u < 0.1 loss by the window's start tick, 25-tick buckets
        let mut by_tick: std::collections::BTreeMap<usize, (f64, usize)> = Default::default();
        let skip: usize = std::env::var("LOSS_SKIP")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        // u < 0.1: per-channel clean-chunk squared error, and the targets for their spread
        let mut channel_err = vec![0.0f64; m];
        let mut targets: Vec<Vec<f32>> = Vec::new();
        for d in demos.iter().skip(skip).take(12) {
            let len = d.actions.len().min(d.observations.len());
            let normed: Vec<Vec<f32>> = d.actions[..len]
                .iter()
                .map(|x| {
                    let mut x = x.clone();
                    ckpt.normalizer.normalize(&mut x);
                    x
                })
                .collect();
            for t in (0..len).step_by(7) {
                if !d.window_on_label(t as u64, h as u64) {
                    continue;
                }
                let inputs = encode_observation(&cfg, &d.observations[t])?;
                let mut target = chunk_target(&normed, t, h, m);
                ckpt.normalizer
                    .to_model(&mut target, chunk_anchor(&cfg, &d.observations[t]));
                for (b, (s, c)) in sum.iter_mut().zip(n.iter_mut()).enumerate() {
                    let u = (b as f32 + rng.gen_range(0.0f32..1.0)) / BINS as f32;
                    let noise: Vec<f32> = (0..h * m).map(|_| normal(&mut rng)).collect();
                    let ft = FlowTarget {
                        actions: &target,
                        noise: &noise,
                        u,
                        clean_rows: 0,
                        weight: 1.0,
                    };
                    let l =
                        model.flow_loss(&p, None, &mut acts, &inputs, &BankTokens::empty(), &ft)?;
                    *s += l;
                    *c += 1;
                    if b == 0 {
                        let x = FlowTarget {
                            weight: (1.0 - u).max(0.05).powi(2),
                            ..ft
                        };
                        model.flow_loss_by_channel(
                            &p,
                            None,
                            &mut acts,
                            &inputs,
                            &BankTokens::empty(),
                            &[x],
                            Some(&mut channel_err),
                        )?;
                        targets.push(target.clone());
                        let e = by_tick.entry(t / 25).or_default();
                        e.0 += l;
                        e.1 += 1;
                    }
                }
            }
        }
        let all: f64 = sum.iter().sum::<f64>() / n.iter().sum::<usize>().max(1) as f64;
        let bins: Vec<String> = sum
            .iter()
            .zip(&n)
            .map(|(s, &c)| format!("{:.3}", s / c.max(1) as f64))
            .collect();
        println!("{task:<28} mean {all:.3}  by u decile: {}", bins.join(" "));
        let ticks: Vec<String> = by_tick
            .iter()
            .map(|(k, (s, c))| format!("{}-{}: {:.2} ({c})", 25 * k, 25 * k + 24, s / *c as f64))
            .collect();
        println!(
            "{:<28} u < 0.1 by window start tick: {}",
            "",
            ticks.join(", ")
        );
        // each channel's spread around the mean chunk (per position) of the same windows
        let nw = targets.len().max(1) as f64;
        let mut spread = vec![0.0f64; m];
        for i in 0..h * m {
            let mean = targets.iter().map(|t| t[i] as f64).sum::<f64>() / nw;
            spread[i % m] += targets
                .iter()
                .map(|t| (t[i] as f64 - mean).powi(2))
                .sum::<f64>()
                / (nw * h as f64);
        }
        let names = checkvla_obs::action::NAMES;
        let per: Vec<String> = (0..m)
            .map(|c| {
                let name = names.get(c).copied().unwrap_or("?");
                let (e, sp) = (channel_err[c] / nw, spread[c]);
                format!("{name} {e:.3}/{sp:.3}={:.2}", e / sp.max(1e-9))
            })
            .collect();
        println!(
            "{:<28} u < 0.1 clean-chunk error / spread per channel ({} windows): {}",
            "",
            targets.len(),
            per.join(", ")
        );
    }
    Ok(())
}

/// Standard normal by Box-Muller.
fn normal(rng: &mut impl Rng) -> f32 {
    let (u1, u2): (f64, f64) = (rng.gen_range(f64::EPSILON..1.0), rng.gen());
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}
