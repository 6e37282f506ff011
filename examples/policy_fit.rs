//! Diagnostic: how well a policy checkpoint reproduces its demonstrations' chunks.
//! `cargo run --release --example policy_fit -- ASSETS_DIR DEMOS_DIR TASK`
use checkvla::experiments::assets::AssetPaths;
use checkvla_policy::{BankTokens, CheckVlaPolicy, ChunkRequest, PolicyRuntimeConfig};
use rand::SeedableRng;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let paths = AssetPaths::new(std::path::Path::new(&a[1]));
    let (ckpt, _) = checkvla::experiments::assets::load_policy(&paths)?;
    let demos = checkvla::dataset::read_task(std::path::Path::new(&a[2]), &a[3])?;
    let mut pol = CheckVlaPolicy::new(ckpt, PolicyRuntimeConfig::default())?;
    let h = pol.config().horizon;
    let m = pol.config().action_dim;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut se = vec![0.0f64; m];
    let mut se0 = vec![0.0f64; m];
    let mut net_se = vec![0.0f64; m];
    let mut n = 0usize;
    let mut net0 = vec![0.0f64; m];
    let mut chunks = 0usize;
    for d in demos.iter().take(10) {
        let len = d.actions.len();
        for t in (0..len).step_by(25) {
            // windows with noise-burst ticks are not training targets (and are unpredictable)
            if !d.window_on_label(t as u64, h as u64) {
                continue;
            }
            let s = pol.sample(
                &d.observations[t],
                &BankTokens::empty(),
                &ChunkRequest::unguided(10),
                0,
                &mut rng,
            )?;
            for hh in 0..h {
                let r = &d.actions[(t + hh).min(len - 1)];
                for c in 0..m {
                    let e = (s.actions[hh * m + c] - r[c]) as f64;
                    se[c] += e * e;
                    se0[c] += (r[c] as f64).powi(2);
                }
            }
            // net command over the whole chunk (where the chunk ends up): insensitive to a
            // pulse arriving a few ticks early or late
            for c in 0..m {
                let (mut sp, mut sr) = (0.0f64, 0.0f64);
                for hh in 0..h {
                    sp += s.actions[hh * m + c] as f64;
                    sr += d.actions[(t + hh).min(len - 1)][c] as f64;
                }
                net_se[c] += (sp - sr).powi(2);
                net0[c] += sr * sr;
            }
            chunks += 1;
            n += h;
            if t == 0 {
                println!(
                    "demo seed {} kitchen {} len {len}",
                    d.episode_seed, d.kitchen_seed
                );
                for hh in [0usize, 10, 20, 40] {
                    let r = &d.actions[hh.min(len - 1)];
                    println!(
                        "  h{hh:02} policy {:?}",
                        &s.actions[hh * m..hh * m + m]
                            .iter()
                            .map(|x| (x * 100.0).round() / 100.0)
                            .collect::<Vec<_>>()
                    );
                    println!(
                        "      expert {:?}",
                        r.iter()
                            .map(|x| (x * 100.0).round() / 100.0)
                            .collect::<Vec<_>>()
                    );
                }
            }
        }
    }
    for c in 0..m {
        println!(
            "ch{c}: rmse {:.3}  rms(expert) {:.3}   chunk sum: rmse {:.2}  rms(expert) {:.2}",
            (se[c] / n as f64).sqrt(),
            (se0[c] / n as f64).sqrt(),
            (net_se[c] / chunks.max(1) as f64).sqrt(),
            (net0[c] / chunks.max(1) as f64).sqrt()
        );
    }
    Ok(())
}
