//! Split functional conformal calibration of the risk trigger: per-step risk
//! statistics on a fit pool, the sup-standardised score κ on a disjoint calibration
//! pool, the finite-sample quantile q̂_α, the threshold δ_t = μ_r,t + q̂_α σ̃_r,t
//! (main Eq. threshold) and the standardised exceedance (Eq. exceedance); plus the
//! validation-tuned constant-threshold baseline, which is *not* conformal.
//! It consumes risk trajectories; it does not compute risks.
//!
//! # Steps, horizons and the extension rule
//!
//! A risk trajectory is a slice `r[0..T)`, one value per monitored control step from
//! the episode's first monitored step. Trajectories have different lengths, so fewer
//! fit trajectories reach late steps. [`RiskProfile::fit`] estimates (μ_r,t, σ_r,t) only
//! at steps reached by at least `m_min` fit trajectories. Reach is non-increasing in
//! t, so these steps are a prefix `0..T_fit` (the *fit horizon*). For t ≥ T_fit the
//! statistics are **frozen**: μ_r,t = μ_r,T_fit−1 and σ̃_r,t = σ̃_r,T_fit−1.
//!
//! The extension is a fixed function of the fit pool alone, and the very same
//! [`RiskProfile`] standardises calibration scores (κ takes the sup over the whole
//! calibration trajectory, including steps past T_fit) and deployment risks. So
//! calibration and deployment scores are produced by one fixed map and stay
//! exchangeable: the bound Pr(∃t: r_t > δ_t | nominal success) ≤ α holds for episodes
//! of any length drawn like the calibration episodes. [`Calibration`] records the
//! longest calibration trajectory (`max_calibrated_horizon`) so callers can flag
//! deployment episodes that run longer than anything the quantile has seen.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// Version of the on-disk calibration format; bump when fields change meaning.
pub const CALIBRATION_FORMAT_VERSION: u32 = 1;

/// Errors of fitting, calibration and calibration-file handling.
#[derive(Debug, thiserror::Error)]
pub enum ConformalError {
    #[error("alpha must lie strictly between 0 and 1, got {0}")]
    InvalidAlpha(f64),
    #[error("epsilon must be positive and finite, got {0}")]
    InvalidEpsilon(f64),
    #[error("m_min must be at least 2 to estimate a standard deviation, got {0}")]
    InvalidMinTrajectories(usize),
    #[error("fit pool too small: {available} trajectories reach step 0 but m_min = {required}")]
    FitPoolTooSmall { available: usize, required: usize },
    #[error("{0} pool is empty")]
    EmptyPool(&'static str),
    #[error("non-finite risk {value} in {pool} trajectory {trajectory} at step {step}")]
    NonFiniteRisk {
        pool: &'static str,
        trajectory: usize,
        step: usize,
        value: f64,
    },
    #[error("target first-alarm rate must lie in [0, 1), got {0}")]
    InvalidTargetRate(f64),
    #[error("calibration was made for {key} {found}, loaded {key} is {expected}: run `checkvla calibrate`")]
    ProvenanceMismatch {
        key: String,
        found: String,
        expected: String,
    },
    #[error("calibration records no {key} (loaded {key} is {expected}): run `checkvla calibrate`")]
    ProvenanceMissing { key: String, expected: String },
    #[error("calibration format version {found}, this build reads version {expected}: run `checkvla calibrate`")]
    FormatVersion { found: u32, expected: u32 },
    #[error("calibration is inconsistent: {0}")]
    Inconsistent(String),
    #[error("calibration JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("calibration file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

fn check_finite<T: AsRef<[f64]>>(pool: &'static str, trajs: &[T]) -> Result<(), ConformalError> {
    for (i, tr) in trajs.iter().enumerate() {
        if let Some((t, &v)) = tr.as_ref().iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ConformalError::NonFiniteRisk {
                pool,
                trajectory: i,
                step: t,
                value: v,
            });
        }
    }
    Ok(())
}

/// Per-step risk statistics (μ_r,t, σ̃_r,t) fitted on nominal-success trajectories,
/// with the frozen extension past the fit horizon (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskProfile {
    /// μ_r,t: mean risk over fit trajectories reaching t. (T_fit,)
    pub mu: Vec<f64>,
    /// σ̃_r,t = max(σ_r,t, ε), σ the sample (n − 1) standard deviation. (T_fit,)
    pub sigma_tilde: Vec<f64>,
    /// Number of fit trajectories reaching t (all ≥ `min_trajectories`). (T_fit,)
    pub reach: Vec<usize>,
    /// ε, the floor of σ̃.
    pub epsilon: f64,
    /// m_min of the extension rule.
    pub min_trajectories: usize,
    /// Number of fit trajectories.
    pub n_fit: usize,
    /// Length of the longest fit trajectory (≥ T_fit).
    pub fit_longest: usize,
}

impl RiskProfile {
    /// Fits the profile; errors if fewer than `min_trajectories` (≥ 2) fit trajectories
    /// are non-empty, on ε ≤ 0 and on non-finite risks.
    pub fn fit<T: AsRef<[f64]>>(
        fit: &[T],
        epsilon: f64,
        min_trajectories: usize,
    ) -> Result<Self, ConformalError> {
        if !(epsilon > 0.0 && epsilon.is_finite()) {
            return Err(ConformalError::InvalidEpsilon(epsilon));
        }
        if min_trajectories < 2 {
            return Err(ConformalError::InvalidMinTrajectories(min_trajectories));
        }
        check_finite("fit", fit)?;
        let longest = fit.iter().map(|t| t.as_ref().len()).max().unwrap_or(0);
        let (mut mu, mut sigma_tilde, mut reach) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..longest {
            // Welford over the trajectories reaching t
            let (mut n, mut mean, mut m2) = (0usize, 0.0_f64, 0.0_f64);
            for tr in fit {
                if let Some(&r) = tr.as_ref().get(t) {
                    n += 1;
                    let delta = r - mean;
                    mean += delta / n as f64;
                    m2 += delta * (r - mean);
                }
            }
            if n < min_trajectories {
                break;
            }
            let sd = (m2 / (n - 1) as f64).sqrt();
            mu.push(mean);
            sigma_tilde.push(sd.max(epsilon));
            reach.push(n);
        }
        if mu.is_empty() {
            let available = fit.iter().filter(|t| !t.as_ref().is_empty()).count();
            return Err(ConformalError::FitPoolTooSmall {
                available,
                required: min_trajectories,
            });
        }
        Ok(RiskProfile {
            mu,
            sigma_tilde,
            reach,
            epsilon,
            min_trajectories,
            n_fit: fit.len(),
            fit_longest: longest,
        })
    }

    /// T_fit: steps 0..T_fit have their own statistics; later steps use step T_fit − 1's.
    pub fn fit_horizon(&self) -> usize {
        self.mu.len()
    }

    /// The index whose statistics step `t` uses: min(t, T_fit − 1).
    pub fn stat_index(&self, t: usize) -> usize {
        t.min(self.mu.len().saturating_sub(1))
    }

    /// μ_r,t (frozen past the fit horizon).
    pub fn mu(&self, t: usize) -> f64 {
        self.mu.get(self.stat_index(t)).copied().unwrap_or(f64::NAN)
    }

    /// σ̃_r,t (frozen past the fit horizon).
    pub fn sigma_tilde(&self, t: usize) -> f64 {
        self.sigma_tilde
            .get(self.stat_index(t))
            .copied()
            .unwrap_or(f64::NAN)
    }

    /// (r − μ_r,t) / σ̃_r,t.
    pub fn standardized(&self, t: usize, r: f64) -> f64 {
        (r - self.mu(t)) / self.sigma_tilde(t)
    }

    /// κ = sup_t (r_t − μ_r,t)/σ̃_r,t over the whole trajectory; −∞ for an empty one
    /// (which can never alarm). NaN risks are skipped (validate upstream).
    pub fn score(&self, risks: &[f64]) -> f64 {
        risks
            .iter()
            .enumerate()
            .map(|(t, &r)| self.standardized(t, r))
            .filter(|z| !z.is_nan())
            .fold(f64::NEG_INFINITY, f64::max)
    }

    fn check(&self) -> Result<(), ConformalError> {
        let t = self.mu.len();
        if t == 0 || self.sigma_tilde.len() != t || self.reach.len() != t {
            return Err(ConformalError::Inconsistent(format!(
                "profile vectors have lengths {} / {} / {}",
                t,
                self.sigma_tilde.len(),
                self.reach.len()
            )));
        }
        if self
            .sigma_tilde
            .iter()
            .any(|s| !(*s > 0.0 && s.is_finite()))
            || self.mu.iter().any(|m| !m.is_finite())
        {
            return Err(ConformalError::Inconsistent(
                "non-finite μ or non-positive σ̃".into(),
            ));
        }
        Ok(())
    }
}

/// Where q̂_α came from: the 1-based order-statistic index ⌈(n+1)(1−α)⌉ of n scores.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuantileInfo {
    pub alpha: f64,
    /// Number of calibration scores.
    pub n: usize,
    /// ⌈(n+1)(1−α)⌉, 1-based.
    pub index: usize,
    /// `index > n`: q̂ = +∞ and the trigger never fires (n too small for this α).
    pub infinite: bool,
}

/// ⌈(n+1)(1−α)⌉ computed so that float error cannot push an exact integer up by one
/// (e.g. n = 19, α = 0.05 gives 19, not 20): products within 1e-9 of an integer round to it.
pub fn conformal_quantile_index(n: usize, alpha: f64) -> Result<usize, ConformalError> {
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(ConformalError::InvalidAlpha(alpha));
    }
    let x = (n as f64 + 1.0) * (1.0 - alpha);
    let r = x.round();
    let idx = if (x - r).abs() <= 1e-9 * x.max(1.0) {
        r
    } else {
        x.ceil()
    };
    Ok(idx.max(1.0) as usize)
}

/// q̂_α = the ⌈(n+1)(1−α)⌉-th smallest score (1-based), +∞ when that index exceeds n.
/// NaN scores are an error. An empty score set gives q̂ = +∞ (index 1 > 0).
pub fn conformal_quantile(
    scores: &[f64],
    alpha: f64,
) -> Result<(f64, QuantileInfo), ConformalError> {
    let n = scores.len();
    let index = conformal_quantile_index(n, alpha)?;
    if let Some(i) = scores.iter().position(|s| s.is_nan()) {
        return Err(ConformalError::NonFiniteRisk {
            pool: "calibration score",
            trajectory: i,
            step: 0,
            value: f64::NAN,
        });
    }
    let info = QuantileInfo {
        alpha,
        n,
        index,
        infinite: index > n,
    };
    if info.infinite {
        return Ok((f64::INFINITY, info));
    }
    let mut sorted = scores.to_vec();
    sorted.sort_by(f64::total_cmp);
    Ok((sorted[index - 1], info))
}

/// Everything the online trigger needs, plus provenance. Serialises to JSON;
/// q̂ = ±∞ is written as the string "inf" / "-inf".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// [`CALIBRATION_FORMAT_VERSION`] at creation.
    pub format_version: u32,
    /// Fit-pool statistics and the extension rule.
    pub profile: RiskProfile,
    /// q̂_α.
    #[serde(with = "extended_f64")]
    pub q_hat: f64,
    pub quantile: QuantileInfo,
    /// Length of the longest calibration trajectory: steps ≥ this were never seen by
    /// the quantile (the bound still holds marginally; flag such episodes).
    pub max_calibrated_horizon: usize,
    /// Free-form provenance, e.g. `checkpoint` → hash, `config` → hash, `seeds` → range.
    pub provenance: BTreeMap<String, String>,
}

/// Fits q̂_α on the calibration pool with a fixed `profile` (fitted on a disjoint
/// pool). Errors on an empty calibration pool, bad α or non-finite risks; a
/// too-small pool is *not* an error: it yields q̂ = +∞ with `quantile.infinite`.
pub fn calibrate<T: AsRef<[f64]>>(
    profile: RiskProfile,
    calibration: &[T],
    alpha: f64,
    provenance: BTreeMap<String, String>,
) -> Result<Calibration, ConformalError> {
    conformal_quantile_index(calibration.len(), alpha)?;
    profile.check()?;
    if calibration.is_empty() {
        return Err(ConformalError::EmptyPool("calibration"));
    }
    check_finite("calibration", calibration)?;
    let scores: Vec<f64> = calibration
        .iter()
        .map(|t| profile.score(t.as_ref()))
        .collect();
    let (q_hat, quantile) = conformal_quantile(&scores, alpha)?;
    let max_calibrated_horizon = calibration
        .iter()
        .map(|t| t.as_ref().len())
        .max()
        .unwrap_or(0);
    Ok(Calibration {
        format_version: CALIBRATION_FORMAT_VERSION,
        profile,
        q_hat,
        quantile,
        max_calibrated_horizon,
        provenance,
    })
}

impl Calibration {
    /// α of the quantile.
    pub fn alpha(&self) -> f64 {
        self.quantile.alpha
    }

    /// δ_t = μ_r,t + q̂ σ̃_r,t (+∞ when q̂ = +∞). For display; decisions use
    /// [`Calibration::is_alarm`], which compares in standardised form exactly as κ was formed.
    pub fn threshold(&self, t: usize) -> f64 {
        self.profile.mu(t) + self.q_hat * self.profile.sigma_tilde(t)
    }

    /// (r − μ_r,t)/σ̃_r,t.
    pub fn standardized(&self, t: usize, r: f64) -> f64 {
        self.profile.standardized(t, r)
    }

    /// r_t > δ_t, evaluated as (r_t − μ_r,t)/σ̃_r,t > q̂. NaN never alarms.
    pub fn is_alarm(&self, t: usize, r: f64) -> bool {
        self.standardized(t, r) > self.q_hat
    }

    /// e = ((r − μ_r,t)/σ̃_r,t − q̂)_+ (main Eq. exceedance); 0 when q̂ = +∞ or r is NaN.
    pub fn exceedance(&self, t: usize, r: f64) -> f64 {
        let e = self.standardized(t, r) - self.q_hat;
        if e > 0.0 {
            e
        } else {
            0.0
        }
    }

    /// t* = min{t : r_t > δ_t}, or `None`.
    pub fn first_alarm(&self, risks: &[f64]) -> Option<usize> {
        risks
            .iter()
            .enumerate()
            .position(|(t, &r)| self.is_alarm(t, r))
    }

    /// Whether step t lies past the longest calibration trajectory.
    pub fn beyond_calibrated_horizon(&self, t: usize) -> bool {
        t >= self.max_calibrated_horizon
    }

    /// Whether step t uses frozen statistics (t ≥ T_fit).
    pub fn beyond_fit_horizon(&self, t: usize) -> bool {
        t >= self.profile.fit_horizon()
    }

    /// Pretty JSON.
    pub fn to_json(&self) -> Result<String, ConformalError> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    /// Parses and checks the format version and internal consistency.
    pub fn from_json(s: &str) -> Result<Self, ConformalError> {
        let c: Calibration = serde_json::from_str(s)?;
        if c.format_version != CALIBRATION_FORMAT_VERSION {
            return Err(ConformalError::FormatVersion {
                found: c.format_version,
                expected: CALIBRATION_FORMAT_VERSION,
            });
        }
        c.profile.check()?;
        let idx = conformal_quantile_index(c.quantile.n, c.quantile.alpha)?;
        if idx != c.quantile.index
            || c.quantile.infinite != (idx > c.quantile.n)
            || c.quantile.infinite != (c.q_hat == f64::INFINITY)
        {
            return Err(ConformalError::Inconsistent(format!(
                "quantile record {:?} with q̂ = {}",
                c.quantile, c.q_hat
            )));
        }
        Ok(c)
    }

    /// Writes [`Calibration::to_json`] to `path` atomically (a temporary file beside it,
    /// then a rename), so an interrupted write never leaves a half calibration behind.
    pub fn save(&self, path: &Path) -> Result<(), ConformalError> {
        let io = |source| ConformalError::Io {
            path: path.display().to_string(),
            source,
        };
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, self.to_json()?).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads a calibration file (no provenance check; see [`Calibration::load_verified`]).
    pub fn load(path: &Path) -> Result<Self, ConformalError> {
        let s = std::fs::read_to_string(path).map_err(|source| ConformalError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json(&s)
    }

    /// Checks that every `(key, expected)` pair matches the recorded provenance, e.g.
    /// `[("checkpoint", hash)]`; the first mismatch or missing key is the error.
    pub fn verify_provenance<'a, I>(&self, expected: I) -> Result<(), ConformalError>
    where
        I: IntoIterator<Item = (&'a str, &'a str)>,
    {
        for (key, want) in expected {
            match self.provenance.get(key) {
                None => {
                    return Err(ConformalError::ProvenanceMissing {
                        key: key.into(),
                        expected: want.into(),
                    })
                }
                Some(found) if found != want => {
                    return Err(ConformalError::ProvenanceMismatch {
                        key: key.into(),
                        found: found.clone(),
                        expected: want.into(),
                    })
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// [`Calibration::load`] then [`Calibration::verify_provenance`].
    pub fn load_verified<'a, I>(path: &Path, expected: I) -> Result<Self, ConformalError>
    where
        I: IntoIterator<Item = (&'a str, &'a str)>,
    {
        let c = Self::load(path)?;
        c.verify_provenance(expected)?;
        Ok(c)
    }
}

/// The constant-threshold baseline: one scalar c, alarm when r_t > c. Tuned on a
/// validation pool so the fraction of trajectories with any r_t > c is the largest
/// value ≤ the target rate. An empirical quantile, **not** conformally calibrated:
/// it carries no finite-sample guarantee.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConstantThreshold {
    #[serde(with = "extended_f64")]
    pub threshold: f64,
    /// Requested first-alarm rate.
    pub target_rate: f64,
    /// First-alarm rate on the validation pool at `threshold`.
    pub achieved_rate: f64,
    pub n_validation: usize,
}

impl ConstantThreshold {
    /// r > c.
    pub fn is_alarm(&self, r: f64) -> bool {
        r > self.threshold
    }

    /// First t with r_t > c.
    pub fn first_alarm(&self, risks: &[f64]) -> Option<usize> {
        risks.iter().position(|&r| self.is_alarm(r))
    }
}

/// Tunes [`ConstantThreshold`]: with m_i = max_t r_t (−∞ for an empty trajectory)
/// sorted in decreasing order and a = ⌊target · n⌋ allowed alarms, c = m_(a)
/// (0-based), so that #{m_i > c} ≤ a, with equality unless scores tie.
pub fn tune_constant_threshold<T: AsRef<[f64]>>(
    validation: &[T],
    target_rate: f64,
) -> Result<ConstantThreshold, ConformalError> {
    if !(0.0..1.0).contains(&target_rate) {
        return Err(ConformalError::InvalidTargetRate(target_rate));
    }
    if validation.is_empty() {
        return Err(ConformalError::EmptyPool("validation"));
    }
    check_finite("validation", validation)?;
    let mut maxima: Vec<f64> = validation
        .iter()
        .map(|t| t.as_ref().iter().copied().fold(f64::NEG_INFINITY, f64::max))
        .collect();
    maxima.sort_by(|a, b| b.total_cmp(a));
    let n = maxima.len();
    let allowed = ((target_rate * n as f64) + 1e-9).floor() as usize;
    let threshold = maxima[allowed.min(n - 1)];
    let alarms = maxima.iter().filter(|&&m| m > threshold).count();
    Ok(ConstantThreshold {
        threshold,
        target_rate,
        achieved_rate: alarms as f64 / n as f64,
        n_validation: n,
    })
}

/// Serde for f64 that may be ±∞ or NaN: finite values as JSON numbers, the rest as
/// the strings "inf", "-inf", "nan".
mod extended_f64 {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else if v.is_nan() {
            s.serialize_str("nan")
        } else if *v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Num(f64),
        Str(String),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Repr::deserialize(d)? {
            Repr::Num(x) => Ok(x),
            Repr::Str(s) => match s.as_str() {
                "inf" | "+inf" | "infinity" => Ok(f64::INFINITY),
                "-inf" | "-infinity" => Ok(f64::NEG_INFINITY),
                "nan" => Ok(f64::NAN),
                other => Err(serde::de::Error::custom(format!(
                    "expected a number, \"inf\", \"-inf\" or \"nan\", got {other:?}"
                ))),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prov(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn quantile_index_is_the_ceiling_of_n_plus_one_times_one_minus_alpha() {
        assert_eq!(conformal_quantile_index(19, 0.05).unwrap(), 19);
        assert_eq!(conformal_quantile_index(99, 0.05).unwrap(), 95);
        assert_eq!(conformal_quantile_index(400, 0.05).unwrap(), 381);
        assert_eq!(conformal_quantile_index(10, 0.05).unwrap(), 11);
        assert_eq!(conformal_quantile_index(9, 0.1).unwrap(), 9);
        assert!(conformal_quantile_index(10, 0.0).is_err());
        assert!(conformal_quantile_index(10, 1.0).is_err());
    }

    #[test]
    fn quantile_is_infinite_when_the_calibration_pool_is_too_small() {
        let scores: Vec<f64> = (0..10).map(|i| i as f64).collect();
        let (q, info) = conformal_quantile(&scores, 0.05).unwrap();
        assert_eq!(q, f64::INFINITY);
        assert_eq!((info.n, info.index, info.infinite), (10, 11, true));
        let scores: Vec<f64> = (0..19).map(|i| i as f64).collect();
        let (q, info) = conformal_quantile(&scores, 0.05).unwrap();
        assert_eq!((q, info.index, info.infinite), (18.0, 19, false));
    }

    #[test]
    fn quantile_is_non_increasing_in_alpha() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let n = rng.gen_range(1..300);
            // coarse values so that ties occur
            let scores: Vec<f64> = (0..n)
                .map(|_| (rng.gen_range(-30..30) as f64) / 10.0)
                .collect();
            let mut prev = f64::INFINITY;
            for i in 1..200 {
                let alpha = i as f64 / 200.0;
                let (q, info) = conformal_quantile(&scores, alpha).unwrap();
                assert!(q <= prev, "n = {n}, alpha = {alpha}: {q} > {prev}");
                assert_eq!(info.infinite, q == f64::INFINITY);
                prev = q;
            }
        }
    }

    #[test]
    fn threshold_and_exceedance_follow_the_equations() {
        let fit = vec![vec![0.1, 0.2], vec![0.3, 0.6]];
        let p = RiskProfile::fit(&fit, 1e-3, 2).unwrap();
        assert!((p.mu(0) - 0.2).abs() < 1e-12 && (p.mu(1) - 0.4).abs() < 1e-12);
        let s0 = (0.02_f64).sqrt(); // sample sd of {0.1, 0.3}
        assert!((p.sigma_tilde(0) - s0).abs() < 1e-12);
        let cal = vec![vec![0.2 + 1.5 * s0, 0.0]; 19];
        let c = calibrate(p, &cal, 0.05, BTreeMap::new()).unwrap();
        assert!((c.q_hat - 1.5).abs() < 1e-9);
        // δ_t = μ + q̂ σ̃
        assert!((c.threshold(0) - (0.2 + 1.5 * s0)).abs() < 1e-12);
        // e = ((r − μ)/σ̃ − q̂)_+
        let r = 0.2 + 2.5 * s0;
        assert!((c.exceedance(0, r) - 1.0).abs() < 1e-9);
        assert_eq!(c.exceedance(0, 0.2), 0.0);
        assert!(c.is_alarm(0, r) && !c.is_alarm(0, 0.2));
        assert_eq!(c.first_alarm(&[0.0, 0.0, r]), None); // step 2 uses step 1's stats: σ̃ = sd{0.2,0.6}
        assert_eq!(c.first_alarm(&[0.0, 0.4 + 2.0 * 0.08_f64.sqrt()]), Some(1));
    }

    #[test]
    fn sigma_is_floored_at_epsilon() {
        let fit = vec![vec![0.5, 0.5, 0.5]; 4];
        let p = RiskProfile::fit(&fit, 1e-3, 2).unwrap();
        assert_eq!(p.sigma_tilde, vec![1e-3; 3]);
        assert!((p.standardized(1, 0.501) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn statistics_are_frozen_past_the_last_step_reached_by_m_min_fit_trajectories() {
        let fit = vec![
            vec![0.0, 1.0, 2.0, 9.0],
            vec![0.2, 1.2, 2.2],
            vec![0.4, 1.4],
        ];
        let p = RiskProfile::fit(&fit, 1e-3, 2).unwrap();
        assert_eq!(p.fit_horizon(), 3); // step 3 reached by one trajectory only
        assert_eq!(p.reach, vec![3, 3, 2]);
        assert_eq!(p.fit_longest, 4);
        assert_eq!(p.mu(3), p.mu(2));
        assert_eq!(p.mu(1000), p.mu(2));
        assert_eq!(p.sigma_tilde(1000), p.sigma_tilde(2));
        // the calibration score uses the same extension: a spike at step 5 counts
        let cal = [vec![2.1, 2.1, 2.1, 2.1, 2.1, 50.0]];
        let z = (50.0 - p.mu(2)) / p.sigma_tilde(2);
        assert!((p.score(&cal[0]) - z).abs() < 1e-9);
        let c = calibrate(p, &cal, 0.4, BTreeMap::new()).unwrap();
        assert_eq!(c.max_calibrated_horizon, 6);
        assert!(c.beyond_fit_horizon(3) && !c.beyond_fit_horizon(2));
        assert!(c.beyond_calibrated_horizon(6) && !c.beyond_calibrated_horizon(5));
    }

    #[test]
    fn fitting_rejects_small_pools_bad_epsilon_and_non_finite_risks() {
        let one = vec![vec![0.1, 0.2]];
        assert!(matches!(
            RiskProfile::fit(&one, 1e-3, 2),
            Err(ConformalError::FitPoolTooSmall {
                available: 1,
                required: 2
            })
        ));
        let two = vec![vec![0.1], vec![0.2]];
        assert!(matches!(
            RiskProfile::fit(&two, 0.0, 2),
            Err(ConformalError::InvalidEpsilon(_))
        ));
        assert!(matches!(
            RiskProfile::fit(&two, 1e-3, 1),
            Err(ConformalError::InvalidMinTrajectories(1))
        ));
        let nan = vec![vec![0.1], vec![f64::NAN]];
        assert!(matches!(
            RiskProfile::fit(&nan, 1e-3, 2),
            Err(ConformalError::NonFiniteRisk { trajectory: 1, .. })
        ));
        let p = RiskProfile::fit(&two, 1e-3, 2).unwrap();
        let empty: Vec<Vec<f64>> = vec![];
        assert!(matches!(
            calibrate(p.clone(), &empty, 0.05, BTreeMap::new()),
            Err(ConformalError::EmptyPool(_))
        ));
        assert!(matches!(
            calibrate(p, &two, 1.5, BTreeMap::new()),
            Err(ConformalError::InvalidAlpha(_))
        ));
    }

    #[test]
    fn calibration_round_trips_through_json_including_an_infinite_quantile() {
        let fit = vec![
            vec![0.1, 0.2, 0.3],
            vec![0.3, 0.1, 0.2],
            vec![0.2, 0.2, 0.2],
        ];
        let p = RiskProfile::fit(&fit, 1e-3, 2).unwrap();
        let cal = vec![vec![0.25, 0.3]; 5];
        let c = calibrate(p, &cal, 0.05, prov(&[("checkpoint", "abc123")])).unwrap();
        assert!(c.quantile.infinite && c.q_hat.is_infinite());
        assert!(!c.is_alarm(0, 1e9) && c.exceedance(0, 1e9) == 0.0);
        let json = c.to_json().unwrap();
        assert!(json.contains("\"inf\""), "{json}");
        let back = Calibration::from_json(&json).unwrap();
        assert_eq!(back, c);
        let cal = vec![vec![0.25, 0.3]; 40];
        let c = calibrate(back.profile, &cal, 0.05, BTreeMap::new()).unwrap();
        assert_eq!(Calibration::from_json(&c.to_json().unwrap()).unwrap(), c);
    }

    #[test]
    fn loading_checks_provenance_and_says_how_to_fix_a_mismatch() {
        let fit = vec![vec![0.1, 0.2], vec![0.3, 0.1]];
        let p = RiskProfile::fit(&fit, 1e-3, 2).unwrap();
        let c = calibrate(
            p,
            &vec![vec![0.2]; 30],
            0.05,
            prov(&[("checkpoint", "X"), ("config", "cfg1")]),
        )
        .unwrap();
        let dir = std::env::temp_dir().join(format!("checkvla-cal-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("calibration.json");
        c.save(&path).unwrap();
        assert!(
            Calibration::load_verified(&path, [("checkpoint", "X"), ("config", "cfg1")]).is_ok()
        );
        let err = Calibration::load_verified(&path, [("checkpoint", "Y")]).unwrap_err();
        assert_eq!(err.to_string(), "calibration was made for checkpoint X, loaded checkpoint is Y: run `checkvla calibrate`");
        let err = Calibration::load_verified(&path, [("world_model", "W")]).unwrap_err();
        assert!(
            matches!(err, ConformalError::ProvenanceMissing { .. }),
            "{err}"
        );
        let err = Calibration::load(&dir.join("missing.json")).unwrap_err();
        assert!(matches!(err, ConformalError::Io { .. }));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn from_json_rejects_a_tampered_quantile_record_and_other_versions() {
        let fit = vec![vec![0.1, 0.2], vec![0.3, 0.1]];
        let p = RiskProfile::fit(&fit, 1e-3, 2).unwrap();
        let c = calibrate(p, &vec![vec![0.2]; 30], 0.05, BTreeMap::new()).unwrap();
        let mut bad = c.clone();
        bad.quantile.index = 3;
        assert!(matches!(
            Calibration::from_json(&bad.to_json().unwrap()),
            Err(ConformalError::Inconsistent(_))
        ));
        let mut old = c;
        old.format_version = 0;
        assert!(matches!(
            Calibration::from_json(&old.to_json().unwrap()),
            Err(ConformalError::FormatVersion { .. })
        ));
        assert!(Calibration::from_json("{\"format_version\": 1}").is_err());
    }

    #[test]
    fn constant_threshold_hits_the_target_rate_on_validation() {
        let val: Vec<Vec<f64>> = (0..100).map(|i| vec![0.0, i as f64 / 100.0, 0.0]).collect();
        let c = tune_constant_threshold(&val, 0.05).unwrap();
        assert!((c.achieved_rate - 0.05).abs() < 1e-12, "{c:?}");
        assert_eq!(c.threshold, 0.94);
        let fired = val.iter().filter(|t| c.first_alarm(t).is_some()).count();
        assert_eq!(fired, 5);
        let z = tune_constant_threshold(&val, 0.0).unwrap();
        assert_eq!((z.threshold, z.achieved_rate), (0.99, 0.0));
        assert!(tune_constant_threshold(&val, 1.0).is_err());
        let empty: Vec<Vec<f64>> = vec![];
        assert!(tune_constant_threshold(&empty, 0.05).is_err());
    }
}
