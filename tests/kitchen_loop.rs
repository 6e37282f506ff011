//! The kitchen inside the execution loop: call counts, determinism, MCAP logs.

use std::sync::Arc;

use checkvla::experiments::episode::{run_episode, EpisodeSpec};
use checkvla::experiments::kitchen_env::HoldPolicy;
use checkvla::kitchen::world::KitchenWorld;
use checkvla::settings::Settings;
use checkvla_control::toy::ScriptedMonitor;
use checkvla_control::ExecutionMode;

fn spec(mode: ExecutionMode) -> EpisodeSpec {
    EpisodeSpec {
        task: "navigate-to-sink".into(),
        kitchen_seed: 2,
        episode_seed: 11,
        mode,
        perturbation: None,
    }
}

#[test]
fn open_loop_in_the_kitchen_makes_one_call_per_chunk_and_is_deterministic() {
    let world = Arc::new(KitchenWorld::build(2).unwrap());
    let settings = Settings::default();
    let run = || {
        let mut policy = HoldPolicy {
            token_dim: 8,
            tokens: settings.memory.tokens_per_keyframe,
        };
        let mut monitor = ScriptedMonitor::new([], 0.0);
        run_episode(
            &world,
            &spec(ExecutionMode::OpenLoop),
            &settings,
            &mut policy,
            &mut monitor,
            None,
        )
        .unwrap()
    };
    let (a, rec_a) = run();
    let (b, rec_b) = run();
    assert!(!a.success, "holding still never reaches the sink");
    let h = settings.control.chunk_len as u64;
    assert_eq!(
        a.policy_calls,
        a.ticks.div_ceil(h),
        "ticks {} calls {}",
        a.ticks,
        a.policy_calls
    );
    assert_eq!(
        serde_json::to_string(&rec_a).unwrap(),
        serde_json::to_string(&rec_b).unwrap()
    );
    assert_eq!(a, b);
}

#[test]
fn an_episode_log_is_written_and_replays_its_timeline() {
    let world = Arc::new(KitchenWorld::build(2).unwrap());
    let settings = Settings::default();
    let dir = std::env::temp_dir().join(format!("checkvla-loop-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("ep.mcap");
    let mut spec = spec(ExecutionMode::Shadow);
    spec.perturbation = Some("base-impulse:medium@20".into());
    let mut policy = HoldPolicy {
        token_dim: 8,
        tokens: settings.memory.tokens_per_keyframe,
    };
    let mut monitor = ScriptedMonitor::new([], 0.0);
    let (r, _) = run_episode(
        &world,
        &spec,
        &settings,
        &mut policy,
        &mut monitor,
        Some(&path),
    )
    .unwrap();
    assert_eq!(r.onset_tick, Some(20));
    let lines = checkvla::log::replay_timeline(&path).unwrap();
    let text = lines.join("\n");
    assert!(
        text.contains("perturbation_onset")
            && text.contains("chunk_commit")
            && text.contains("episode_end"),
        "{text}"
    );
    let ep = checkvla::log::read_episode(&path).unwrap();
    assert!(ep.ticks >= r.ticks);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_rollout_is_recorded_as_a_labelled_trajectory() {
    use checkvla::experiments::rollouts::rollout;
    use checkvla_obs::TrajectoryLabel;
    let world = Arc::new(KitchenWorld::build(2).unwrap());
    let settings = Settings::default();
    let mut policy = HoldPolicy {
        token_dim: 8,
        tokens: settings.memory.tokens_per_keyframe,
    };
    let mut monitor = ScriptedMonitor::new([], 0.0);
    let (t, r) = rollout(
        &world,
        &spec(ExecutionMode::OpenLoop),
        &settings,
        &mut policy,
        &mut monitor,
    )
    .unwrap();
    assert_eq!(t.observations.len(), t.actions.len());
    assert_eq!(t.observations.len() as u64, r.ticks);
    assert!(t
        .observations
        .windows(2)
        .all(|w| w[1].tick == w[0].tick + 1));
    assert_eq!(t.chunk_starts[0], 0);
    assert!(matches!(t.label, TrajectoryLabel::NaturalFailure { .. }));
    let mut p = spec(ExecutionMode::OpenLoop);
    p.perturbation = Some("base-impulse:heavy@15".into());
    let (t, _) = rollout(&world, &p, &settings, &mut policy, &mut monitor).unwrap();
    assert!(
        matches!(
            t.label,
            TrajectoryLabel::Perturbed {
                onset_tick: 15,
                benign: false,
                ..
            }
        ),
        "{:?}",
        t.label
    );
}
