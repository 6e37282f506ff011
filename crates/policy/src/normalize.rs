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
//!
//! Optionally (`hand`), the end effector's per-tick step commands are modelled relative to a
//! reach toward the subtask's object, whose base-frame position and the end effector's at the
//! chunk's start the caller takes from the observation (`encode::hand_anchor`): the command at
//! position h less the anchor path's, a step of at most d (the metres a command of 1 moves the
//! hand per tick) straight toward where the object stands in the base frame at that tick. The
//! chunk's own base commands move the base (integrated as `checkvla_obs::nominal_step` does),
//! so a base that sidesteps to line up with the object leaves a straight reach. Where a reach
//! ends at the object, the model's target is then nearly the same wherever the object stands,
//! and the object's position enters exactly. The hand's channels stay per tick (not
//! cumulative) and are converted from the per-tick base-frame commands of the base's channels,
//! before `to_model` touches those and after `from_model` has restored them, so both maps take
//! the same target and stay exact inverses up to rounding. With `HandAnchor::feedback` each
//! tick's step heads for the object from where the chunk's own hand commands so far have put
//! the hand, rather than from where the path's own steps would have: the forward map reads
//! those commands, the inverse map produces them tick by tick, so the two stay inverses. With
//! `HandAnchor::wait_drive` the path's hand waits while the chunk's own base commands drive
//! (its step scaled by `drive_wait_gain` of that tick's base command), as the expert drives to
//! its stance before it reaches; both maps read the same base commands, so they stay inverses.
//!
//! Optionally (`roll`), the wrist roll's per-tick commands are modelled relative to a turn of
//! the wrist by the angle the caller computes from the observation (`encode::roll_anchor`: the
//! turn that brings a downward gripper's opening across the object it reaches for): the
//! command at position h less the path's, a turn at the full roll rate that stops on the angle.
//! The path reads nothing of the chunk, so both maps are exact inverses; the channel stays per
//! tick.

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

/// A hand anchor's target at a chunk's start, base frame, m: the object the reach is for and
/// the end effector.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HandTarget {
    pub object: [f32; 3],
    pub hand: [f32; 3],
}

/// What a chunk's model space is anchored on, computed from the chunk's observation
/// (`encode::chunk_anchor`): the base's anchor pose and the hand's target, each read only by a
/// normaliser with that anchor (None there: nothing of that kind visible, or the option off).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ChunkAnchor {
    pub base: Option<Anchor>,
    pub hand: Option<HandTarget>,
    /// the wrist turn still to make, rad (`encode::roll_anchor`)
    pub roll: Option<f32>,
}

impl From<Option<Anchor>> for ChunkAnchor {
    fn from(base: Option<Anchor>) -> ChunkAnchor {
        ChunkAnchor {
            base,
            ..ChunkAnchor::default()
        }
    }
}

/// Channels and scales of the hand-anchored step commands (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HandAnchor {
    /// end-effector step channels along base x, y, z (per tick, not cumulative)
    pub channels: [usize; 3],
    /// metres the hand moves per tick at a command of 1 (environment units)
    pub m_per_unit_tick: f32,
    /// the base's velocity channels and scales, whose commands move the object in the base
    /// frame while the hand reaches
    pub base: MobilityAnchor,
    /// feedback path: each tick's step heads for the object from where the chunk's own hand
    /// commands so far (clamped to [−1, 1], as the environment does) have put the hand, not
    /// from where the path's earlier steps would have; so a reach whose early steps lag or
    /// lead (a guided prefix, a slow start) still closes on the object. Off: the open path.
    /// Absent from checkpoints written before the option: off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub feedback: bool,
    /// the path's hand waits while the chunk's own base commands drive: each tick's step is
    /// scaled by [`drive_wait_gain`] of that tick's base command, 1 with the base still, 0
    /// from [`WAIT_DRIVE_FULL`] of full speed (planar or yaw) on, as the expert drives to its
    /// stance first and reaches after. Off: the path reaches whatever the base does. Absent
    /// from checkpoints written before the option: off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub wait_drive: bool,
    /// the torso lift carries the hand: each tick the path's hand rises by the chunk's own
    /// torso command (clamped to [−1, 1]) times its step, as the environment raises the hand's
    /// target with the torso, so a reach that lowers the torso (into a drawer) is not read as
    /// a hand that fell short. The torso's range stop is not modelled. None: the path ignores
    /// the torso. Absent from checkpoints written before the option: None.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torso: Option<TorsoLift>,
}

/// The torso lift's channel and scale, for [`HandAnchor::torso`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TorsoLift {
    /// the per-tick torso step channel
    pub channel: usize,
    /// metres the torso (and the hand with it) rises per tick at a command of 1
    pub m_per_unit_tick: f32,
}

impl TorsoLift {
    /// The action layout of `checkvla_obs::action`: channel 9 at `TORSO_STEP_M` m per tick.
    pub fn torso() -> TorsoLift {
        TorsoLift {
            channel: 9,
            m_per_unit_tick: checkvla_obs::action::TORSO_STEP_M,
        }
    }
}

/// Fraction of full speed of a base command (planar or yaw) below which the hand anchor's path
/// with `HandAnchor::wait_drive` steps at its full step.
pub const WAIT_DRIVE_STILL: f32 = 0.1;
/// Fraction of full speed of a base command (planar or yaw) from which the hand anchor's path
/// with `HandAnchor::wait_drive` holds the hand.
pub const WAIT_DRIVE_FULL: f32 = 0.3;

/// The factor of the hand anchor path's step under a base command `b` (environment units:
/// forward, lateral, yaw rate) with `HandAnchor::wait_drive`: 1 up to [`WAIT_DRIVE_STILL`] of
/// full speed, falling linearly to 0 at [`WAIT_DRIVE_FULL`], of the larger of the planar and
/// the yaw command.
pub fn drive_wait_gain(b: [f32; 3]) -> f64 {
    let s = (b[0] as f64).hypot(b[1] as f64).max((b[2] as f64).abs());
    let (lo, hi) = (WAIT_DRIVE_STILL as f64, WAIT_DRIVE_FULL as f64);
    ((hi - s) / (hi - lo)).clamp(0.0, 1.0)
}

impl HandAnchor {
    /// The action layout of `checkvla_obs::action`: channels 3, 4, 5 at `EE_STEP_M` m per tick,
    /// the base's as in [`MobilityAnchor::base_velocity`].
    pub fn end_effector() -> HandAnchor {
        HandAnchor {
            channels: [3, 4, 5],
            m_per_unit_tick: checkvla_obs::action::EE_STEP_M,
            base: MobilityAnchor::base_velocity(),
            feedback: false,
            wait_drive: false,
            torso: None,
        }
    }

    /// [`Self::end_effector`] with the feedback path on or off.
    pub fn end_effector_with_feedback(feedback: bool) -> HandAnchor {
        HandAnchor {
            feedback,
            ..HandAnchor::end_effector()
        }
    }

    /// This anchor with the path's hand waiting while the base drives (`wait_drive`) or not.
    pub fn with_wait_drive(self, wait_drive: bool) -> HandAnchor {
        HandAnchor { wait_drive, ..self }
    }

    /// This anchor with the path's hand carried by the torso lift ([`TorsoLift::torso`]) or
    /// not.
    pub fn with_torso(self, on: bool) -> HandAnchor {
        HandAnchor {
            torso: on.then(TorsoLift::torso),
            ..self
        }
    }

    /// The anchor path's hand command (environment units) at each chunk position, given the
    /// chunk's base commands there (environment units: forward, lateral, yaw rate): a step at
    /// the hand's full speed toward where the object stands in the base frame at that tick,
    /// stopping on it. The base moves by its commands as `checkvla_obs::nominal_step` integrates
    /// them, turning the object about the base centre; the hand is carried along with the base.
    /// These are the commands of a hand that follows the path, which the feedback path
    /// ([`Self::walk`]) then gives too. `torso_cmds`: the chunk's torso commands, read with
    /// [`Self::torso`] (missing positions count as 0).
    pub fn path_commands(
        &self,
        target: HandTarget,
        base_cmds: &[[f32; 3]],
        torso_cmds: &[f32],
    ) -> Vec<[f32; 3]> {
        let mut out = Vec::with_capacity(base_cmds.len());
        self.walk(target, base_cmds, torso_cmds, |_, step| {
            out.push(step);
            step
        });
        out
    }

    /// Walks the anchor path over the chunk's positions: at each position h, `hand(h, step)`
    /// gets the path's step (environment units) and returns the hand command the chunk has
    /// there, which the feedback path (`feedback`) moves the hand by; the open path moves it
    /// by its own step. Calls `hand` once per position, in order, so a caller may produce the
    /// command from the step (the inverse map) or read it (the forward map). With
    /// [`Self::torso`] the hand also rises by `torso_cmds[h]` (0 where missing).
    pub fn walk(
        &self,
        target: HandTarget,
        base_cmds: &[[f32; 3]],
        torso_cmds: &[f32],
        mut hand: impl FnMut(usize, [f32; 3]) -> [f32; 3],
    ) {
        let d = self.m_per_unit_tick as f64;
        let (lin, rot) = (
            self.base.m_per_unit_tick as f64,
            self.base.rad_per_unit_tick as f64,
        );
        let o = target.object.map(|v| v as f64);
        let mut e = target.hand.map(|v| v as f64);
        let (mut px, mut py, mut th) = (0.0f64, 0.0f64, 0.0f64);
        for (h, b) in base_cmds.iter().enumerate() {
            // the object in the base frame of this tick
            let (s, c) = th.sin_cos();
            let (dx, dy) = (o[0] - px, o[1] - py);
            let obj = [c * dx + s * dy, -s * dx + c * dy, o[2]];
            let r = [obj[0] - e[0], obj[1] - e[1], obj[2] - e[2]];
            let dist = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
            let k = if dist > d { d / dist } else { 1.0 };
            let g = if self.wait_drive {
                drive_wait_gain(*b)
            } else {
                1.0
            };
            let step = r.map(|v| v * k * g);
            let cmd = hand(h, step.map(|v| (v / d) as f32));
            for i in 0..3 {
                e[i] += if self.feedback {
                    cmd[i].clamp(-1.0, 1.0) as f64 * d
                } else {
                    step[i]
                };
            }
            if let Some(t) = self.torso {
                let c = torso_cmds.get(h).copied().unwrap_or(0.0);
                e[2] += c.clamp(-1.0, 1.0) as f64 * t.m_per_unit_tick as f64;
            }
            let (vx, vy) = (b[0] as f64 * lin, b[1] as f64 * lin);
            px += c * vx - s * vy;
            py += s * vx + c * vy;
            th += b[2] as f64 * rot;
        }
    }
}

/// Channel and scale of the roll-anchored wrist commands (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RollAnchor {
    /// the wrist roll's per-tick channel (not cumulative)
    pub channel: usize,
    /// radians the wrist turns per tick at a command of 1 (environment units)
    pub rad_per_unit_tick: f32,
}

impl RollAnchor {
    /// The action layout of `checkvla_obs::action`: channel 7 at `ROLL_STEP_RAD` rad per tick.
    pub fn wrist() -> RollAnchor {
        RollAnchor {
            channel: 7,
            rad_per_unit_tick: checkvla_obs::action::ROLL_STEP_RAD,
        }
    }

    /// The path's roll command (environment units) at each of `n` positions for a turn of
    /// `turn` rad: the full rate (±1) until the last step, which lands on the angle, then 0.
    pub fn path_commands(&self, turn: f32, n: usize) -> Vec<f32> {
        let d = self.rad_per_unit_tick as f64;
        let mut left = turn as f64;
        (0..n)
            .map(|_| {
                if left.abs() <= d {
                    // the landing step, after which nothing is left (not a rounding residue)
                    std::mem::replace(&mut left, 0.0) as f32 / d as f32
                } else {
                    let step = left.signum();
                    left -= step * d;
                    step as f32
                }
            })
            .collect()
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
    /// End-effector steps modelled relative to a reach toward a hand target (None: not).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hand: Option<HandAnchor>,
    /// Wrist roll commands modelled relative to a turn by an anchor angle (None: not).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roll: Option<RollAnchor>,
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
            hand: None,
            roll: None,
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

    /// Models the end effector's steps relative to a reach toward the hand target that
    /// [`Self::to_model`] and [`Self::from_model`] are given (see the module docs); the three
    /// channels must not be cumulative.
    pub fn with_hand_anchor(mut self, hand: Option<HandAnchor>) -> ActionNormalizer {
        self.hand = hand;
        self
    }

    /// Models the wrist roll's commands relative to a turn by the angle that
    /// [`Self::to_model`] and [`Self::from_model`] are given (see the module docs); the channel
    /// must not be cumulative.
    pub fn with_roll_anchor(mut self, roll: Option<RollAnchor>) -> ActionNormalizer {
        self.roll = roll;
        self
    }

    /// Adds `sign` × the roll anchor path's commands to the normalised per-tick rows of `chunk`.
    fn shift_roll(&self, chunk: &mut [f32], turn: Option<f32>, sign: f32) {
        let (Some(spec), Some(turn)) = (self.roll, turn) else {
            return;
        };
        let m = self.mean.len();
        let c = spec.channel;
        let path = spec.path_commands(turn, chunk.len() / m.max(1));
        for (row, step) in chunk.chunks_exact_mut(m).zip(path) {
            row[c] += sign * step / self.std[c];
        }
    }

    /// Adds `sign` × the hand anchor path's commands to the normalised per-tick rows of
    /// `chunk` (base channels in the base frame of each tick, as the environment takes them).
    fn shift_hand(&self, chunk: &mut [f32], target: Option<HandTarget>, sign: f32) {
        let (Some(spec), Some(t)) = (self.hand, target) else {
            return;
        };
        let m = self.mean.len();
        let b = spec.base;
        let raw = |row: &[f32], c: usize| row[c] * self.std[c] + self.mean[c];
        let base: Vec<[f32; 3]> = chunk
            .chunks_exact(m)
            .map(|row| [raw(row, b.vx), raw(row, b.vy), raw(row, b.yaw)])
            .collect();
        let torso: Vec<f32> = match spec.torso {
            Some(l) => chunk
                .chunks_exact(m)
                .map(|row| raw(row, l.channel))
                .collect(),
            None => Vec::new(),
        };
        let mut rows: Vec<&mut [f32]> = chunk.chunks_exact_mut(m).collect();
        spec.walk(t, &base, &torso, |h, step| {
            let row = &mut *rows[h];
            // the hand command at h: read before the forward map shifts it, after the inverse
            let mut cmd = [0.0f32; 3];
            for (i, (&c, v)) in spec.channels.iter().zip(step).enumerate() {
                if sign < 0.0 {
                    cmd[i] = raw(row, c);
                }
                row[c] += sign * v / self.std[c];
                if sign > 0.0 {
                    cmd[i] = raw(row, c);
                }
            }
            cmd
        });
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
            hand: None,
            roll: None,
        }
    }

    /// Normalised chunk rows `(n ≤ H, M)` from chunk position 0 → the space the flow model
    /// works in, in place. `anchor`: the anchors of the chunk's observation (an anchor pose
    /// alone converts too), each read only by a normaliser with that anchor.
    pub fn to_model(&self, chunk: &mut [f32], anchor: impl Into<ChunkAnchor>) {
        let ChunkAnchor {
            base: anchor,
            hand,
            roll,
        } = anchor.into();
        self.shift_roll(chunk, roll, -1.0);
        self.shift_hand(chunk, hand, -1.0);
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
    pub fn from_model(&self, chunk: &mut [f32], anchor: impl Into<ChunkAnchor>) {
        let ChunkAnchor {
            base: anchor,
            hand,
            roll,
        } = anchor.into();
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
        self.shift_hand(chunk, hand, 1.0);
        self.shift_roll(chunk, roll, 1.0);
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

    /// For the prefixes of `rows` rows of `y` (`m` columns): to_model then from_model with the
    /// hand `anchor` gives the prefix back; `changed(rows)` says whether to_model must change
    /// the prefix (true) or leave it exactly as it is (false).
    fn assert_hand_maps_invert_on_prefixes(
        n: &ActionNormalizer,
        y: &[f32],
        m: usize,
        anchor: ChunkAnchor,
        prefixes: &[usize],
        changed: impl Fn(usize) -> bool,
    ) {
        for &rows in prefixes {
            let prefix = &y[..rows * m];
            let mut v = prefix.to_vec();
            n.to_model(&mut v, anchor);
            if changed(rows) {
                assert_ne!(v, prefix);
            } else {
                assert_eq!(v, prefix);
            }
            n.from_model(&mut v, anchor);
            for (a, b) in v.iter().zip(prefix) {
                assert!((a - b).abs() < 1e-4, "{a} vs {b}");
            }
        }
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
    #[test]
    fn a_hand_anchor_makes_a_straight_reach_to_its_object_zero_and_both_maps_stay_inverses() {
        // M = 10 (the environment's layout), H = 12, 0.04 m per tick at a command of 1
        let (h, m) = (12, 10);
        let spec = HandAnchor::end_effector();
        assert_eq!(spec.channels, [3, 4, 5]);
        let scaled = ActionNormalizer {
            mean: vec![0.0, 0.0, 0.0, 0.1, -0.05, 0.02, 0.0, 0.0, 0.3, 0.0],
            std: vec![0.5, 0.5, 0.4, 0.3, 0.35, 0.25, 0.2, 0.2, 0.9, 0.1],
            ..ActionNormalizer::identity(m)
        };
        let n = scaled.clone().with_hand_anchor(Some(spec));
        // the base stands still; a reach of 0.3 m at the full step along (0.6, 0.8, 0) for
        // 7.5 ticks, then still, with the gripper closing at the end: the anchor's path
        let d = spec.m_per_unit_tick;
        let target = HandTarget {
            object: [0.4 + 0.6 * 0.3, 0.1 + 0.8 * 0.3, 0.9],
            hand: [0.4, 0.1, 0.9],
        };
        let mut x = vec![0.0f32; h * m];
        let mut left = 0.3f32;
        for k in 0..h {
            let step = left.min(d);
            left -= step;
            x[k * m + 3] = 0.6 * step / d;
            x[k * m + 4] = 0.8 * step / d;
            x[k * m + 8] = if k > 8 { -1.0 } else { 1.0 };
        }
        n.normalize(&mut x);
        let mut z = x.clone();
        let anchor = ChunkAnchor {
            base: None,
            hand: Some(target),
            roll: None,
        };
        n.to_model(&mut z, anchor);
        let mut zero = vec![0.0f32; m];
        n.normalize(&mut zero);
        for (k, row) in z.chunks(m).enumerate() {
            for c in 3..6 {
                assert!(
                    (row[c] - zero[c]).abs() < 1e-5,
                    "position {k}, channel {c}: {row:?}"
                );
            }
            // every other channel as it was
            for c in (0..m).filter(|c| !(3..6).contains(c)) {
                assert_eq!(row[c], x[k * m + c]);
            }
        }
        // no target: the plain steps
        let mut w = x.clone();
        n.to_model(&mut w, ChunkAnchor::default());
        assert_eq!(w, x);
        // a base that drives and turns: the path still ends on the object, where it then
        // stands in the base frame
        let base: Vec<[f32; 3]> = (0..30)
            .map(|k| if k < 10 { [0.4, -0.3, 0.3] } else { [0.0; 3] })
            .collect();
        let far = HandTarget {
            object: [1.2, 0.5, 0.8],
            hand: [0.3, 0.0, 1.0],
        };
        let path = spec.path_commands(far, &base, &[]);
        let b = spec.base;
        let (mut px, mut py, mut th) = (0.0f64, 0.0f64, 0.0f64);
        for c in &base {
            let (vx, vy) = (
                (c[0] * b.m_per_unit_tick) as f64,
                (c[1] * b.m_per_unit_tick) as f64,
            );
            px += th.cos() * vx - th.sin() * vy;
            py += th.sin() * vx + th.cos() * vy;
            th += (c[2] * b.rad_per_unit_tick) as f64;
        }
        let (dx, dy) = (far.object[0] as f64 - px, far.object[1] as f64 - py);
        let end = [
            th.cos() * dx + th.sin() * dy,
            -th.sin() * dx + th.cos() * dy,
            far.object[2] as f64,
        ];
        for i in 0..3 {
            let reached = far.hand[i] as f64 + path.iter().map(|c| (c[i] * d) as f64).sum::<f64>();
            assert!(
                (reached - end[i]).abs() < 1e-4,
                "axis {i}: {reached} vs {}",
                end[i]
            );
        }
        assert!(path
            .iter()
            .all(|c| c.iter().map(|v| v * v).sum::<f32>() <= 1.0 + 1e-5));
        // exact inverses, on prefixes too, with base motion in the chunk; a normaliser
        // without the hand anchor ignores the target it is given
        let y: Vec<f32> = (0..h * m)
            .map(|i| ((i * 7) % 11) as f32 * 0.2 - 1.0)
            .collect();
        for object in [[0.6, -0.5, 0.1], [0.35, 0.1, 0.85], [1.0, 1.0, 1.0]] {
            let a = ChunkAnchor {
                base: None,
                hand: Some(HandTarget {
                    object,
                    hand: [0.35, 0.05, 0.9],
                }),
                roll: None,
            };
            let mut w = y.clone();
            n.to_model(&mut w, a);
            assert_ne!(w, y);
            n.from_model(&mut w, a);
            for (p, q) in w.iter().zip(&y) {
                assert!((p - q).abs() < 1e-5, "{p} vs {q}");
            }
            let mut head = y[..4 * m].to_vec();
            n.to_model(&mut head, a);
            let mut whole = y.clone();
            n.to_model(&mut whole, a);
            assert_eq!(head, whole[..4 * m]);
            let mut plain = y.clone();
            scaled.to_model(&mut plain, a);
            assert_eq!(plain, y);
        }
    }

    #[test]
    fn the_feedback_path_closes_a_lagging_reach_on_its_object_and_both_maps_stay_inverses() {
        let (h, m) = (30, 10);
        let scaled = ActionNormalizer {
            mean: vec![0.0, 0.0, 0.0, 0.1, -0.05, 0.02, 0.0, 0.0, 0.3, 0.0],
            std: vec![0.5, 0.5, 0.4, 0.3, 0.35, 0.25, 0.2, 0.2, 0.9, 0.1],
            ..ActionNormalizer::identity(m)
        };
        let target = HandTarget {
            object: [0.7, -0.2, 0.85],
            hand: [0.35, 0.05, 1.0],
        };
        let anchor = ChunkAnchor {
            base: None,
            hand: Some(target),
            roll: None,
        };
        // a chunk whose residual is zero everywhere but for the first six positions, where a
        // guided prefix holds the hand still (its model-space value is the still command less
        // the path's step): where does the hand end?
        let ends = |feedback: bool| -> [f32; 3] {
            let spec = HandAnchor::end_effector_with_feedback(feedback);
            let n = scaled.clone().with_hand_anchor(Some(spec));
            let mut still = vec![0.0f32; h * m];
            n.normalize(&mut still);
            n.to_model(&mut still, anchor);
            // (0 − mean) / std: the model value of a zero residual
            let mut z = vec![0.0f32; h * m];
            n.normalize(&mut z);
            let zero_residual = z.clone();
            for k in 0..h {
                for c in 3..6 {
                    z[k * m + c] = if k < 6 {
                        still[k * m + c]
                    } else {
                        zero_residual[k * m + c]
                    };
                }
            }
            n.from_model(&mut z, anchor);
            n.denormalize(&mut z);
            let d = spec.m_per_unit_tick;
            let mut e = target.hand;
            for row in z.chunks(m) {
                for i in 0..3 {
                    e[i] += row[3 + i] * d;
                }
            }
            e
        };
        let gap = |e: [f32; 3]| {
            (0..3)
                .map(|i| (e[i] - target.object[i]).powi(2))
                .sum::<f32>()
                .sqrt()
        };
        // the open path's later steps assume the early ones were taken: the hand ends short by
        // the six skipped steps; the feedback path heads for the object from where it is
        assert!(gap(ends(true)) < 1e-4, "{:?}", ends(true));
        assert!(gap(ends(false)) > 0.1, "{:?}", ends(false));
        // exact inverses with base motion, on prefixes too; the open path is unchanged by the
        // field's existence (its default is off)
        let spec = HandAnchor::end_effector_with_feedback(true);
        assert_ne!(spec, HandAnchor::end_effector());
        let n = scaled.clone().with_hand_anchor(Some(spec));
        let y: Vec<f32> = (0..h * m)
            .map(|i| ((i * 7) % 11) as f32 * 0.2 - 1.0)
            .collect();
        assert_hand_maps_invert_on_prefixes(&n, &y, m, anchor, &[h, 7, 1], |_| true);
        let json = serde_json::to_string(&HandAnchor::end_effector()).unwrap();
        assert!(
            !json.contains("feedback") && !json.contains("wait_drive"),
            "{json}"
        );
        let back: HandAnchor = serde_json::from_str(&json).unwrap();
        assert_eq!(back, HandAnchor::end_effector());
    }

    #[test]
    fn a_waiting_path_holds_the_hand_while_the_chunk_drives_and_both_maps_stay_inverses() {
        assert_eq!(drive_wait_gain([0.05, 0.0, 0.0]), 1.0);
        assert_eq!(drive_wait_gain([0.0, 0.0, -0.3]), 0.0);
        assert_eq!(drive_wait_gain([1.0, 0.0, 0.0]), 0.0);
        assert!((drive_wait_gain([0.12, 0.16, 0.0]) - 0.5).abs() < 1e-6);
        let target = HandTarget {
            object: [0.7, -0.2, 0.85],
            hand: [0.35, 0.05, 1.0],
        };
        // ten ticks of driving at full speed, then the base stands
        let h = 30;
        let base: Vec<[f32; 3]> = (0..h)
            .map(|k| if k < 10 { [1.0, 0.0, 0.0] } else { [0.0; 3] })
            .collect();
        for feedback in [false, true] {
            let plain = HandAnchor::end_effector_with_feedback(feedback);
            let wait = plain.with_wait_drive(true);
            let (p, w) = (
                plain.path_commands(target, &base, &[]),
                wait.path_commands(target, &base, &[]),
            );
            // the waiting path's hand holds while the base drives, then reaches; the plain one
            // reaches from the start
            assert!(w[..10].iter().all(|s| *s == [0.0; 3]), "{:?}", &w[..10]);
            assert!(p[..10].iter().all(|s| s.iter().any(|v| v.abs() > 0.1)));
            assert!(w[10..].iter().any(|s| s.iter().any(|v| v.abs() > 0.5)));
            // with the base still throughout, the two paths agree
            let still = vec![[0.0f32; 3]; h];
            assert_eq!(
                plain.path_commands(target, &still, &[]),
                wait.path_commands(target, &still, &[])
            );
            // exact inverses, with base motion, on prefixes too
            let m = 10;
            let n = ActionNormalizer {
                mean: vec![0.0, 0.0, 0.0, 0.1, -0.05, 0.02, 0.0, 0.0, 0.3, 0.0],
                std: vec![0.5, 0.5, 0.4, 0.3, 0.35, 0.25, 0.2, 0.2, 0.9, 0.1],
                ..ActionNormalizer::identity(m)
            }
            .with_hand_anchor(Some(wait));
            let anchor = ChunkAnchor {
                base: None,
                hand: Some(target),
                roll: None,
            };
            // the base drives in the first two rows and creeps after (a gain between 0 and 1)
            let y: Vec<f32> = (0..h * m)
                .map(|i| {
                    let v = ((i * 7) % 11) as f32 * 0.2 - 1.0;
                    if i % m < 3 && i / m >= 2 {
                        0.3 * v
                    } else {
                        v
                    }
                })
                .collect();
            // a one-row prefix drives: its path waits, and the map leaves it as it is
            assert_hand_maps_invert_on_prefixes(&n, &y, m, anchor, &[h, 7, 1], |rows| rows > 2);
        }
        let json =
            serde_json::to_string(&HandAnchor::end_effector().with_wait_drive(true)).unwrap();
        assert!(json.contains("wait_drive"), "{json}");
        let back: HandAnchor = serde_json::from_str(&json).unwrap();
        assert!(back.wait_drive);
    }

    #[test]
    fn a_roll_anchor_makes_a_full_rate_turn_to_its_angle_zero_and_both_maps_stay_inverses() {
        let spec = RollAnchor::wrist();
        let d = spec.rad_per_unit_tick;
        // 1.4 rad at 0.3 rad per tick: four full-rate ticks, one of 0.2 rad, then none
        let path = spec.path_commands(1.4, 8);
        let want = [1.0, 1.0, 1.0, 1.0, 0.2 / d, 0.0, 0.0, 0.0];
        for (p, w) in path.iter().zip(want) {
            assert!((p - w).abs() < 1e-5, "{path:?}");
        }
        assert!((path.iter().sum::<f32>() * d - 1.4).abs() < 1e-5);
        // the other way, and a turn shorter than a tick
        let back = spec.path_commands(-0.5, 3);
        assert!((back[0] + 1.0).abs() < 1e-6 && (back[1] + 0.2 / d).abs() < 1e-5);
        assert_eq!(back[2], 0.0);
        assert!((spec.path_commands(0.1, 2)[0] - 0.1 / d).abs() < 1e-5);
        // a chunk (M = 10, H = 8) whose roll turns like the path: in the model's space the
        // roll channel is what it would be with no turn at all
        let (h, m) = (8, 10);
        let n = ActionNormalizer {
            mean: vec![0.0, 0.0, 0.0, 0.1, -0.05, 0.02, 0.0, 0.1, 0.3, 0.0],
            std: vec![0.5, 0.5, 0.4, 0.3, 0.35, 0.25, 0.2, 0.4, 0.9, 0.1],
            ..ActionNormalizer::identity(m)
        }
        .with_roll_anchor(Some(spec));
        let anchor = ChunkAnchor {
            roll: Some(1.4),
            ..ChunkAnchor::default()
        };
        let mut y: Vec<f32> = (0..h * m)
            .map(|i| ((i * 7) % 11) as f32 * 0.2 - 1.0)
            .collect();
        for (row, p) in y.chunks_exact_mut(m).zip(&path) {
            row[7] = (p - n.mean[7]) / n.std[7];
        }
        let mut z = y.clone();
        n.to_model(&mut z, anchor);
        for (row, orig) in z.chunks_exact(m).zip(y.chunks_exact(m)) {
            assert!((row[7] + n.mean[7] / n.std[7]).abs() < 1e-5, "{row:?}");
            // the other channels are untouched
            for c in (0..m).filter(|&c| c != 7) {
                assert_eq!(row[c], orig[c]);
            }
        }
        // no angle (or no anchor in the normaliser): the identity on the roll channel
        let mut plain = y.clone();
        n.to_model(&mut plain, ChunkAnchor::default());
        assert_eq!(plain, y);
        let mut off = y.clone();
        ActionNormalizer {
            roll: None,
            ..n.clone()
        }
        .to_model(&mut off, anchor);
        assert_eq!(off, y);
        // exact inverses on prefixes too
        assert_hand_maps_invert_on_prefixes(&n, &y, m, anchor, &[h, 5, 1], |_| true);
        let json = serde_json::to_string(&n).unwrap();
        let back: ActionNormalizer = serde_json::from_str(&json).unwrap();
        assert_eq!(back.roll, Some(spec));
        // a normaliser written without the key reads as one without the anchor
        let old = serde_json::to_string(&ActionNormalizer::identity(m)).unwrap();
        assert!(!old.contains("roll"), "{old}");
        assert_eq!(
            serde_json::from_str::<ActionNormalizer>(&old).unwrap().roll,
            None
        );
    }

    #[test]
    fn a_torso_carried_path_ends_on_its_target_while_the_torso_lowers_and_both_maps_stay_inverses()
    {
        let target = HandTarget {
            object: [0.6, 0.0, 0.55],
            hand: [0.4, 0.0, 1.0],
        };
        let h = 30;
        let base = vec![[0.0f32; 3]; h];
        // the torso goes down at full speed for ten ticks (0.3 m), then stands
        let torso: Vec<f32> = (0..h).map(|k| if k < 10 { -1.0 } else { 0.0 }).collect();
        let end = |spec: HandAnchor, cmds: &[[f32; 3]]| {
            let d = spec.m_per_unit_tick;
            let mut e = target.hand;
            for (k, c) in cmds.iter().enumerate() {
                for i in 0..3 {
                    e[i] += c[i].clamp(-1.0, 1.0) * d;
                }
                e[2] += torso[k] * checkvla_obs::action::TORSO_STEP_M;
            }
            e
        };
        for feedback in [false, true] {
            let plain = HandAnchor::end_effector_with_feedback(feedback);
            let carried = plain.with_torso(true);
            // the torso-carried path's hand, lowered by the torso too, ends on the object; the
            // plain path's overshoots it by the torso's 0.3 m
            let e = end(carried, &carried.path_commands(target, &base, &torso));
            assert!(
                (0..3).all(|i| (e[i] - target.object[i]).abs() < 1e-4),
                "{e:?}"
            );
            let e = end(plain, &plain.path_commands(target, &base, &torso));
            assert!((e[2] - (target.object[2] - 0.3)).abs() < 1e-3, "{e:?}");
            // without torso commands the two paths agree
            assert_eq!(
                plain.path_commands(target, &base, &[]),
                carried.path_commands(target, &base, &vec![0.0; h])
            );
            // exact inverses on prefixes, with the torso channel moving
            let m = 10;
            let n = ActionNormalizer {
                mean: vec![0.0, 0.0, 0.0, 0.1, -0.05, 0.02, 0.0, 0.0, 0.3, -0.1],
                std: vec![0.5, 0.5, 0.4, 0.3, 0.35, 0.25, 0.2, 0.2, 0.9, 0.4],
                ..ActionNormalizer::identity(m)
            }
            .with_hand_anchor(Some(carried));
            let anchor = ChunkAnchor {
                base: None,
                hand: Some(target),
                roll: None,
            };
            let y: Vec<f32> = (0..h * m)
                .map(|i| ((i * 7) % 11) as f32 * 0.2 - 1.0)
                .collect();
            assert_hand_maps_invert_on_prefixes(&n, &y, m, anchor, &[h, 7, 1], |_| true);
        }
        let json = serde_json::to_string(&HandAnchor::end_effector().with_torso(true)).unwrap();
        assert!(json.contains("torso"), "{json}");
        let back: HandAnchor = serde_json::from_str(&json).unwrap();
        assert_eq!(back.torso, Some(TorsoLift::torso()));
        let old: HandAnchor =
            serde_json::from_str(&serde_json::to_string(&HandAnchor::end_effector()).unwrap())
                .unwrap();
        assert_eq!(old.torso, None);
    }
}
