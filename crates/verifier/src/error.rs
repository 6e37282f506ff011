//! The crate's error for its neural parts (models, training, checkpoints, monitor).
//! The non-neural modules keep their own errors; this one wraps them.

use checkvla_nn::CheckpointError;

use crate::{ConformalError, DiscrepancyError, StoreError};

/// Everything the encoder, world model, risk head, trainers and monitor can fail with.
#[derive(Debug, thiserror::Error)]
pub enum VerifierError {
    #[error("invalid {what} config: `{field}` {problem}")]
    InvalidConfig {
        what: &'static str,
        field: &'static str,
        problem: String,
    },
    #[error("{what}: expected length {expected}, got {got}")]
    Shape {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error("dataset is unusable: {0}")]
    Dataset(String),
    #[error("checkpoint: {0}")]
    Checkpoint(#[from] CheckpointError),
    #[error("checkpoint metadata: {0}")]
    CheckpointMetadata(String),
    #[error("discrepancy: {0}")]
    Discrepancy(#[from] DiscrepancyError),
    #[error("prediction store: {0}")]
    Store(#[from] StoreError),
    #[error("conformal: {0}")]
    Conformal(#[from] ConformalError),
    #[error("monitor: {0}")]
    Monitor(String),
}

pub(crate) fn bad_config(
    what: &'static str,
    field: &'static str,
    problem: impl Into<String>,
) -> VerifierError {
    VerifierError::InvalidConfig {
        what,
        field,
        problem: problem.into(),
    }
}
