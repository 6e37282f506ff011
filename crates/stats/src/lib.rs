//! checkvla-stats: the statistics the evaluation reports — exact and score
//! binomial intervals, exact McNemar, paired and hierarchical bootstraps, AUPRC and
//! ROC-AUC, and the paper's episode metrics (supplementary "Metric Definitions").
//! Pure computation on slices of records: no files, no global RNG, no MuJoCo.

pub mod binomial;
pub mod bootstrap;
pub mod metrics;
pub mod ranking;
pub mod special;
pub mod summary;

pub use binomial::{
    clopper_pearson, mcnemar_exact, mcnemar_exact_counts, wilson, Interval, McNemar,
};
pub use bootstrap::{
    hierarchical_paired_bootstrap, paired_bootstrap, BootstrapInterval, BootstrapOptions, Paired,
    TaskPairs, TaskWeighting,
};
pub use metrics::*;
pub use ranking::{average_precision, event_auprc, event_roc_auc, roc_auc, ScoredEvent};
pub use summary::{quantile_sorted, Summary};

/// Errors of the parameterised primitives (intervals, tests, bootstraps, rankings).
/// The paper metrics in [`metrics`] instead return `None` when their denominator is empty.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    #[error("empty input: {0}")]
    Empty(&'static str),
    #[error("confidence level must lie strictly between 0 and 1, got {0}")]
    InvalidConfidence(f64),
    #[error("{successes} successes exceed {trials} trials")]
    CountExceedsTrials { successes: u64, trials: u64 },
    #[error("length mismatch: {left} vs {right}")]
    LengthMismatch { left: usize, right: usize },
    #[error("non-finite value at index {0}")]
    NonFinite(usize),
    #[error("undefined: {0}")]
    Undefined(&'static str),
    #[error("invalid argument: {0}")]
    InvalidArgument(&'static str),
}

pub(crate) fn check_confidence(confidence: f64) -> Result<(), StatsError> {
    if confidence > 0.0 && confidence < 1.0 {
        Ok(())
    } else {
        Err(StatsError::InvalidConfidence(confidence))
    }
}
