//! Diagnostic: does the base go where its commands say? On expert demonstrations, for every
//! window of `W` ticks (default 10), the base displacement the commands integrate to
//! (`checkvla_obs::nominal_step`'s model: each tick's forward and lateral command times
//! `BASE_LIN_MPS · DT_S` in the base frame of that tick, the yaw command times
//! `BASE_YAW_RADPS · DT_S`) against the odometry's displacement over the same ticks, in the
//! frame of the window's start. Binned by the window's mean planar command magnitude: the
//! ratio measured / commanded along the commanded direction, and the RMS of the miss.
//!
//! `cargo run --release --example base_tracking -- DEMOS [W] TASK...`
use checkvla_obs::action::{BASE_LIN_MPS, BASE_YAW_RADPS, DT_S};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let usage = "usage: base_tracking DEMOS [W] TASK...";
    anyhow::ensure!(a.len() >= 3, "{usage}");
    let (w, tasks) = match a[2].parse::<usize>() {
        Ok(w) => (w.max(1), &a[3..]),
        Err(_) => (10, &a[2..]),
    };
    // bins of the mean planar command magnitude (fraction of full speed)
    let edges = [0.0f64, 0.02, 0.05, 0.1, 0.2, 0.4, 0.7, 1.01];
    println!("window {w} ticks; per bin of the mean planar command: windows | commanded m | measured along it m | ratio | miss RMS m | yaw commanded / measured rad");
    for task in tasks {
        let demos = checkvla::dataset::read_task(std::path::Path::new(&a[1]), task)?;
        anyhow::ensure!(!demos.is_empty(), "{}: no demonstrations of {task}", a[1]);
        let nb = edges.len() - 1;
        let mut n = vec![0usize; nb];
        let (mut cmd_m, mut along, mut miss2, mut yaw_c, mut yaw_m) = (
            vec![0.0f64; nb],
            vec![0.0f64; nb],
            vec![0.0f64; nb],
            vec![0.0f64; nb],
            vec![0.0f64; nb],
        );
        for d in &demos {
            let len = d.observations.len().min(d.actions.len());
            let mut t = 0;
            while t + w < len {
                let o0 = d.observations[t].proprio.base_odom.map(|v| v as f64);
                let o1 = d.observations[t + w].proprio.base_odom.map(|v| v as f64);
                // measured, in the window start's frame
                let (s, c) = o0[2].sin_cos();
                let (dx, dy) = (o1[0] - o0[0], o1[1] - o0[1]);
                let meas = [c * dx + s * dy, -s * dx + c * dy];
                let dyaw = (o1[2] - o0[2] + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                // commanded, integrated the same way
                let (mut px, mut py, mut th, mut mag) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
                for j in t..t + w {
                    let b = &d.actions[j];
                    let (vx, vy) = (
                        b[0].clamp(-1.0, 1.0) as f64 * (BASE_LIN_MPS * DT_S) as f64,
                        b[1].clamp(-1.0, 1.0) as f64 * (BASE_LIN_MPS * DT_S) as f64,
                    );
                    let (s, c) = th.sin_cos();
                    px += c * vx - s * vy;
                    py += s * vx + c * vy;
                    th += b[2].clamp(-1.0, 1.0) as f64 * (BASE_YAW_RADPS * DT_S) as f64;
                    mag += (b[0] as f64).hypot(b[1] as f64).min(1.0) / w as f64;
                }
                let k = edges
                    .windows(2)
                    .position(|e| mag >= e[0] && mag < e[1])
                    .unwrap_or(nb - 1);
                let cm = px.hypot(py);
                n[k] += 1;
                cmd_m[k] += cm;
                if cm > 1e-9 {
                    along[k] += (meas[0] * px + meas[1] * py) / cm;
                }
                miss2[k] += (meas[0] - px).powi(2) + (meas[1] - py).powi(2);
                yaw_c[k] += th.abs();
                yaw_m[k] += dyaw.abs();
                t += w;
            }
        }
        println!("{task}");
        for k in 0..nb {
            if n[k] == 0 {
                continue;
            }
            let nn = n[k] as f64;
            println!(
                "  [{:.2}, {:.2}) | {} | {:.4} | {:.4} | {:.2} | {:.4} | {:.3} / {:.3}",
                edges[k],
                edges[k + 1].min(1.0),
                n[k],
                cmd_m[k] / nn,
                along[k] / nn,
                if cmd_m[k] > 0.0 {
                    along[k] / cmd_m[k]
                } else {
                    f64::NAN
                },
                (miss2[k] / nn).sqrt(),
                yaw_c[k] / nn,
                yaw_m[k] / nn
            );
        }
    }
    Ok(())
}
