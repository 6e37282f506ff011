//! Safe wrapper over MuJoCo 2.2.2: models, per-episode data, typed ids, Jacobians, exact
//! snapshots and a ray-cast camera. All `unsafe` of the project lives in this module; MuJoCo's
//! fatal errors come back as [`MjError`] (through the C shim), never as exit().

mod camera;
mod data;
mod error;
pub(crate) mod ffi;
mod model;

pub use camera::{Intrinsics, Projection, RayCamera};
pub use data::{Contact, Data, Snapshot, StepReport, Warning};
pub use error::MjError;
pub use model::{ActuatorId, BodyId, GeomId, JointId, JointKind, Model, ObjKind, SiteId};

/// Up to three names from `candidates` closest to `name` (for "did you mean" messages).
pub fn closest_names<'a>(name: &str, candidates: impl Iterator<Item = &'a str>) -> Vec<String> {
    error::closest(name, candidates)
}

/// MuJoCo's library version (e.g. 222 for 2.2.2).
pub fn library_version() -> i32 {
    error::install_handlers();
    // SAFETY: mj_version has no preconditions.
    unsafe { ffi::mj_version() }
}

/// The header version this binary was built against.
pub const HEADER_VERSION: &str = env!("CHECKVLA_MUJOCO_HEADER_VERSION");
