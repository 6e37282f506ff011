//! `checkvla calibrate` at smoke size on real kitchen episodes with the shipped checkpoints:
//! shadow-mode nominal pools on calibration-split kitchens, a finite q̂ from the right order
//! statistic, and an empirical episode FWER on a disjoint held-out pool that respects α.

use std::path::Path;

use checkvla::experiments::assets::{self, AssetPaths};
use checkvla::experiments::pipeline::{calibrate_stage, CalibrateConfig};
use checkvla::kitchen::tasks::task;
use checkvla::settings::Settings;

#[test]
fn calibrating_the_shipped_checkpoints_bounds_the_held_out_episode_fwer() {
    let shipped = AssetPaths::new(&Path::new(env!("CARGO_MANIFEST_DIR")).join("assets"));
    let (ckpt, hash) = assets::load_policy(&shipped).unwrap();
    let monitor = assets::load_monitor(&shipped).unwrap();
    // the task the shipped policy solves most reliably, so the nominal pools fill up
    let tasks = vec![task("close-drawer").unwrap()];
    let alpha = 0.1;
    let cfg = CalibrateConfig {
        alpha,
        n_fit: 10,
        n_cal: 19,
        n_holdout: 30,
        kitchens: 40,
    };
    let dir = std::env::temp_dir().join(format!("checkvla-calib-fwer-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = AssetPaths::new(&dir);
    let settings = Settings::default();
    let report = calibrate_stage(&out, &ckpt, &hash, &monitor, &tasks, &settings, &cfg).unwrap();
    for l in report.lines() {
        eprintln!("{l}");
    }
    let n = report.calibration.kept;
    // α = 0.1 needs n ≥ 9 for a finite order statistic ⌈(n+1)(1−α)⌉ ≤ n
    assert!(
        n >= 9,
        "too few nominal successes in the calibration pool: {n}"
    );
    assert!(!report.q_hat_infinite && report.q_hat.is_finite());
    assert_eq!(
        report.order_statistic_index,
        ((n as f64 + 1.0) * (1.0 - alpha)).ceil() as usize
    );
    let fwer = report.holdout_fwer.expect("held-out nominal successes");
    assert!(fwer.total >= 20, "held-out pool too small: {}", fwer.total);
    // The guarantee is P(unnecessary first intervention) ≤ α in expectation over calibration
    // sets; a 30-episode pool's rate may exceed α by sampling alone, so the test allows two
    // binomial standard deviations (it fails for a miscalibrated threshold, e.g. q̂ at the
    // median of the calibration scores, whose FWER is near 0.5).
    let slack = 2.0 * (alpha * (1.0 - alpha) / fwer.total as f64).sqrt();
    assert!(
        fwer.rate <= alpha + slack,
        "held-out FWER {:.3} ({}/{}) exceeds α = {alpha} by more than sampling allows",
        fwer.rate,
        fwer.count,
        fwer.total
    );
    assert!(fwer.interval.lo <= alpha && fwer.interval.hi >= fwer.rate);
    // the written calibration is accepted for these checkpoints and records its seeds
    let expected = assets::provenance(&hash, &monitor, &settings.hash());
    let cal = assets::load_calibration(&out, &expected).unwrap();
    assert!(cal.provenance["seed_ranges"].contains("calib-split"));
    assert_eq!(cal.q_hat, report.q_hat);
    let _ = std::fs::remove_dir_all(&dir);
}
