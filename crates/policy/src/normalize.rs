//! Per-channel action normalisation fitted on demonstrations: the policy models standardized
//! actions (a − mean) / std; the environment sees actions in its own [−1, 1] units.
//!
//! Optionally, some channels of a chunk are modelled as scaled running sums over the chunk
//! positions instead of per-tick values (`cumulative`): z_h = (Σ_{j ≤ h} ā_j) / s_h. For rate
//! channels (base velocity, end-effector and torso steps) z_h is where the command has taken
//! the robot by position h, so the target's late positions are a direct function of where the
//! object is, and an error in one tick's rate is not summed into every later position. Both
//! maps are linear and exact inverses up to rounding; `to_model` / `from_model` convert.
//!
//! Optionally (`chunk_frame`), the base's planar velocity commands of a chunk are modelled in
//! the frame the base had at the chunk's first position instead of the base's own frame at
//! each tick: the command at position h is rotated by θ_h = Σ_{j < h} ω_j Δt, the heading the
//! chunk's own yaw-rate commands have turned the base by then. A straight drive while turning
//! toward the goal heading is then a constant command, and a chunk that turns less than it
//! should still drives in the direction it meant to. The yaw channel itself is unchanged, so
//! both maps use the same θ_h and are exact inverses up to rounding. Applied before the
//! running sums.
//!
//! Optionally (`anchor`), the base's running sums are modelled relative to a drive toward an
//! anchor pose (x, y, heading) in the chunk-start frame, which the caller computes from the
//! observation (`encode::mobility_anchor`). With the chunk frame the forward and lateral sums
//! are where the base will be in that frame, and the yaw sum is its heading change, so the
//! anchor path is: z_h − α_h · x / (d · σ · s_h) with d the metres a command of 1 drives the
//! base per tick and α_h = min(1, (h + 1) · d / |(x, y)|), a straight drive at the full command
//! that stops at the anchor; the heading likewise, at the full yaw rate. Both maps take the same
//! anchor and stay exact inverses.

use serde::{Deserialize, Serialize};

/// An anchor pose of the chunk-start frame: x, y (m), heading (rad).
pub type Anchor = [f32; 3];

/// Channels and scale of the goal-anchored running sums (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MobilityAnchor {
    /// forward, lateral velocity and yaw-rate channels (all cumulative)
    pub vx: usize,
    pub vy: usize,
    pub yaw: usize,
    /// metres the base drives per tick at a command of 1 (environment units)
    pub m_per_unit_tick: f32,
    /// heading change per tick at a yaw command of 1, rad
    pub rad_per_unit_tick: f32,
}

impl MobilityAnchor {
    /// The action layout of `checkvla_obs::action`: channels 0 and 1 at `BASE_LIN_MPS` m/s,
    /// channel 2 at `BASE_YAW_RADPS`, over ticks of `DT_S`.
    pub fn base_velocity() -> MobilityAnchor {
        use checkvla_obs::action::{BASE_LIN_MPS, BASE_YAW_RADPS, DT_S};
        MobilityAnchor {
            vx: 0,
            vy: 1,
            yaw: 2,
            m_per_unit_tick: BASE_LIN_MPS * DT_S,
            rad_per_unit_tick: BASE_YAW_RADPS * DT_S,
        }
    }
}

/// Channels and scale of the chunk-frame rotation (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChunkFrame {
    /// base-frame forward and lateral velocity channels
    pub vx: usize,
    pub vy: usize,
    /// yaw-rate channel
    pub yaw: usize,
    /// heading change per tick of a yaw command of 1 (environment units), rad
    pub rad_per_unit_tick: f32,
}

impl ChunkFrame {
    /// The action layout of `checkvla_obs::action`: channels 0, 1 (forward, lateral velocity)
    /// and 2 (yaw rate, `BASE_YAW_RADPS` rad/s at 1) over ticks of `DT_S`.
    pub fn base_velocity() -> ChunkFrame {
        use checkvla_obs::action::{BASE_YAW_RADPS, DT_S};
        ChunkFrame {
            vx: 0,
            vy: 1,
            yaw: 2,
            rad_per_unit_tick: BASE_YAW_RADPS * DT_S,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionNormalizer {
    pub mean: Vec<f32>, // (M)
    pub std: Vec<f32>,  // (M)
    /// Channels modelled as running sums over the chunk (ascending; empty: none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cumulative: Vec<usize>,
    /// (H) divisor s_h of the running sum at chunk position h.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cumulative_scale: Vec<f32>,
    /// Base velocity commands modelled in the chunk-start frame (None: per-tick base frame).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk_frame: Option<ChunkFrame>,
    /// Base running sums modelled relative to a drive toward an anchor pose (None: not).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anchor: Option<MobilityAnchor>,
}

impl ActionNormalizer {
    /// Fit on rows of `actions` `(N, M)`; std is floored at `min_std` so constant channels stay finite.
    pub fn fit(actions: &[f32], action_dim: usize, min_std: f32) -> ActionNormalizer {
        let n = actions.len() / action_dim.max(1);
        let mut mean = vec![0.0f64; action_dim];
        let mut sq = vec![0.0f64; action_dim];
        for row in actions.chunks_exact(action_dim) {
            for (c, &a) in row.iter().enumerate() {
                mean[c] += a as f64;
                sq[c] += (a as f64) * (a as f64);
            }
        }
        let nn = n.max(1) as f64;
        let mean_f: Vec<f32> = mean.iter().map(|m| (m / nn) as f32).collect();
        let std: Vec<f32> = (0..action_dim)
            .map(|c| {
                let m = mean[c] / nn;
                ((sq[c] / nn - m * m).max(0.0).sqrt() as f32).max(min_std)
            })
            .collect();
        ActionNormalizer {
            mean: mean_f,
            std,
            cumulative: Vec::new(),
            cumulative_scale: Vec::new(),
            chunk_frame: None,
            anchor: None,
        }
    }

    /// Models the base velocity commands in the chunk-start frame (see the module docs); set
    /// it before [`Self::with_cumulative`], whose scales are fitted in the model's frame.
    pub fn with_chunk_frame(mut self, frame: Option<ChunkFrame>) -> ActionNormalizer {
        self.chunk_frame = frame;
        self
    }

    /// Models the base's running sums relative to a drive toward the anchor pose that
    /// [`Self::to_model`] and [`Self::from_model`] are given (see the module docs); the three
    /// channels must be cumulative by then.
    pub fn with_anchor(mut self, anchor: Option<MobilityAnchor>) -> ActionNormalizer {
        self.anchor = anchor;
        self
    }

    /// Adds `sign` × the anchor path to the model-space rows of `chunk` (from position 0).
    fn shift_anchor(&self, chunk: &mut [f32], anchor: Option<Anchor>, sign: f32) {
        let (Some(spec), Some(pose)) = (self.anchor, anchor) else {
            return;
        };
        let m = self.mean.len();
        let horizon = self.cumulative_scale.len();
        let dist = pose[0].hypot(pose[1]);
        let turn = pose[2].abs();
        for (h, row) in chunk.chunks_exact_mut(m).enumerate().take(horizon) {
            let s = self.cumulative_scale[h];
            let ticks = (h + 1) as f32;
            if dist > 0.0 {
                let alpha = (ticks * spec.m_per_unit_tick / dist).min(1.0);
                for (c, x) in [(spec.vx, pose[0]), (spec.vy, pose[1])] {
                    row[c] += sign * alpha * x / (spec.m_per_unit_tick * self.std[c] * s);
                }
            }
            if turn > 0.0 {
                let beta = (ticks * spec.rad_per_unit_tick / turn).min(1.0);
                let c = spec.yaw;
                row[c] += sign * beta * pose[2] / (spec.rad_per_unit_tick * self.std[c] * s);
            }
        }
    }

    /// Rotates the velocity commands of normalised rows (from chunk position 0) between the
    /// per-tick base frame and the chunk-start frame: `sign` +1 into the chunk frame, −1 back.
    fn rotate(&self, chunk: &mut [f32], sign: f32) {
        let Some(f) = self.chunk_frame else {
            return;
        };
        let m = self.mean.len();
        let (mx, sx) = (self.mean[f.vx], self.std[f.vx]);
        let (my, sy) = (self.mean[f.vy], self.std[f.vy]);
        let (mw, sw) = (self.mean[f.yaw], self.std[f.yaw]);
        let mut theta = 0.0f64;
        for row in chunk.chunks_exact_mut(m) {
            let vx = (row[f.vx] * sx + mx) as f64;
            let vy = (row[f.vy] * sy + my) as f64;
            let (s, c) = (sign as f64 * theta).sin_cos();
            row[f.vx] = (((c * vx - s * vy) as f32) - mx) / sx;
            row[f.vy] = (((s * vx + c * vy) as f32) - my) / sy;
            theta += ((row[f.yaw] * sw + mw) * f.rad_per_unit_tick) as f64;
        }
    }

    /// Models `channels` as running sums over chunks of `horizon` positions, with s_h the RMS
    /// of the running sum at position h over `chunks` (normalised `(H, M)` chunks), floored
    /// at 1 so that early positions are never magnified.
    pub fn with_cumulative(
        mut self,
        channels: &[usize],
        horizon: usize,
        chunks: impl IntoIterator<Item = impl AsRef<[f32]>>,
    ) -> ActionNormalizer {
        let m = self.mean.len();
        let mut sq = vec![0.0f64; horizon];
        let mut n = 0usize;
        if !channels.is_empty() {
            for chunk in chunks {
                let mut chunk = chunk.as_ref().to_vec();
                self.rotate(&mut chunk, 1.0);
                for &c in channels {
                    let mut acc = 0.0f64;
                    for (h, s) in sq.iter_mut().enumerate() {
                        acc += chunk[h * m + c] as f64;
                        *s += acc * acc;
                    }
                }
                n += channels.len();
            }
        }
        self.cumulative = channels.to_vec();
        self.cumulative_scale = if channels.is_empty() {
            Vec::new()
        } else {
            sq.iter()
                .map(|s| ((s / n.max(1) as f64).sqrt() as f32).max(1.0))
                .collect()
        };
        self
    }

    pub fn identity(action_dim: usize) -> ActionNormalizer {
        ActionNormalizer {
            mean: vec![0.0; action_dim],
            std: vec![1.0; action_dim],
            cumulative: Vec::new(),
            cumulative_scale: Vec::new(),
            chunk_frame: None,
            anchor: None,
        }
    }

    /// Normalised chunk rows `(n ≤ H, M)` from chunk position 0 → the space the flow model
    /// works in, in place. `anchor`: the anchor pose of the chunk's observation, read only by
    /// a normaliser with an anchor (None there: no anchor visible, the plain running sums).
    pub fn to_model(&self, chunk: &mut [f32], anchor: Option<Anchor>) {
        self.rotate(chunk, 1.0);
        let m = self.mean.len();
        let rows = chunk.len() / m.max(1);
        for &c in &self.cumulative {
            let mut acc = 0.0f32;
            for (h, s) in self.cumulative_scale.iter().enumerate().take(rows) {
                acc += chunk[h * m + c];
                chunk[h * m + c] = acc / s;
            }
        }
        self.shift_anchor(chunk, anchor, -1.0);
    }

    /// Inverse of [`Self::to_model`] with the same anchor, in place.
    pub fn from_model(&self, chunk: &mut [f32], anchor: Option<Anchor>) {
        self.shift_anchor(chunk, anchor, 1.0);
        let m = self.mean.len();
        let rows = chunk.len() / m.max(1);
        for &c in &self.cumulative {
            let mut prev = 0.0f32;
            for (h, s) in self.cumulative_scale.iter().enumerate().take(rows) {
                let cur = chunk[h * m + c] * s;
                chunk[h * m + c] = cur - prev;
                prev = cur;
            }
        }
        self.rotate(chunk, -1.0);
    }

    pub fn action_dim(&self) -> usize {
        self.mean.len()
    }

    /// In place, rows of `(·, M)`.
    pub fn normalize(&self, actions: &mut [f32]) {
        let m = self.mean.len();
        for (i, a) in actions.iter_mut().enumerate() {
            let c = i % m;
            *a = (*a - self.mean[c]) / self.std[c];
        }
    }

    /// In place, rows of `(·, M)`.
    pub fn denormalize(&self, actions: &mut [f32]) {
        let m = self.mean.len();
        for (i, a) in actions.iter_mut().enumerate() {
            let c = i % m;
            *a = *a * self.std[c] + self.mean[c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalize_then_denormalize_round_trips_and_standardizes() {
        let a: Vec<f32> = (0..300)
            .map(|i| ((i * 13) % 17) as f32 * 0.1 - (i % 3) as f32)
            .collect();
        let n = ActionNormalizer::fit(&a, 3, 1e-3);
        let mut b = a.clone();
        n.normalize(&mut b);
        let mean0: f32 = b.iter().step_by(3).sum::<f32>() / 100.0;
        assert!(mean0.abs() < 1e-4);
        n.denormalize(&mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5);
        }
        let constant = ActionNormalizer::fit(&[0.5; 10], 1, 1e-3);
        assert_eq!(constant.std[0], 1e-3);
    }

    /// `from_model` undoes `to_model` on the chunk `y` (M = 3) up to rounding, and its first
    /// `head_rows` rows map like the same rows of the whole chunk.
    fn assert_inverse_and_prefix_exact(
        n: &ActionNormalizer,
        y: &[f32],
        anchor: Option<Anchor>,
        head_rows: usize,
    ) {
        let mut w = y.to_vec();
        n.to_model(&mut w, anchor);
        n.from_model(&mut w, anchor);
        for (a, b) in w.iter().zip(y) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        let mut head = y[..head_rows * 3].to_vec();
        n.to_model(&mut head, anchor);
        let mut whole = y.to_vec();
        n.to_model(&mut whole, anchor);
        assert_eq!(head, whole[..head_rows * 3]);
    }

    fn y_full_head(n: &ActionNormalizer, x: &[f32]) -> Vec<f32> {
        let mut y = x.to_vec();
        n.to_model(&mut y, None);
        y[..4].to_vec()
    }

    #[test]
    fn the_chunk_frame_makes_a_straight_drive_while_turning_constant_and_round_trips() {
        // M = 3 (forward, lateral, yaw rate), 0.1 rad per tick at yaw command 1
        let f = ChunkFrame {
            vx: 0,
            vy: 1,
            yaw: 2,
            rad_per_unit_tick: 0.1,
        };
        let n = ActionNormalizer::identity(3).with_chunk_frame(Some(f));
        // the base turns at 0.5 rad/s while driving along the chunk-start x axis: in its own
        // frame the command rotates the other way, in the chunk frame it is constant
        let h = 20;
        let mut x = Vec::new();
        for k in 0..h {
            let th = 0.05 * k as f32;
            x.extend([th.cos(), -th.sin(), 0.5]);
        }
        let mut z = x.clone();
        n.to_model(&mut z, None);
        for row in z.chunks(3) {
            assert!(
                (row[0] - 1.0).abs() < 1e-5 && row[1].abs() < 1e-5,
                "{row:?}"
            );
            assert_eq!(row[2], 0.5, "the yaw channel is untouched");
        }
        // with a mean and std, and under running sums: exact inverses up to rounding
        let mut rng = 7u32;
        let mut r = || {
            rng = rng.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (rng >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        };
        let y: Vec<f32> = (0..h * 3).map(|_| r()).collect();
        let scaled = ActionNormalizer {
            mean: vec![0.1, -0.2, 0.05],
            std: vec![0.4, 0.3, 0.6],
            ..ActionNormalizer::identity(3)
        }
        .with_chunk_frame(Some(f));
        let chunks: Vec<Vec<f32>> = (0..4).map(|_| (0..h * 3).map(|_| r()).collect()).collect();
        for norm in [
            scaled.clone(),
            scaled.with_cumulative(&[0, 1, 2], h, chunks.iter().map(|c| &c[..])),
        ] {
            let mut w = y.clone();
            norm.to_model(&mut w, None);
            assert!(w.iter().zip(&y).any(|(a, b)| (a - b).abs() > 1e-3));
            assert_inverse_and_prefix_exact(&norm, &y, None, 5);
        }
        // the default has no rotation at all
        let mut plain = y.clone();
        ActionNormalizer::identity(3).to_model(&mut plain, None);
        assert_eq!(plain, y);
    }

    #[test]
    fn cumulative_channels_are_scaled_running_sums_and_round_trip() {
        // (H = 4, M = 2) chunks; channel 0 cumulative, channel 1 per tick
        let chunks: Vec<Vec<f32>> = (0..20)
            .map(|i| {
                let v = if i % 2 == 0 { 1.0 } else { -1.0 };
                vec![v, 0.3, v, -0.2, v, 0.1, v, 0.0]
            })
            .collect();
        let n =
            ActionNormalizer::identity(2).with_cumulative(&[0], 4, chunks.iter().map(|c| &c[..]));
        // |running sum| at h is h + 1 in every chunk
        assert_eq!(n.cumulative_scale, vec![1.0, 2.0, 3.0, 4.0]);
        let mut z = chunks[0].clone();
        n.to_model(&mut z, None);
        assert_eq!(z, vec![1.0, 0.3, 1.0, -0.2, 1.0, 0.1, 1.0, 0.0]);
        let x = vec![0.5, 0.3, -0.25, -0.2, 1.0, 0.1, -1.0, 0.0];
        let mut y = x.clone();
        n.to_model(&mut y, None);
        assert!((y[2] - 0.125).abs() < 1e-6, "(0.5 − 0.25) / 2: {}", y[2]);
        n.from_model(&mut y, None);
        for (a, b) in x.iter().zip(&y) {
            assert!((a - b).abs() < 1e-6);
        }
        // a shorter prefix of rows maps like the same rows of a whole chunk
        let mut head = x[..4].to_vec();
        n.to_model(&mut head, None);
        assert_eq!(head, y_full_head(&n, &x));
        // no cumulative channels: both maps are the identity
        let plain = ActionNormalizer::identity(2);
        let mut w = x.clone();
        plain.to_model(&mut w, None);
        plain.from_model(&mut w, None);
        assert_eq!(w, x);
    }

    #[test]
    fn an_anchor_makes_a_drive_to_it_zero_and_both_maps_stay_inverses() {
        // M = 3 (forward, lateral, yaw), H = 10, 0.05 m and 0.1 rad per tick at a command of 1
        let h = 10;
        let spec = MobilityAnchor {
            vx: 0,
            vy: 1,
            yaw: 2,
            m_per_unit_tick: 0.05,
            rad_per_unit_tick: 0.1,
        };
        let scaled = ActionNormalizer {
            mean: vec![0.0, 0.0, 0.0],
            std: vec![0.5, 0.25, 0.6],
            ..ActionNormalizer::identity(3)
        };
        let chunks: Vec<Vec<f32>> = (0..6)
            .map(|i| {
                (0..h * 3)
                    .map(|j| ((i * 7 + j * 3) % 5) as f32 * 0.3 - 0.6)
                    .collect()
            })
            .collect();
        let n = scaled
            .clone()
            .with_cumulative(&[0, 1, 2], h, chunks.iter().map(|c| &c[..]))
            .with_anchor(Some(spec));
        // a drive at the full command (0.6, -0.8) for 6 ticks, then standing, reaches
        // (0.6, -0.8) × 0.05 × 6 m, and a full left turn for 3 ticks 0.3 rad: exactly the
        // anchor's path
        let anchor = [0.6 * 0.05 * 6.0, -0.8 * 0.05 * 6.0, 0.3];
        let mut x: Vec<f32> = (0..h)
            .flat_map(|k| {
                let w = if k < 3 { 1.0 } else { 0.0 };
                if k < 6 {
                    [0.6, -0.8, w]
                } else {
                    [0.0, 0.0, w]
                }
            })
            .collect();
        n.normalize(&mut x);
        let mut z = x.clone();
        n.to_model(&mut z, Some(anchor));
        for row in z.chunks(3) {
            assert!(row.iter().all(|v| v.abs() < 1e-5), "{row:?}");
        }
        // without an anchor (none visible) the same chunk keeps its plain running sums
        let mut plain = x.clone();
        n.to_model(&mut plain, None);
        assert!(plain[3 * (h - 1)] > 1.0, "{plain:?}");
        let mut zero = x.clone();
        n.to_model(&mut zero, Some([0.0, 0.0, 0.0]));
        assert_eq!(zero, plain);
        // a heading alone moves only the yaw channel
        let mut turn = x.clone();
        n.to_model(&mut turn, Some([0.0, 0.0, 0.3]));
        for (k, (a, b)) in turn.iter().zip(&plain).enumerate() {
            assert_eq!(a == b, k % 3 != 2, "entry {k}: {a} vs {b}");
        }
        // exact inverses for any chunk and anchor, on prefixes too
        let y = chunks[3].clone();
        for a in [Some([1.3, -0.7, -2.5]), Some([0.0, 2.0, 0.0]), None] {
            assert_inverse_and_prefix_exact(&n, &y, a, 4);
        }
        // a normaliser without an anchor ignores the one it is given
        let mut w = y.clone();
        scaled.to_model(&mut w, Some([1.0, 1.0, 1.0]));
        let mut v = y.clone();
        scaled.to_model(&mut v, None);
        assert_eq!(w, v);
    }
}
