//! Seeds and simulated latency: per-call seeds derived from (episode seed, stream, call index)
//! so paired variants share noise, and the d_eff draw. Nothing here sleeps or reads a clock.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::LatencyModel;

/// Stream tag for policy sampling noise.
pub const STREAM_POLICY: u64 = 0x504f_4c49_4359; // "POLICY"
/// Stream tag for latency draws.
pub const STREAM_LATENCY: u64 = 0x4c41_5445_4e43; // "LATENC"

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Deterministic, well-mixed seed for item `index` of `stream` in episode `episode_seed`.
pub fn derive_seed(episode_seed: u64, stream: u64, index: u64) -> u64 {
    splitmix64(splitmix64(splitmix64(episode_seed) ^ stream) ^ index)
}

/// RNG for one item of one stream.
pub fn stream_rng(episode_seed: u64, stream: u64, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(derive_seed(episode_seed, stream, index))
}

/// d_eff ≥ d_lat for one call.
pub fn effective_delay_ticks(model: LatencyModel, d_lat_ticks: u32, rng: &mut ChaCha8Rng) -> u32 {
    match model {
        LatencyModel::Scheduled => d_lat_ticks,
        LatencyModel::Overrun {
            probability,
            max_extra_ticks,
        } => {
            if max_extra_ticks == 0 || !rng.gen_bool(probability.clamp(0.0, 1.0)) {
                d_lat_ticks
            } else {
                d_lat_ticks + rng.gen_range(1..=max_extra_ticks)
            }
        }
    }
}
