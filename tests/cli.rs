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
