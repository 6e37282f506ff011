//! The whole training pipeline at smoke size: collect → policy → rollouts → verifier →
//! calibration attempt, into a fresh assets folder that `run` can load.

use std::path::Path;

use checkvla::experiments::assets::{self, AssetPaths};
use checkvla::experiments::pipeline::{self, pipeline, Preset};
use checkvla::experiments::run::{episode_specs, run_spec, Models, WorldCache};
use checkvla::settings::Settings;
use checkvla_control::ExecutionMode;

#[test]
fn the_smoke_pipeline_writes_assets_that_load_and_run() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut preset: Preset =
        checkvla::config::resolve(Some(&root.join("configs/presets/smoke.toml")), &[]).unwrap();
    preset.tasks = vec!["press-microwave-button".into()];
    preset.collect.demos_per_task = 3;
    preset.policy.steps = 60;
    preset.anneal.steps = 20;
    preset.handover.steps = 20;
    preset.rollouts.unperturbed = 4;
    preset.rollouts.perturbed = 2;
    preset.rollouts.heldout = 2;
    preset.calibrate.n_fit = 3;
    preset.calibrate.n_cal = 3;
    preset.calibrate.n_holdout = 2;
    let dir = std::env::temp_dir().join(format!("checkvla-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = AssetPaths::new(&dir.join("assets"));
    let settings = Settings::default();
    let m = pipeline(&out, &dir.join("work"), &preset, &settings, 3, "test").unwrap();
    assert_eq!(m.demonstrations.get("press-microwave-button"), Some(&3));
    // the handover round: the first policy is kept in the work folder, the expert finished
    // every kept episode from the state the policy left it in, and the shipped policy is the
    // first one fine-tuned
    assert!(dir.join("work/policy-round0/round.json").exists());
    // the demonstrations' recipe is in their manifest and in the round's key, so a later run
    // on other demonstrations with the same counts does not reuse the policy
    let recipe = checkvla::experiments::collect::recipe(&preset.collect, 3).unwrap();
    let demos = checkvla::dataset::read_manifest(&dir.join("work/demos")).unwrap();
    assert_eq!(demos.collect.as_ref(), Some(&recipe));
    let key: pipeline::RoundKey = serde_json::from_str(
        &std::fs::read_to_string(dir.join("work/policy-round0/round.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(key.recipe, Some(recipe));
    // the second training phase starts from round 0's policy, the handover round from it, and
    // its loss curve shows both phases
    let (round0, round0_hash) =
        assets::load_policy(&AssetPaths::new(&dir.join("work/policy-round0"))).unwrap();
    assert!(!round0.info.contains_key("init_policy"));
    let anneal = AssetPaths::new(&dir.join("work/policy-anneal"));
    let (annealed, anneal_hash) = assets::load_policy(&anneal).unwrap();
    assert_ne!(anneal_hash, round0_hash);
    assert_eq!(annealed.info["init_policy"], round0.to_bytes().1);
    let losses: Vec<f64> = serde_json::from_str(
        &std::fs::read_to_string(anneal.root.join("checkpoints/policy_loss.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(losses.len(), preset.policy.steps + preset.anneal.steps);
    // the per-channel log covers both phases too, named, with its plot
    let ck = anneal.root.join("checkpoints");
    let channels = checkvla::experiments::pipeline::ChannelLossLog::read(&ck).unwrap();
    assert_eq!(channels.channels.len(), checkvla_obs::action::DIM);
    assert_eq!(channels.channels[8], "gripper");
    assert_eq!(
        channels.end_steps.last(),
        Some(&(preset.policy.steps + preset.anneal.steps))
    );
    assert_eq!(channels.mean_loss.len(), channels.end_steps.len());
    assert!(channels
        .mean_loss
        .iter()
        .flatten()
        .all(|l| l.is_finite() && *l >= 0.0));
    assert!(ck.join("policy_channel_loss.png").exists());
    assert_eq!(m.handover_demonstrations.len(), 1);
    assert!(m.handover_demonstrations[0].contains_key("press-microwave-button"));
    let handover = checkvla::dataset::read_all(&dir.join("work/handover-r1")).unwrap();
    assert!(!handover.is_empty());
    for t in handover {
        let k = t.off_label_ticks.len() as u64;
        assert!(k >= preset.handover.min_policy_ticks as u64 && t.success);
        assert_eq!(t.off_label_ticks, (0..k).collect::<Vec<_>>());
        assert!(t.window_on_label(k, 1) && !t.window_on_label(k - 1, 1));
    }
    assert_eq!(m.rollouts.values().sum::<usize>(), 8);
    assert!(m.calibration.is_some() || m.calibration_error.is_some());
    assert!(out.manifest().exists() && out.policy().exists());
    assert!(dir.join("assets/checkpoints/policy_loss.png").exists());
    // the checkpoints load, and a calibration (if one was made) matches them
    let (ckpt, hash) = assets::load_policy(&out).unwrap();
    assert_eq!(ckpt.info["init_policy"], annealed.to_bytes().1);
    let monitor = assets::load_monitor(&out).unwrap();
    if m.calibration.is_some() {
        assets::load_calibration(&out, &assets::provenance(&hash, &monitor, &settings.hash()))
            .unwrap();
    }
    let models = Models::load(&out, ExecutionMode::Shadow, &settings).unwrap();
    let spec = &episode_specs(
        "press-microwave-button",
        ExecutionMode::Shadow,
        1,
        0,
        None,
        checkvla::kitchen::Split::Test,
    )
    .unwrap()[0];
    let world = WorldCache::default().get(spec.kitchen_seed).unwrap();
    let r = run_spec(&world, spec, &settings, &models, None).unwrap();
    assert!(r.ticks > 0 && r.policy_calls >= 1);
    // the verifier stages run one at a time roll the policy in `out` out once into the work
    // folder, train on those rollouts plus the demonstrations as the pipeline does, and leave
    // a bundle that loads; with another policy in `out`, the kept rollouts are refused rather
    // than reused
    let work = dir.join("work");
    let stage = |s: &str| pipeline::verifier_stage(s, &out, &work, &preset, &settings, 3);
    for s in ["encoder", "world-model", "risk-head"] {
        stage(s).unwrap();
    }
    assert_eq!(
        assets::load_monitor(&out).unwrap().variant,
        preset.verifier.variant
    );
    let kept = checkvla::dataset::read_manifest(&work.join("rollouts")).unwrap();
    assert_eq!(kept.policy.as_deref(), Some(hash.as_str()));
    for f in ["policy.json", "policy.safetensors"] {
        std::fs::copy(
            work.join("policy-round0/checkpoints").join(f),
            out.root.join("checkpoints").join(f),
        )
        .unwrap();
    }
    let e = format!("{:#}", stage("encoder").unwrap_err());
    assert!(
        e.contains(&format!("rollouts of policy {hash}, not of the policy in"))
            && e.contains(&round0_hash)
            && e.contains("delete"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
