//! `checkvla calibrate`: split functional conformal calibration on shadow-mode nominal
//! episodes (paper Eqs. 5-7 and supplementary "Verifier Training and Calibration Details"):
//! fit pool → per-step (μ, σ̃); calibration pool → q̂_α; a disjoint held-out pool → the
//! empirical episode FWER with an exact (Clopper-Pearson) 95% interval. Only nominal successes
//! enter any pool; failures are counted and discarded.

use std::collections::BTreeMap;

use anyhow::Result;
use checkvla_stats::metrics::{episode_fwer, NominalEpisode, Rate};
use checkvla_verifier::conformal::{calibrate, Calibration, RiskProfile};
use serde::{Deserialize, Serialize};

/// One shadow-mode episode's risk trajectory r_0..r_{T-1} (decision index t = tick − first
/// monitored tick) and whether it succeeded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShadowEpisode {
    pub task: String,
    pub kitchen_seed: u64,
    pub episode_seed: u64,
    pub success: bool,
    pub risks: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoolCounts {
    pub run: usize,
    pub kept: usize,
    pub discarded_failures: usize,
}

impl PoolCounts {
    fn of(eps: &[ShadowEpisode]) -> PoolCounts {
        let kept = eps.iter().filter(|e| e.success).count();
        PoolCounts {
            run: eps.len(),
            kept,
            discarded_failures: eps.len() - kept,
        }
    }
}

/// What `calibrate` reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    pub alpha: f64,
    pub fit: PoolCounts,
    pub calibration: PoolCounts,
    pub holdout: PoolCounts,
    /// ⌈(n+1)(1−α)⌉
    pub order_statistic_index: usize,
    pub q_hat: f64,
    /// the index exceeded n: q̂ = +∞ and no alarm can fire
    pub q_hat_infinite: bool,
    /// empirical episode FWER on the held-out nominal successes
    pub holdout_fwer: Option<Rate>,
    /// held-out episodes longer than any calibration episode (statistics frozen there)
    pub holdout_beyond_calibrated_horizon: usize,
}

/// Fit, calibrate and evaluate from the three pools' shadow episodes.
pub fn calibrate_pools(
    fit: &[ShadowEpisode],
    cal: &[ShadowEpisode],
    holdout: &[ShadowEpisode],
    alpha: f64,
    epsilon: f64,
    fit_min_trajectories: usize,
    provenance: BTreeMap<String, String>,
) -> Result<(Calibration, CalibrationReport)> {
    let keep = |eps: &[ShadowEpisode]| -> Vec<Vec<f64>> {
        eps.iter()
            .filter(|e| e.success)
            .map(|e| e.risks.clone())
            .collect()
    };
    let fit_r = keep(fit);
    let cal_r = keep(cal);
    let hold_r = keep(holdout);
    if fit_r.is_empty() {
        anyhow::bail!("the fit pool has no nominal successes ({} episodes run): the policy fails every episode", fit.len());
    }
    let m_min = fit_min_trajectories.min(fit_r.len()).max(1);
    let profile = RiskProfile::fit(&fit_r, epsilon, m_min)?;
    let calibration = calibrate(profile, &cal_r, alpha, provenance)?;
    let nominal: Vec<NominalEpisode> = hold_r
        .iter()
        .enumerate()
        .map(|(i, r)| NominalEpisode {
            id: i.to_string(),
            horizon_steps: r.len() as u64,
            nominal_success: true,
            first_alarm_step: calibration.first_alarm(r).map(|t| t as u64),
        })
        .collect();
    let beyond = hold_r
        .iter()
        .filter(|r| calibration.beyond_calibrated_horizon(r.len().saturating_sub(1)))
        .count();
    let report = CalibrationReport {
        alpha,
        fit: PoolCounts::of(fit),
        calibration: PoolCounts::of(cal),
        holdout: PoolCounts::of(holdout),
        order_statistic_index: calibration.quantile.index,
        q_hat: calibration.q_hat,
        q_hat_infinite: calibration.quantile.infinite,
        holdout_fwer: episode_fwer(&nominal),
        holdout_beyond_calibrated_horizon: beyond,
    };
    Ok((calibration, report))
}

impl CalibrationReport {
    /// Human-readable summary lines.
    pub fn lines(&self) -> Vec<String> {
        let mut out = vec![
            format!(
                "pools (run / kept nominal successes): fit {}/{}, calibration {}/{}, held-out {}/{}",
                self.fit.run, self.fit.kept, self.calibration.run, self.calibration.kept, self.holdout.run, self.holdout.kept
            ),
            if self.q_hat_infinite {
                format!(
                    "q̂_α = +∞: the order-statistic index {} exceeds n = {} (need n ≥ {} for α = {}); no alarm can fire",
                    self.order_statistic_index,
                    self.calibration.kept,
                    ((1.0 - self.alpha) / self.alpha).ceil(),
                    self.alpha
                )
            } else {
                format!(
                    "q̂_α = {:.4} (order statistic {} of n = {}, α = {})",
                    self.q_hat, self.order_statistic_index, self.calibration.kept, self.alpha
                )
            },
        ];
        match &self.holdout_fwer {
            Some(r) => out.push(format!(
                "held-out episode FWER = {:.3} ({}/{}), exact 95% interval [{:.3}, {:.3}] (target α = {})",
                r.rate, r.count, r.total, r.interval.lo, r.interval.hi, self.alpha
            )),
            None => out.push("held-out episode FWER: no nominal successes in the held-out pool".to_string()),
        }
        if self.holdout_beyond_calibrated_horizon > 0 {
            out.push(format!(
                "{} held-out episodes ran longer than every calibration episode (statistics frozen there)",
                self.holdout_beyond_calibrated_horizon
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn pool(n: usize, seed: u64) -> Vec<ShadowEpisode> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                let len = rng.gen_range(40..80);
                let mut r = 0.1;
                let risks = (0..len)
                    .map(|t| {
                        r = 0.8 * r + 0.2 * (0.1 + 0.002 * t as f64) + 0.05 * rng.gen::<f64>();
                        r
                    })
                    .collect();
                ShadowEpisode {
                    task: "t".into(),
                    kitchen_seed: 0,
                    episode_seed: i as u64,
                    success: i % 7 != 3,
                    risks,
                }
            })
            .collect()
    }

    #[test]
    fn calibration_keeps_only_successes_and_bounds_the_held_out_fwer() {
        let (cal, rep) = calibrate_pools(
            &pool(120, 1),
            &pool(240, 2),
            &pool(300, 3),
            0.1,
            1e-3,
            20,
            BTreeMap::new(),
        )
        .unwrap();
        assert!(rep.fit.discarded_failures > 0 && rep.fit.kept + rep.fit.discarded_failures == 120);
        assert!(!rep.q_hat_infinite && cal.q_hat.is_finite());
        let fwer = rep.holdout_fwer.unwrap();
        assert!(fwer.interval.lo <= 0.1, "{fwer:?}");
        assert!(fwer.rate < 0.2, "{fwer:?}");
        assert!(rep.lines().iter().any(|l| l.contains("FWER")));
    }

    #[test]
    fn a_too_small_calibration_pool_says_q_hat_is_infinite() {
        let (_, rep) = calibrate_pools(
            &pool(40, 1),
            &pool(10, 2),
            &pool(20, 3),
            0.05,
            1e-3,
            20,
            BTreeMap::new(),
        )
        .unwrap();
        assert!(rep.q_hat_infinite);
        assert!(rep.lines()[1].contains("+∞"));
        assert_eq!(rep.holdout_fwer.unwrap().count, 0);
    }
}
