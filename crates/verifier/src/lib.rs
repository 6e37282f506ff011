//! checkvla-verifier: the monitor. Non-neural machinery — split functional conformal
//! calibration, the prediction store, discrepancy distances and span statistics, the per-step
//! tuple x_τ — and the neural parts built on checkvla-nn: the frozen encoder φ, the
//! action-conditioned world model Ψ, the causal risk head R, their trainers, and
//! [`CheckVlaMonitor`], which implements `checkvla_control::Monitor<Observation>`.

pub mod config;
pub mod conformal;
pub mod discrepancy;
pub mod encoder;
pub mod error;
pub mod monitor;
pub mod onset;
pub mod risk_head;
pub mod store;
pub mod synthetic;
pub mod train;
mod util;
pub mod world_model;

pub use config::{ConfigError, VerifierConfig};
pub use conformal::{
    calibrate, conformal_quantile, conformal_quantile_index, tune_constant_threshold, Calibration,
    ConformalError, ConstantThreshold, QuantileInfo, RiskProfile, CALIBRATION_FORMAT_VERSION,
};
pub use discrepancy::{
    l2_normalize, mean_pool, DiscrepancyError, DiscrepancySample, Distance, MonitorTuple, SpanStat,
    SpanStats, TupleBuilder, TupleWindow,
};
pub use encoder::{Encoder, EncoderConfig, EncoderRunner};
pub use error::VerifierError;
pub use monitor::{
    CheckVlaMonitor, MonitorModels, MonitorSnapshot, MonitorVariant, ReplayStep, RolloutPolicy,
    Trigger,
};
pub use onset::{EpisodeClass, OnsetRule, SupervisionLabel};
pub use risk_head::{RiskHead, RiskHeadConfig, RiskRunner};
pub use store::{
    ActionSegment, CommitReport, Extension, InsertReport, PredictionStore, Retrieved, Step,
    StoreError,
};
pub use train::{
    auroc, encode_all, evaluate_world_model, fit_span_stats, risk_episode_loss, risk_episodes,
    train_encoder, train_risk_head, train_world_model, EncoderTrainConfig, Progress, RiskEpisode,
    RiskTrainConfig, RolloutEval, TrainReport, WorldModelData, WorldModelTrainConfig,
};
pub use util::{hash_text, proprio_features};
pub use world_model::{Conditioning, WorldModel, WorldModelConfig};
