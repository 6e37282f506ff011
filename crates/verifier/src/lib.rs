//! checkvla-verifier: the monitor's non-neural machinery — split functional
//! conformal calibration, the prediction store, discrepancy distances and span
//! statistics, the per-step tuple x_τ, and the crate's configuration.
//! The encoder φ, world model Ψ and risk head R are not here yet (they arrive with `nn`).

pub mod config;
pub mod conformal;
pub mod discrepancy;
pub mod store;

pub use config::{ConfigError, VerifierConfig};
pub use conformal::{
    calibrate, conformal_quantile, conformal_quantile_index, tune_constant_threshold, Calibration,
    ConformalError, ConstantThreshold, QuantileInfo, RiskProfile, CALIBRATION_FORMAT_VERSION,
};
pub use discrepancy::{
    l2_normalize, mean_pool, DiscrepancyError, DiscrepancySample, Distance, MonitorTuple, SpanStat,
    SpanStats, TupleBuilder, TupleWindow,
};
pub use store::{
    ActionSegment, CommitReport, Extension, InsertReport, PredictionStore, Retrieved, Step,
    StoreError,
};
