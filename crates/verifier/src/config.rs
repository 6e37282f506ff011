//! `VerifierConfig`: the verifier's settings, defaulting to the paper's
//! configuration table (supplementary "Complete Configuration"). Plain data with
//! validation; the CLI composes it from `configs/*.toml`.

use serde::{Deserialize, Serialize};

use crate::discrepancy::Distance;

/// Verifier settings. Entries marked "(paper)" are the paper's values; entries marked
/// "(ours)" fill gaps the paper leaves open and are documented where they are used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VerifierConfig {
    /// Span bound k of the rolling prediction, in control steps (paper: 8).
    pub k: usize,
    /// Standardisation floor ε for σ_d^(ℓ) and σ_r,t (paper: 1e-3).
    pub epsilon: f64,
    /// Risk-head window w, in control steps (paper: 32).
    pub window: usize,
    /// Target episode-level miscoverage α of the first intervention (paper: 0.05).
    pub alpha: f64,
    /// Trigger suppression s_min after a deployed rewrite, in control steps (paper: 8 = k).
    pub s_min: usize,
    /// Discrepancy distance (paper: cosine on pooled, normalised features).
    pub distance: Distance,
    /// Fit / calibration nominal episodes per seed (paper: 200 / 400).
    pub n_fit: usize,
    pub n_calibration: usize,
    /// (ours) m_min: per-step risk statistics are estimated only at steps reached by at
    /// least this many fit trajectories, and frozen beyond (see `conformal`).
    pub fit_min_trajectories: usize,
    /// (ours) Minimum held-out discrepancies for a span to get its own (μ_d, σ_d);
    /// sparser spans borrow a neighbour's (see `discrepancy::SpanStats`).
    pub span_min_samples: usize,
}

impl Default for VerifierConfig {
    fn default() -> Self {
        VerifierConfig {
            k: 8,
            epsilon: 1e-3,
            window: 32,
            alpha: 0.05,
            s_min: 8,
            distance: Distance::Cosine,
            n_fit: 200,
            n_calibration: 400,
            fit_min_trajectories: 20,
            span_min_samples: 20,
        }
    }
}

/// A configuration value outside its domain.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("verifier config: `{field}` {problem}")]
    Invalid {
        field: &'static str,
        problem: String,
    },
}

impl VerifierConfig {
    /// Checks every field's domain; returns the first violation.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad =
            |field: &'static str, problem: String| Err(ConfigError::Invalid { field, problem });
        if self.k == 0 {
            return bad("k", "must be at least 1".into());
        }
        if !(self.epsilon > 0.0 && self.epsilon.is_finite()) {
            return bad(
                "epsilon",
                format!("must be positive and finite, got {}", self.epsilon),
            );
        }
        if self.window == 0 {
            return bad("window", "must be at least 1".into());
        }
        if !(self.alpha > 0.0 && self.alpha < 1.0) {
            return bad(
                "alpha",
                format!("must lie strictly between 0 and 1, got {}", self.alpha),
            );
        }
        if self.n_fit == 0 || self.n_calibration == 0 {
            return bad("n_fit / n_calibration", "must be positive".into());
        }
        if self.fit_min_trajectories < 2 {
            return bad(
                "fit_min_trajectories",
                "must be at least 2 to estimate a standard deviation".into(),
            );
        }
        if self.span_min_samples < 2 {
            return bad(
                "span_min_samples",
                "must be at least 2 to estimate a standard deviation".into(),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_paper_configuration() {
        let c = VerifierConfig::default();
        assert_eq!((c.k, c.window, c.s_min), (8, 32, 8));
        assert_eq!((c.epsilon, c.alpha), (1e-3, 0.05));
        assert_eq!(c.distance, Distance::Cosine);
        assert_eq!((c.n_fit, c.n_calibration), (200, 400));
        assert!(c.validate().is_ok());
    }

    #[test]
    fn unknown_fields_are_rejected_and_missing_fields_default() {
        let err = serde_json::from_str::<VerifierConfig>(r#"{"kk": 3}"#).unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
        let c: VerifierConfig = serde_json::from_str(r#"{"k": 4, "distance": "l2"}"#).unwrap();
        assert_eq!((c.k, c.distance, c.window), (4, Distance::L2, 32));
        let back: VerifierConfig =
            serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn out_of_domain_values_fail_validation() {
        let c = VerifierConfig {
            alpha: 1.0,
            ..Default::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("alpha"));
        assert!(VerifierConfig {
            k: 0,
            ..Default::default()
        }
        .validate()
        .is_err());
        assert!(VerifierConfig {
            epsilon: 0.0,
            ..Default::default()
        }
        .validate()
        .is_err());
    }
}
