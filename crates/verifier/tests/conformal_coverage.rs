//! Property tests of the split functional conformal trigger on synthetic
//! exchangeable risk trajectories (AR(1) noise around a time-varying mean and scale,
//! random lengths): the first-alarm rate on fresh nominal trajectories sits in
//! [α − 1/(n+1), α] up to Monte Carlo error, including past the fit horizon.

use std::collections::BTreeMap;

use checkvla_verifier::{calibrate, RiskProfile};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// One nominal risk trajectory of length in `lengths`: r_t = m(t) + s(t) x_t with
/// x an AR(1) (φ = 0.8, unit marginal variance), squashed to (0, 1) by a logistic.
fn trajectory(rng: &mut ChaCha8Rng, lengths: std::ops::RangeInclusive<usize>) -> Vec<f64> {
    let len = rng.gen_range(lengths);
    let phi: f64 = 0.8;
    let innovation = (1.0 - phi * phi).sqrt();
    let mut x: f64 = rng.sample(StandardNormal);
    (0..len)
        .map(|t| {
            let e: f64 = rng.sample(StandardNormal);
            x = phi * x + innovation * e;
            let tf = t as f64;
            let mean = -2.0 + 0.8 * (tf / 15.0).sin() + 0.01 * tf;
            let scale = 0.3 + 0.4 * (tf / 120.0);
            1.0 / (1.0 + (-(mean + scale * x)).exp())
        })
        .collect()
}

struct Outcome {
    /// Mean first-alarm rate over repetitions.
    rate: f64,
    /// Monte Carlo standard error of `rate` (repetitions are i.i.d.).
    std_error: f64,
    /// Fraction of test steps that used frozen statistics.
    frozen_fraction: f64,
}

/// One simulation setting.
struct Setup {
    /// Independent repetitions, each with fresh fit, calibration and test pools.
    reps: usize,
    n_fit: usize,
    fit_lengths: std::ops::RangeInclusive<usize>,
    /// m_min of the extension rule.
    m_min: usize,
    n_cal: usize,
    /// Fresh nominal trajectories per repetition.
    n_test: usize,
    alpha: f64,
    seed: u64,
    /// Negative control: use the order statistic this many below the conformal one.
    index_shift: usize,
}

/// Runs `setup` and returns the first-alarm rate on the fresh trajectories.
fn simulate(setup: &Setup) -> Outcome {
    let Setup {
        reps,
        n_fit,
        ref fit_lengths,
        m_min,
        n_cal,
        n_test,
        alpha,
        seed,
        index_shift,
    } = *setup;
    let (mut rates, mut frozen, mut steps) = (Vec::with_capacity(reps), 0usize, 0usize);
    for rep in 0..reps {
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1_000_003).wrapping_add(rep as u64));
        let fit: Vec<Vec<f64>> = (0..n_fit)
            .map(|_| trajectory(&mut rng, fit_lengths.clone()))
            .collect();
        let cal: Vec<Vec<f64>> = (0..n_cal).map(|_| trajectory(&mut rng, 20..=120)).collect();
        let profile = RiskProfile::fit(&fit, 1e-3, m_min).expect("fit pool is large enough");
        let mut c = calibrate(profile, &cal, alpha, BTreeMap::new()).expect("calibration succeeds");
        assert!(!c.quantile.infinite);
        if index_shift > 0 {
            // negative control: a quantile `index_shift` order statistics too low
            let mut scores: Vec<f64> = cal.iter().map(|t| c.profile.score(t)).collect();
            scores.sort_by(f64::total_cmp);
            c.q_hat = scores[c.quantile.index - 1 - index_shift];
        }
        let mut alarms = 0;
        for _ in 0..n_test {
            let tr = trajectory(&mut rng, 20..=120);
            frozen += (0..tr.len()).filter(|&t| c.beyond_fit_horizon(t)).count();
            steps += tr.len();
            alarms += c.first_alarm(&tr).is_some() as usize;
        }
        rates.push(alarms as f64 / n_test as f64);
    }
    let mean = rates.iter().sum::<f64>() / reps as f64;
    let var = rates.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / (reps - 1) as f64;
    Outcome {
        rate: mean,
        std_error: (var / reps as f64).sqrt(),
        frozen_fraction: frozen as f64 / steps as f64,
    }
}

fn assert_within_conformal_band(o: &Outcome, alpha: f64, n_cal: usize) {
    let lower = alpha - 1.0 / (n_cal as f64 + 1.0);
    let tol = 4.0 * o.std_error;
    eprintln!(
        "first-alarm rate {:.4} ± {:.4} (band [{lower:.4}, {alpha}]), frozen steps {:.2}",
        o.rate, o.std_error, o.frozen_fraction
    );
    assert!(
        o.rate <= alpha + tol,
        "first-alarm rate {:.4} exceeds α = {alpha} + {tol:.4}",
        o.rate
    );
    assert!(
        o.rate >= lower - tol,
        "first-alarm rate {:.4} below α − 1/(n+1) = {lower:.4} − {tol:.4}",
        o.rate
    );
}

#[test]
fn first_alarm_rate_stays_within_alpha_and_alpha_minus_one_over_n_plus_one_on_exchangeable_trajectories(
) {
    // n = 99, α = 0.05: index 95, exact miscoverage 5/100 for continuous scores.
    let (alpha, n_cal) = (0.05, 99);
    let o = simulate(&Setup {
        reps: 2000,
        n_fit: 50,
        fit_lengths: 20..=120,
        m_min: 10,
        n_cal,
        n_test: 20,
        alpha,
        seed: 1,
        index_shift: 0,
    });
    assert_within_conformal_band(&o, alpha, n_cal);
    assert!(
        o.std_error < 0.002,
        "Monte Carlo error too large to be informative: {}",
        o.std_error
    );
}

#[test]
fn coverage_holds_when_most_steps_lie_past_the_fit_horizon() {
    // Short fit trajectories and a strict m_min: statistics are frozen from ~step 40 on,
    // while calibration and test trajectories run to 120. The same extension rule
    // shapes calibration and test scores, so the guarantee is unaffected.
    let (alpha, n_cal) = (0.1, 49);
    let o = simulate(&Setup {
        reps: 2000,
        n_fit: 40,
        fit_lengths: 20..=60,
        m_min: 30,
        n_cal,
        n_test: 20,
        alpha,
        seed: 2,
        index_shift: 0,
    });
    assert!(
        o.frozen_fraction > 0.3,
        "extension barely exercised: {}",
        o.frozen_fraction
    );
    assert_within_conformal_band(&o, alpha, n_cal);
}

#[test]
fn the_coverage_check_detects_a_quantile_two_order_statistics_too_low() {
    // Shows the band above has power: index 93 instead of 95 gives miscoverage 7/100.
    let (alpha, n_cal) = (0.05, 99);
    let o = simulate(&Setup {
        reps: 1000,
        n_fit: 50,
        fit_lengths: 20..=120,
        m_min: 10,
        n_cal,
        n_test: 20,
        alpha,
        seed: 3,
        index_shift: 2,
    });
    eprintln!(
        "negative control: first-alarm rate {:.4} ± {:.4}",
        o.rate, o.std_error
    );
    assert!(
        o.rate > alpha + 4.0 * o.std_error,
        "rate {:.4} not detectably above α",
        o.rate
    );
}
