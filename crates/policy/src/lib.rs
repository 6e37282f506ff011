//! checkvla-policy: the chunked flow-matching policy and everything that samples from it.
//! The guided Euler sampler and the repair rules are generic over a velocity field, so they are
//! tested exactly here; the network that provides the field lives in `model`.

pub mod detectors;
pub mod normalize;
pub mod sampler;
pub mod text;

pub use sampler::{
    integrate, FlowPath, Guidance, GuidanceMode, SamplerConfig, SamplerError, VelocityField,
};
