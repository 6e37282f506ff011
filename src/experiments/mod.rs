//! Protocols that put the kitchen, the policy and the verifier together: the kitchen behind the
//! loop's `Env` trait, episode batches on rayon, calibration and the paired studies.

pub mod assets;
pub mod batch;
pub mod calibrate;
pub mod collect;
pub mod compare;
pub mod episode;
pub mod evaluate;
pub mod handover;
pub mod kitchen_env;
pub mod paired;
pub mod perturb_study;
pub mod pipeline;
pub mod rollouts;
pub mod run;
pub mod verifier_pipeline;
