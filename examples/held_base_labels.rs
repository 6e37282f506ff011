//! Diagnostic for `[policy] relabel_held_base_force_n`: on expert demonstrations, per task, how
//! many ticks have their fingers on a fixture (touch force above FORCE_N, no object held), and
//! how far the recorded base commands of those ticks are from the base's own motion over the
//! tick (`relabel::odometry_command`), against the same gap on the other on-label ticks (the
//! base servos' tracking error where nothing holds the base). Mean |recorded − odometry| per
//! base channel, in command units (forward and lateral 1 = 0.5 m/s, yaw 1 = 1 rad/s).
//!
//! `cargo run --release --example held_base_labels -- DEMOS FORCE_N [TASK...]` (no task: all)
use checkvla_policy::relabel::{held_base_labels, odometry_command};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 3,
        "usage: held_base_labels DEMOS FORCE_N [TASK...]"
    );
    let dir = std::path::Path::new(&a[1]);
    let force: f32 = a[2].parse()?;
    anyhow::ensure!(force > 0.0, "FORCE_N must be positive");
    let demos = checkvla::dataset::read_all(dir)?;
    let mut tasks: Vec<String> = a[3..].to_vec();
    if tasks.is_empty() {
        tasks = demos.iter().map(|d| d.task.clone()).collect();
        tasks.sort();
        tasks.dedup();
    }
    println!(
        "task | ticks | on a fixture | gap there (fwd, lat, yaw) | gap elsewhere (fwd, lat, yaw)"
    );
    for task in &tasks {
        let (mut n, mut held, mut gap_held, mut free, mut gap_free) =
            (0, 0, [0.0f64; 3], 0, [0.0f64; 3]);
        for d in demos.iter().filter(|d| &d.task == task) {
            let (new, st) = held_base_labels(d, force);
            n += st.ticks;
            held += st.relabeled;
            for (g, c) in gap_held.iter_mut().zip(st.abs_change) {
                *g += c;
            }
            for (t, (row, old)) in new.iter().zip(&d.actions).take(st.ticks).enumerate() {
                if row != old || d.off_label_ticks.binary_search(&(t as u64)).is_ok() {
                    continue;
                }
                let c = odometry_command(&d.observations[t], &d.observations[t + 1]);
                free += 1;
                for (g, (c, a)) in gap_free.iter_mut().zip(c.iter().zip(old)) {
                    *g += (c - a).abs() as f64;
                }
            }
        }
        let m = |g: [f64; 3], c: usize| {
            let c = c.max(1) as f64;
            format!("{:.3} {:.3} {:.3}", g[0] / c, g[1] / c, g[2] / c)
        };
        println!(
            "{task} | {n} | {held} ({:.1} %) | {} | {}",
            100.0 * held as f64 / n.max(1) as f64,
            m(gap_held, held),
            m(gap_free, free)
        );
    }
    Ok(())
}
