mod common;

use checkvla_memory::{
    reconstruct_all, reconstruct_at, KeyframeBank, MemoryConfig, MemoryError, RecordedTrajectory,
};
use common::{feature, stops};

#[test]
fn offline_reconstruction_equals_the_online_bank_at_every_tick() {
    let cfg = MemoryConfig {
        budget: 3,
        tokens_per_keyframe: 2,
        ..MemoryConfig::default()
    };
    let q = stops(150, &[(10, 18), (26, 34), (40, 44), (70, 90), (120, 130)]);
    let feats: Vec<Vec<f32>> = (0..150).map(|t| feature(t, 2, 3)).collect();
    let (qf, ff) = (q.concat(), feats.concat());
    let traj = RecordedTrajectory {
        joint_dim: 2,
        joint_positions: &qf,
        features: &ff,
    };
    let offline = reconstruct_all(&cfg, 3, traj).unwrap();
    let mut online = KeyframeBank::new(cfg.clone(), 3).unwrap();
    for t in 0..150 {
        online.observe(t as u64, &q[t], &feats[t]).unwrap();
        assert_eq!(online.entries(), offline[t].entries(), "tick {t}");
    }
    assert!(!online.is_empty());

    let picked = reconstruct_at(&cfg, 3, traj, &[100, 20, 149]).unwrap();
    assert_eq!(picked[0].entries(), offline[100].entries());
    assert_eq!(picked[1].entries(), offline[20].entries());
    assert_eq!(picked[2].entries(), offline[149].entries());
}

#[test]
fn reconstruction_rejects_mismatched_shapes_and_out_of_range_ticks() {
    let cfg = MemoryConfig {
        tokens_per_keyframe: 1,
        ..MemoryConfig::default()
    };
    let q = vec![0.0f32; 10];
    let f = vec![0.0f32; 9];
    let traj = RecordedTrajectory {
        joint_dim: 2,
        joint_positions: &q,
        features: &f,
    };
    assert!(matches!(
        reconstruct_all(&cfg, 2, traj),
        Err(MemoryError::TrajectoryShape { .. })
    ));
    let f = vec![0.0f32; 10];
    let traj = RecordedTrajectory {
        joint_dim: 2,
        joint_positions: &q,
        features: &f,
    };
    assert!(matches!(
        reconstruct_at(&cfg, 2, traj, &[5]),
        Err(MemoryError::TickOutOfRange { tick: 5, len: 5 })
    ));
}
