mod common;

use checkvla_memory::{MemoryError, PauseDetector};
use common::{joint_path, naive_candidates, stops};

fn run(q: &[Vec<f32>], w_s: usize, confirm: usize) -> Vec<(u64, u64)> {
    let mut det = PauseDetector::new(w_s, confirm);
    let mut out = Vec::new();
    for (t, qt) in q.iter().enumerate() {
        if let Some(c) = det.push(t as u64, qt).unwrap() {
            out.push((c, t as u64));
        }
    }
    out
}

#[test]
fn mean_displacement_averages_the_last_window_of_step_norms() {
    let q = stops(20, &[(10, 20)]);
    let mut det = PauseDetector::new(5, 3);
    let mut means = Vec::new();
    for (t, qt) in q.iter().enumerate() {
        det.push(t as u64, qt).unwrap();
        means.push(det.mean_displacement());
    }
    assert!(
        means[..5].iter().all(Option::is_none),
        "undefined before w_s steps"
    );
    assert!((means[9].unwrap() - 1.0).abs() < 1e-6);
    assert!((means[11].unwrap() - 0.6).abs() < 1e-6);
    assert_eq!(means[14], Some(0.0));
}

#[test]
fn a_pause_is_reported_confirm_delay_ticks_after_its_first_resting_mean() {
    // Stop from tick 10: Δq̄ falls 1, .8, .6, .4, .2, 0 and reaches 0 at tick 14.
    let q = stops(40, &[(10, 30)]);
    assert_eq!(run(&q, 5, 3), vec![(14, 17)]);
}

#[test]
fn a_plateau_yields_a_single_candidate_at_its_first_tick() {
    let q = stops(80, &[(10, 70)]);
    assert_eq!(run(&q, 5, 3), vec![(14, 17)]);
}

#[test]
fn a_minimum_followed_by_a_lower_value_within_the_delay_is_not_confirmed() {
    // Brief slow-down then a full stop: the dip at the slow-down is undercut within 3 ticks.
    let q = joint_path(40, |t| !(t == 8 || t == 9 || (12..40).contains(&t)));
    let got = run(&q, 5, 3);
    assert_eq!(got.iter().map(|g| g.0).collect::<Vec<_>>(), vec![16]);
    assert_eq!(
        got.iter().map(|g| g.0 as usize).collect::<Vec<_>>(),
        naive_candidates(&q, 5, 3)
    );
}

#[test]
fn streaming_detector_matches_the_reference_definition_on_random_paths() {
    let mut s = 12345u64;
    for trial in 0..20 {
        let flags: Vec<bool> = (0..200)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 33) % 4 != 0
            })
            .collect();
        let q = joint_path(200, |t| flags[t]);
        let (w_s, confirm) = (1 + trial % 5, 1 + trial % 3);
        let got: Vec<usize> = run(&q, w_s, confirm).iter().map(|g| g.0 as usize).collect();
        assert_eq!(got, naive_candidates(&q, w_s, confirm), "trial {trial}");
        assert!(run(&q, w_s, confirm)
            .iter()
            .all(|&(c, at)| at == c + confirm as u64));
    }
}

#[test]
fn a_change_of_joint_dimension_is_an_error_not_a_panic() {
    let mut det = PauseDetector::new(5, 3);
    det.push(0, &[0.0, 0.0]).unwrap();
    assert_eq!(
        det.push(1, &[0.0]),
        Err(MemoryError::JointDim {
            expected: 2,
            got: 1
        })
    );
    assert!(matches!(
        det.push(2, &[f32::NAN, 0.0]),
        Err(MemoryError::NonFinite { .. })
    ));
}
