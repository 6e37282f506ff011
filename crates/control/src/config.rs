//! `ControlConfig`: execution-loop hyperparameters (paper Table "Complete configuration"),
//! the latency model and the rewrite rules. Pure data plus validation; no loop logic.

use serde::{Deserialize, Serialize};

use crate::ControlError;

/// Per-channel-group decay rates λ_m (1/tick).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelRates {
    pub mobility: f32,
    pub manipulation: f32,
}

/// How a trigger-time rewrite samples its replacement (paper Table "Fixed-trigger repair").
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RewriteRule {
    /// Paper: hard prefix `h < d_lat`, guided suffix `W = w0(e) exp(−λ_replan (h − d_lat))`.
    #[default]
    GuidedSuffix,
    /// Hard prefix, no reference guidance (`W = 0`).
    HardPrefixFullRewrite,
    /// Hard prefix, fixed entry scale `w0` with the same positional decay (validation: 0.5).
    FixedW { w0: f32 },
    /// No clamp and no guidance; the elapsed prefix is discarded after sampling.
    Unconstrained,
    /// RTC prefix-preserving inpainting; `weights` carry RTC's soft mask, the policy inpaints.
    RtcInpainting,
}

/// Simulated inference latency, in control ticks (never slept).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LatencyModel {
    /// Every call is deployable exactly at the scheduled `d_lat` (an early call waits).
    #[default]
    Scheduled,
    /// With `probability` a call overruns by `1..=max_extra_ticks` ticks (uniform), giving
    /// `d_eff > d_lat`; drawn per call from a seed derived from (episode seed, call index).
    Overrun {
        probability: f64,
        max_extra_ticks: u32,
    },
}

/// Execution-loop configuration. `Default` is the paper's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Chunk length H (actions per committed chunk).
    pub chunk_len: usize,
    /// Flow-integration steps per policy call (Δu = 1 / flow_steps).
    pub flow_steps: usize,
    /// Control period; informational (latency is simulated in ticks).
    pub control_period_ms: u32,
    /// Scheduled deployment delay d_lat.
    pub d_lat_ticks: u32,
    /// Trigger suppression after a deployment, s_min.
    pub s_min_ticks: u32,
    /// Replan interval of the periodic baseline.
    pub periodic_interval_ticks: u32,
    /// λ for trigger rewrites.
    pub lambda_replan: ChannelRates,
    /// λ for regular transitions and periodic replans (e = 0, w0 = 1).
    pub lambda_regular: ChannelRates,
    /// The hold-last extension of the regular-transition guidance. false (the default, the
    /// paper's rule that W is zero beyond the end of the remaining reference actions): a chunk
    /// that has run to its end leaves no reference, so the chunk drawn at its boundary is
    /// unguided; periodic replans and boundary rewrites, which have an old suffix left, are
    /// guided toward it with `lambda_regular` either way. true: at such a boundary the next
    /// chunk is guided toward the last executed action held over the whole chunk (w0 = 1,
    /// `lambda_regular` from position 0), the loop's default before; it costs open-loop success
    /// (README "Configuration").
    pub regular_transition_guidance: bool,
    /// Entry-scale floor w_min of w0(e) = w_min + (1 − w_min) exp(−β e).
    pub w_min: f32,
    /// Exceedance sensitivity β.
    pub beta: f32,
    /// Rule used for online trigger rewrites in `CheckVla` mode.
    pub rewrite_rule: RewriteRule,
    /// Inference latency model.
    pub latency: LatencyModel,
    /// Post-repair re-alarm audit window K_audit (used by record helpers only).
    pub realarm_window_ticks: u32,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            chunk_len: 50,
            flow_steps: 10,
            control_period_ms: 100,
            d_lat_ticks: 3,
            s_min_ticks: 8,
            periodic_interval_ticks: 39,
            lambda_replan: ChannelRates {
                mobility: 0.60,
                manipulation: 0.90,
            },
            lambda_regular: ChannelRates {
                mobility: 0.10,
                manipulation: 0.15,
            },
            regular_transition_guidance: false,
            w_min: 0.0,
            beta: 1.38,
            rewrite_rule: RewriteRule::GuidedSuffix,
            latency: LatencyModel::Scheduled,
            realarm_window_ticks: 20,
        }
    }
}

impl ControlConfig {
    /// Checks every field; returns the first problem found.
    pub fn validate(&self) -> Result<(), ControlError> {
        let bad = |field: &'static str, why: &'static str| {
            Err(ControlError::InvalidConfig { field, why })
        };
        if self.chunk_len == 0 {
            return bad("chunk_len", "must be at least 1");
        }
        if self.flow_steps == 0 {
            return bad("flow_steps", "must be at least 1");
        }
        if self.d_lat_ticks as usize >= self.chunk_len {
            return bad("d_lat_ticks", "must be smaller than chunk_len");
        }
        if self.periodic_interval_ticks == 0 {
            return bad("periodic_interval_ticks", "must be at least 1");
        }
        for r in [self.lambda_replan, self.lambda_regular] {
            if !(r.mobility.is_finite() && r.manipulation.is_finite())
                || r.mobility < 0.0
                || r.manipulation < 0.0
            {
                return bad("lambda", "rates must be finite and non-negative");
            }
        }
        if !(0.0..1.0).contains(&self.w_min) {
            return bad("w_min", "must lie in [0, 1)");
        }
        if !(self.beta.is_finite() && self.beta > 0.0) {
            return bad("beta", "must be finite and positive");
        }
        if let RewriteRule::FixedW { w0 } = self.rewrite_rule {
            if !(0.0..=1.0).contains(&w0) {
                return bad("rewrite_rule.w0", "must lie in [0, 1]");
            }
        }
        if let LatencyModel::Overrun { probability, .. } = self.latency {
            if !(0.0..=1.0).contains(&probability) {
                return bad("latency.probability", "must lie in [0, 1]");
            }
        }
        Ok(())
    }
}
