//! Guidance weights W ∈ R^{H×M} that the loop hands to the sampler (paper Eqs. guidance/field):
//! entry scale w0(e), channel-wise positional decay, RTC's soft mask. Pure math, no sampling.

use crate::config::ChannelRates;
use crate::env::ChannelGroup;

/// w0(e) = w_min + (1 − w_min) exp(−β e); non-finite or negative e is treated as 0.
pub fn entry_scale(exceedance: f32, w_min: f32, beta: f32) -> f32 {
    let e = if exceedance.is_finite() {
        exceedance.max(0.0)
    } else {
        0.0
    };
    w_min + (1.0 - w_min) * (-beta * e).exp()
}

fn rate(rates: ChannelRates, g: ChannelGroup) -> f32 {
    match g {
        ChannelGroup::Mobility => rates.mobility,
        ChannelGroup::Manipulation => rates.manipulation,
    }
}

/// `W[h, m] = w0 exp(−λ_m (h − start))` for `start ≤ h < reference_len`, else 0. `(H, M)`.
pub fn suffix_weights(
    horizon: usize,
    groups: &[ChannelGroup],
    start: usize,
    reference_len: usize,
    w0: f32,
    rates: ChannelRates,
) -> Vec<f32> {
    let m = groups.len();
    let mut w = vec![0.0f32; horizon * m];
    for h in start..reference_len.min(horizon) {
        let dh = (h - start) as f32;
        for (c, &g) in groups.iter().enumerate() {
            w[h * m + c] = w0 * (-rate(rates, g) * dh).exp();
        }
    }
    w
}

/// RTC soft mask (Black et al. 2025) with frozen prefix `d` and overlap end `r`:
/// 1 for `h < d`; `c (e^c − 1) / (e − 1)` with `c = (r − h) / (r − d + 1)` for `d ≤ h < r`;
/// 0 beyond. Same for every channel. `(H, M)`.
pub fn rtc_soft_mask(horizon: usize, action_dim: usize, d: usize, r: usize) -> Vec<f32> {
    let mut w = vec![0.0f32; horizon * action_dim];
    let r = r.min(horizon);
    for h in 0..r {
        let v = if h < d {
            1.0
        } else {
            let c = (r - h) as f32 / (r - d + 1) as f32;
            c * (c.exp() - 1.0) / (std::f32::consts::E - 1.0)
        };
        w[h * action_dim..(h + 1) * action_dim].fill(v);
    }
    w
}
