//! checkvla: execution-time verification and repair of chunked flow-matching policies in
//! procedurally generated MuJoCo kitchens. This crate is the world: everything that touches
//! MuJoCo, files or the terminal. Pure computation lives in the `crates/` workspace members.

pub mod bench;
pub mod config;
pub mod dataset;
pub mod experiments;
pub mod kitchen;
pub mod log;
pub mod mujoco;
pub mod report;
pub mod settings;
