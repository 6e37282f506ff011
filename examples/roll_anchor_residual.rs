//! Diagnostic for `[policy.model] roll_anchor_reach_m`: how much of the wrist roll's commands
//! the roll anchor explains on expert demonstrations, before any training. For every window
//! of H ticks whose first observation gets a roll anchor (`encode::roll_anchor`), the RMS
//! over the window's ticks of the roll command (channel 7, environment units) plain and less
//! the anchor path's (`normalize::RollAnchor::path_commands`), and the window's summed turn
//! (rad) plain and less the anchor's. Windows are split into those in which the expert turns
//! the wrist (summed turn above 0.1 rad) and the rest. `VERBOSE=1` prints every turning window.
//!
//! `cargo run --release --example roll_anchor_residual -- DEMOS REACH_M TASK...`
use anyhow::Context;
use checkvla_obs::action::ROLL_STEP_RAD;
use checkvla_policy::encode::roll_anchor;
use checkvla_policy::PolicyConfig;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let usage = "usage: roll_anchor_residual DEMOS REACH_M TASK...";
    anyhow::ensure!(a.len() >= 4, "{usage}");
    let reach: f32 = a[2].parse().context(usage)?;
    let cfg = PolicyConfig {
        roll_anchor_reach_m: reach,
        proprio_dim: 64,
        ..Default::default()
    };
    cfg.validate()?;
    let spec = cfg.roll_anchor().context("the reach must be > 0")?;
    let h = cfg.horizon;
    let verbose = std::env::var_os("VERBOSE").is_some();
    println!("reach {reach} m; windows whose start has a roll anchor: RMS per tick of the roll command plain -> anchored; RMS of the window's summed turn (rad) plain -> anchored");
    println!(
        "task | windows | anchored | turning: n, per tick, summed | still: n, per tick, summed"
    );
    for task in &a[3..] {
        let demos = checkvla::dataset::read_task(std::path::Path::new(&a[1]), task)?;
        anyhow::ensure!(!demos.is_empty(), "{}: no demonstrations of {task}", a[1]);
        let (mut windows, mut anchored) = (0usize, 0usize);
        // turning, still: (n, per-tick squares plain, anchored, ticks, summed squares plain, anchored)
        let mut acc = [[0.0f64; 6]; 2];
        for d in &demos {
            let n = d.observations.len().min(d.actions.len());
            for t in 0..n {
                windows += 1;
                let Some(turn) = roll_anchor(&cfg, &d.observations[t]) else {
                    continue;
                };
                anchored += 1;
                let end = (t + h).min(n);
                let cmds: Vec<f32> = (t..end).map(|j| d.actions[j][spec.channel]).collect();
                let path = spec.path_commands(turn, cmds.len());
                let summed: f64 =
                    cmds.iter().map(|&c| c as f64).sum::<f64>() * ROLL_STEP_RAD as f64;
                let k = (summed.abs() <= 0.1) as usize;
                let s = &mut acc[k];
                s[0] += 1.0;
                for (c, p) in cmds.iter().zip(&path) {
                    s[1] += (*c as f64).powi(2);
                    s[2] += (*c as f64 - *p as f64).powi(2);
                    s[3] += 1.0;
                }
                s[4] += summed * summed;
                s[5] += (summed - turn as f64).powi(2);
                if verbose && k == 0 {
                    println!(
                        "  kitchen {} tick {t}: turn {summed:+.3} anchor {turn:+.3}",
                        d.kitchen_seed
                    );
                }
            }
        }
        let cell = |s: &[f64; 6]| {
            format!(
                "{}, {:.3} -> {:.3}, {:.3} -> {:.3}",
                s[0],
                (s[1] / s[3].max(1.0)).sqrt(),
                (s[2] / s[3].max(1.0)).sqrt(),
                (s[4] / s[0].max(1.0)).sqrt(),
                (s[5] / s[0].max(1.0)).sqrt()
            )
        };
        println!(
            "{task} | {windows} | {anchored} | {} | {}",
            cell(&acc[0]),
            cell(&acc[1])
        );
    }
    Ok(())
}
