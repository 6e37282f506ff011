//! `checkvla evaluate` on the shipped policy: per-task and per-kind summaries agree with the
//! episodes, and a resumed evaluation reads its results back instead of rerunning them.

use checkvla::experiments::assets::AssetPaths;
use checkvla::experiments::evaluate::{evaluate, EvalArgs};
use checkvla::kitchen::layout::Split;
use checkvla::kitchen::tasks::task;
use checkvla::settings::Settings;
use checkvla_control::ExecutionMode;

#[test]
fn evaluation_summarises_per_kind_and_resumes_from_its_results() {
    let dir = std::env::temp_dir().join(format!("checkvla-evaluate-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let args = EvalArgs {
        tasks: vec![
            task("close-drawer").unwrap(),
            task("pick-counter-to-drawer").unwrap(),
            task("drawer-then-close").unwrap(),
        ],
        mode: ExecutionMode::OpenLoop,
        episodes: 2,
        seed: 0,
        split: Split::Test,
        out: Some(dir.clone()),
        assets: AssetPaths::shipped(),
    };
    let settings = Settings::default();
    let a = evaluate(&args, &settings).unwrap();
    assert_eq!(a.tasks.len(), 3);
    assert_eq!(a.kinds.len(), 2, "atomic and composite-unseen");
    assert_eq!(a.kinds[0].kind, "atomic");
    assert_eq!(a.kinds[0].episodes, 4);
    assert_eq!(a.kinds[1].kind, "composite-unseen");
    assert_eq!(
        a.kinds[0].successes,
        a.tasks[0].1.successes + a.tasks[1].1.successes
    );
    for k in &a.kinds {
        assert_eq!(k.successes_by_call.iter().sum::<usize>(), k.successes);
    }
    let lines = std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 6);
    // every row says how far it got: all subgoals when it succeeded, and the composite has more
    // subgoals than the atomic task
    let rows: Vec<checkvla::experiments::episode::EpisodeResult> = lines
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            serde_json::from_value(v["result"].clone()).unwrap()
        })
        .collect();
    for r in &rows {
        assert!(r.subgoals > 0 && r.subgoals_reached <= r.subgoals, "{r:?}");
        assert!(!r.success || r.subgoals_reached == r.subgoals, "{r:?}");
    }
    // the rows of tasks with an object (drawer-then-close starts with one) say whether it was
    // ever held and lifted, and a lift needs a grasp (a success need not: an object pushed
    // over the edge into an open drawer counts); rows of tasks without an object carry neither
    for r in &rows {
        if r.task != "close-drawer" {
            let (g, l) = (r.grasps.unwrap(), r.lifted.unwrap());
            assert!(!l || g > 0, "{r:?}");
            // and where the object ended: a region, the gripper or neither
            assert!(
                r.object_at_end.as_deref().is_some_and(|w| !w.is_empty()),
                "{r:?}"
            );
        } else {
            assert!(r.grasps.is_none() && r.lifted.is_none(), "{r:?}");
            assert!(r.object_at_end.is_none(), "{r:?}");
        }
        // and where each articulation a subgoal names ended: close-drawer's drawer (closed in
        // a success), drawer-then-close's drawer, none for a pick-and-place
        let states = &r.articulations_at_end;
        assert!(states.values().all(|q| (0.0..=1.0).contains(q)), "{r:?}");
        match r.task.as_str() {
            "pick-counter-to-drawer" => assert!(states.is_empty(), "{r:?}"),
            t => {
                assert_eq!(states.len(), 1, "{r:?}");
                let q = *states.values().next().unwrap();
                assert!(!(t == "close-drawer" && r.success) || q <= 0.05, "{r:?}");
            }
        }
    }
    let pick = &a.tasks[1].1;
    let (g, l) = (pick.grasp_rate.unwrap(), pick.lift_rate.unwrap());
    assert!((0.0..=1.0).contains(&g) && l <= g, "{pick:?}");
    assert!(a.tasks[0].1.grasp_rate.is_none());
    assert_eq!(
        a.kinds[0].grasp_rate,
        Some(g),
        "the atomic kind's object episodes"
    );
    let n = |t: &str| rows.iter().find(|r| r.task == t).unwrap().subgoals;
    assert!(n("drawer-then-close") > n("close-drawer"));
    for k in &a.kinds {
        let p = k.subgoal_progress.unwrap();
        assert!((0.0..=1.0).contains(&p));
    }
    assert!(dir.join("evaluation.png").exists());
    // resumed: nothing is rerun (the file does not grow) and the report is the same
    let b = evaluate(&args, &settings).unwrap();
    let again = std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    assert_eq!(lines, again);
    assert_eq!(
        serde_json::to_string(&a).unwrap(),
        serde_json::to_string(&b).unwrap()
    );
    // the folder records what made its rows; a run under other settings or in another mode
    // would mix two experiments' rows and is refused, naming what differs
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("episodes.run.json")).unwrap())
            .unwrap();
    assert_eq!(record["settings"], settings.hash());
    assert!(record["models"]["policy"]
        .as_str()
        .unwrap()
        .starts_with("sha256:"));
    let mut other = settings.clone();
    other.policy.consensus_samples = 1;
    let e = format!("{:#}", evaluate(&args, &other).unwrap_err());
    assert!(
        e.contains("holds rows of another run") && e.contains("settings: kept"),
        "{e}"
    );
    let shadow = EvalArgs {
        tasks: args.tasks.clone(),
        mode: ExecutionMode::Shadow,
        episodes: args.episodes,
        seed: args.seed,
        split: args.split,
        out: args.out.clone(),
        assets: AssetPaths::shipped(),
    };
    let e = format!("{:#}", evaluate(&shadow, &settings).unwrap_err());
    assert!(e.contains("mode: kept \"open-loop\""), "{e}");
    assert_eq!(
        std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap(),
        lines
    );
    // rows from before the record: resumed only under the configuration beside them
    std::fs::remove_file(dir.join("episodes.run.json")).unwrap();
    let e = format!("{:#}", evaluate(&args, &other).unwrap_err());
    assert!(e.contains("without a run record"), "{e}");
    evaluate(&args, &settings).unwrap();
    assert!(dir.join("episodes.run.json").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
