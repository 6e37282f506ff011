//! The binary itself: bad input ends in one named error line and exit status 1, and a reader
//! that closes the pipe early ends it quietly (no panic message).

use std::process::{Command, Stdio};

fn checkvla() -> Command {
    Command::new(env!("CARGO_BIN_EXE_checkvla"))
}

#[test]
fn bad_input_is_one_named_error_and_status_1() {
    for (args, names) in [
        (
            &["run", "--task", "bogus"][..],
            &["unknown task `bogus`", "open-drawer"][..],
        ),
        (
            &["config", "--set", "control.bogus=1"],
            &["bogus", "d_lat_ticks"],
        ),
        (
            &["config", "--set", "policy.noise_scale=-1"],
            &["policy.noise_scale"],
        ),
        (
            &["config", "--set", "policy.mobility_smoothing_ticks=4"],
            &["policy.mobility_smoothing_ticks", "odd"],
        ),
        (
            &["config", "--set", "policy.scene_guidance=-1"],
            &["policy.scene_guidance"],
        ),
    ] {
        let out = checkvla().args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.starts_with("error: "), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        for n in names {
            assert!(err.contains(n), "{args:?} should name {n}: {err}");
        }
    }
}

#[test]
fn a_preset_naming_a_fixture_part_or_region_the_environment_lacks_is_refused_by_name() {
    let smoke = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/presets/smoke.toml"
    ))
    .unwrap();
    let dir = std::env::temp_dir().join(format!("checkvla-cli-parts-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // (key, value, the misspelt name and a known one the message lists; None: accepted)
    for (key, list, refused) in [
        (
            "hand_anchor_parts",
            "[\"cabinet handle\"]",
            Some(["`cabinet handle`", "cabinet door handle"]),
        ),
        ("hand_anchor_parts", "[\"cabinet door handle\"]", None),
        (
            "hand_anchor_place",
            "[\"counter\", \"basin\"]",
            Some(["`basin`", "sink"]),
        ),
        ("hand_anchor_place", "[\"counter\", \"sink\"]", None),
    ] {
        let preset = dir.join("parts.toml");
        std::fs::write(
            &preset,
            smoke.replacen(
                "[policy.model]\n",
                &format!("[policy.model]\nhand_anchor_reach_m = 0.9\n{key} = {list}\n"),
                1,
            ),
        )
        .unwrap();
        let out = checkvla()
            .args(["train", "policy", "--preset"])
            .arg(&preset)
            .args(["--data"])
            .arg(dir.join("no-demos"))
            .args(["--out"])
            .arg(dir.join("out"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(!err.contains("panicked"), "{err}");
        if let Some(names) = refused {
            for n in std::iter::once(key).chain(names) {
                assert!(err.contains(n), "should name {n}: {err}");
            }
        } else {
            // known names pass the check; the missing demonstrations are what stops it
            assert!(!err.contains(key), "{err}");
            assert!(err.contains("checkvla collect"), "{err}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_closed_stdout_ends_the_process_without_a_panic() {
    let mut child = checkvla()
        .arg("config")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_ne!(out.status.code(), Some(101), "{err}");
}

#[test]
fn a_perturbation_study_resumes_only_under_the_options_it_was_made_with() {
    let dir = std::env::temp_dir().join(format!("checkvla-perturb-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.to_str().unwrap();
    let study = |severity: &str| {
        checkvla()
            .args([
                "perturb-study",
                "--task",
                "navigate-to-sink",
                "--family",
                "base-impulse",
                "--episodes",
                "1",
                "--severity",
                severity,
                "--out",
                out,
            ])
            .output()
            .unwrap()
    };
    let first = study("medium");
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let rows = std::fs::read_to_string(dir.join("replays.jsonl")).unwrap();
    assert!(!rows.is_empty());
    assert!(dir.join("replays.run.json").exists());
    // the same options resume (nothing to add), another severity is refused by name
    let again = study("medium");
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("replays.jsonl")).unwrap(),
        rows
    );
    let other = study("heavy");
    let err = String::from_utf8_lossy(&other.stderr);
    assert_eq!(other.status.code(), Some(1), "{err}");
    assert!(
        err.contains("severity") && err.contains("another run"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("replays.jsonl")).unwrap(),
        rows
    );
    // rows without a record (a folder written before records) are not resumed either
    std::fs::remove_file(dir.join("replays.run.json")).unwrap();
    let old = study("medium");
    let err = String::from_utf8_lossy(&old.stderr);
    assert_eq!(old.status.code(), Some(1), "{err}");
    assert!(err.contains("without a run record"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
