//! Binomial intervals (exact Clopper-Pearson, Wilson score) and the exact McNemar
//! test for paired binary outcomes. Frequentist, two-sided, equal-tailed; no
//! continuity-corrected or mid-p variants.

use serde::{Deserialize, Serialize};

use crate::special::{inv_inc_beta, ln_choose, normal_quantile};
use crate::{check_confidence, StatsError};

/// A two-sided interval for a proportion, with the level it was built at.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Lower bound in [0, 1].
    pub lo: f64,
    /// Upper bound in [0, 1].
    pub hi: f64,
    /// Nominal coverage, e.g. 0.95.
    pub confidence: f64,
}

fn check_counts(successes: u64, trials: u64) -> Result<(), StatsError> {
    if trials == 0 {
        return Err(StatsError::Empty("binomial interval with zero trials"));
    }
    if successes > trials {
        return Err(StatsError::CountExceedsTrials { successes, trials });
    }
    Ok(())
}

/// Exact (Clopper-Pearson) interval for `successes` out of `trials` at level
/// `confidence` = 1 − a: lo = B⁻¹(a/2; k, n − k + 1) (0 when k = 0),
/// hi = B⁻¹(1 − a/2; k + 1, n − k) (1 when k = n), with B⁻¹ the beta quantile.
/// Coverage is at least `confidence` for every true proportion.
pub fn clopper_pearson(
    successes: u64,
    trials: u64,
    confidence: f64,
) -> Result<Interval, StatsError> {
    check_confidence(confidence)?;
    check_counts(successes, trials)?;
    let a = 1.0 - confidence;
    let (k, n) = (successes as f64, trials as f64);
    let lo = if successes == 0 {
        0.0
    } else {
        inv_inc_beta(a / 2.0, k, n - k + 1.0)
    };
    let hi = if successes == trials {
        1.0
    } else {
        inv_inc_beta(1.0 - a / 2.0, k + 1.0, n - k)
    };
    Ok(Interval { lo, hi, confidence })
}

/// Wilson score interval: (p̂ + z²/2n ± z √(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n),
/// z = Φ⁻¹((1 + confidence)/2). Not exact; coverage is close to nominal on average.
pub fn wilson(successes: u64, trials: u64, confidence: f64) -> Result<Interval, StatsError> {
    check_confidence(confidence)?;
    check_counts(successes, trials)?;
    let z = normal_quantile(0.5 * (1.0 + confidence));
    let n = trials as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    let lo = if successes == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if successes == trials {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    Ok(Interval { lo, hi, confidence })
}

/// Result of an exact McNemar test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct McNemar {
    /// Pairs where the baseline failed and the treatment succeeded (0 → 1).
    pub improved: u64,
    /// Pairs where the baseline succeeded and the treatment failed (1 → 0).
    pub worsened: u64,
    /// Two-sided exact p-value: min(1, 2 P(X ≤ min(b, c))), X ~ Bin(b + c, 1/2);
    /// 1 when there are no discordant pairs.
    pub p_value: f64,
}

/// Exact McNemar test from the discordant counts `improved` (0 → 1) and `worsened` (1 → 0).
pub fn mcnemar_exact_counts(improved: u64, worsened: u64) -> McNemar {
    let n = improved + worsened;
    if n == 0 {
        return McNemar {
            improved,
            worsened,
            p_value: 1.0,
        };
    }
    let m = improved.min(worsened);
    // log-sum-exp of ln C(n, i) − n ln 2 over i = 0..=m
    let terms: Vec<f64> = (0..=m)
        .map(|i| ln_choose(n, i) - n as f64 * std::f64::consts::LN_2)
        .collect();
    let max = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let tail = max.exp() * terms.iter().map(|t| (t - max).exp()).sum::<f64>();
    McNemar {
        improved,
        worsened,
        p_value: (2.0 * tail).min(1.0),
    }
}

/// Exact McNemar test on paired binary outcomes `(baseline, treatment)`.
/// Errors on empty input.
pub fn mcnemar_exact(pairs: &[(bool, bool)]) -> Result<McNemar, StatsError> {
    if pairs.is_empty() {
        return Err(StatsError::Empty("McNemar test without pairs"));
    }
    let improved = pairs.iter().filter(|(b, t)| !*b && *t).count() as u64;
    let worsened = pairs.iter().filter(|(b, t)| *b && !*t).count() as u64;
    Ok(mcnemar_exact_counts(improved, worsened))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::special::{binomial_cdf, ln_choose};

    #[test]
    fn clopper_pearson_matches_reference_values() {
        // R: binom.test(k, n)$conf.int
        let ci = clopper_pearson(0, 20, 0.95).unwrap();
        assert_eq!(ci.lo, 0.0);
        assert!((ci.hi - 0.168_433_5).abs() < 1e-6, "{ci:?}");
        assert!((ci.hi - (1.0 - 0.025_f64.powf(1.0 / 20.0))).abs() < 1e-12);
        let ci = clopper_pearson(3, 50, 0.95).unwrap();
        assert!((ci.lo - 0.012_548_59).abs() < 1e-7, "{ci:?}");
        assert!((ci.hi - 0.165_481_9).abs() < 1e-6, "{ci:?}");
        let ci = clopper_pearson(50, 50, 0.95).unwrap();
        assert!((ci.lo - 0.025_f64.powf(1.0 / 50.0)).abs() < 1e-12, "{ci:?}");
        assert_eq!(ci.hi, 1.0);
        let ci = clopper_pearson(5, 10, 0.95).unwrap();
        assert!((ci.lo - 0.187_086_0).abs() < 1e-6 && (ci.hi - 0.812_914_0).abs() < 1e-6);
    }

    #[test]
    fn clopper_pearson_bounds_solve_the_tail_equations() {
        for &(k, n) in &[(1u64, 7u64), (3, 50), (17, 400), (90, 1800), (399, 400)] {
            let ci = clopper_pearson(k, n, 0.95).unwrap();
            // P(X ≥ k | lo) = 0.025 and P(X ≤ k | hi) = 0.025
            let upper_tail = 1.0 - binomial_cdf(k - 1, n, ci.lo);
            assert!(
                (upper_tail - 0.025).abs() < 1e-9,
                "k={k} n={n} {upper_tail}"
            );
            if k < n {
                assert!((binomial_cdf(k, n, ci.hi) - 0.025).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn clopper_pearson_covers_at_least_the_nominal_level_for_every_proportion() {
        // exact coverage Σ_k P(k | n, p) 1[p ∈ CI(k)] over a grid of p
        let n = 30u64;
        let cis: Vec<Interval> = (0..=n)
            .map(|k| clopper_pearson(k, n, 0.95).unwrap())
            .collect();
        for i in 1..200 {
            let p = i as f64 / 200.0;
            let coverage: f64 = (0..=n)
                .filter(|&k| cis[k as usize].lo <= p && p <= cis[k as usize].hi)
                .map(|k| {
                    (ln_choose(n, k) + k as f64 * p.ln() + (n - k) as f64 * (1.0 - p).ln()).exp()
                })
                .sum();
            assert!(coverage >= 0.95 - 1e-12, "p = {p}: coverage {coverage}");
        }
    }

    #[test]
    fn wilson_matches_the_closed_form() {
        let ci = wilson(3, 50, 0.95).unwrap();
        assert!(
            (ci.lo - 0.020_62).abs() < 1e-4 && (ci.hi - 0.162_17).abs() < 1e-4,
            "{ci:?}"
        );
        let ci = wilson(0, 10, 0.95).unwrap();
        assert_eq!(ci.lo, 0.0);
        assert!(ci.hi > 0.0 && ci.hi < 0.4);
    }

    #[test]
    fn intervals_reject_bad_arguments_without_panicking() {
        assert!(matches!(
            clopper_pearson(0, 0, 0.95),
            Err(StatsError::Empty(_))
        ));
        assert!(matches!(
            clopper_pearson(5, 4, 0.95),
            Err(StatsError::CountExceedsTrials { .. })
        ));
        assert!(matches!(
            wilson(1, 4, 1.0),
            Err(StatsError::InvalidConfidence(_))
        ));
        assert!(matches!(
            clopper_pearson(1, 4, f64::NAN),
            Err(StatsError::InvalidConfidence(_))
        ));
    }

    #[test]
    fn exact_mcnemar_equals_twice_the_binomial_tail() {
        let t = mcnemar_exact_counts(1, 9);
        assert!((t.p_value - 2.0 * 11.0 / 1024.0).abs() < 1e-14);
        assert_eq!(mcnemar_exact_counts(0, 0).p_value, 1.0);
        assert_eq!(mcnemar_exact_counts(5, 5).p_value, 1.0);
        let pairs = [
            (false, true),
            (false, true),
            (true, true),
            (true, false),
            (false, false),
        ];
        let t = mcnemar_exact(&pairs).unwrap();
        assert_eq!((t.improved, t.worsened), (2, 1));
        assert!((t.p_value - 1.0).abs() < 1e-12);
        assert!(mcnemar_exact(&[]).is_err());
        // large counts stay finite
        assert!(mcnemar_exact_counts(4000, 4300).p_value < 0.05);
    }
}
