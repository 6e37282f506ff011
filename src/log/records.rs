//! Plain records that callers build from their own state; nothing here knows about MCAP.
//!
//! Conventions: positions in metres, quaternions `[w, x, y, z]` (MuJoCo order; converted to
//! Foxglove's `{x, y, z, w}` on write), colours `[r, g, b, a]` in `[0, 1]`, time as control ticks
//! of 100 ms ([`TICK_NS`]).

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;

/// Length of one control tick in nanoseconds (10 Hz control).
pub const TICK_NS: u64 = 100_000_000;

/// Name of the fixed world frame.
pub const WORLD_FRAME: &str = "world";
/// Name of the robot base frame (child of [`WORLD_FRAME`]).
pub const BASE_FRAME: &str = "base";
/// Name of the end-effector frame (child of [`BASE_FRAME`]).
pub const EE_FRAME: &str = "end_effector";

/// Simulated log time of a tick in nanoseconds: `tick × 100 ms`. Never wall clock.
pub fn tick_time_ns(tick: u64) -> u64 {
    tick * TICK_NS
}

/// What the episode is; written once as the MCAP metadata record `episode`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct EpisodeMeta {
    pub task: String,
    pub seed: u64,
    /// Execution mode (open_loop, periodic, shadow, boundary, checkvla, ...).
    pub mode: String,
    /// Anything else worth knowing (config hash, perturbation, d_lat, ...). Must be deterministic:
    /// wall-clock values go through [`LogOptions::record_wall_clock`](super::LogOptions) instead.
    pub extra: BTreeMap<String, String>,
}

/// A rigid pose of a child frame in its parent frame (`parent_from_child`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Child origin in the parent frame, metres.
    pub p_in_parent: [f64; 3],
    /// Child orientation in the parent frame, `[w, x, y, z]`.
    pub quat_wxyz: [f64; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        p_in_parent: [0.0; 3],
        quat_wxyz: [1.0, 0.0, 0.0, 0.0],
    };

    pub fn new(p_in_parent: [f64; 3], quat_wxyz: [f64; 4]) -> Self {
        Pose {
            p_in_parent,
            quat_wxyz,
        }
    }
}

/// One edge of the transform tree, logged on `/tf` as a `foxglove.FrameTransform`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameTransform {
    pub parent: String,
    pub child: String,
    pub parent_from_child: Pose,
}

impl FrameTransform {
    pub fn new(parent: &str, child: &str, parent_from_child: Pose) -> Self {
        FrameTransform {
            parent: parent.to_string(),
            child: child.to_string(),
            parent_from_child,
        }
    }
}

/// The poses of one tick: robot, movable objects and movable fixture parts (drawers, doors).
/// Object and part frames are children of [`WORLD_FRAME`] and are named by the caller; the
/// same names go into [`GeomPrimitive::frame`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TickPoses {
    pub world_from_base: Option<Pose>,
    pub base_from_ee: Option<Pose>,
    /// `(frame name, world_from_object)`.
    pub world_from_objects: Vec<(String, Pose)>,
    /// `(frame name, world_from_part)` for movable fixture parts.
    pub world_from_parts: Vec<(String, Pose)>,
}

impl TickPoses {
    /// The transforms, in a fixed order: world→base, base→ee, objects, parts.
    pub fn transforms(&self) -> Vec<FrameTransform> {
        let mut out =
            Vec::with_capacity(2 + self.world_from_objects.len() + self.world_from_parts.len());
        if let Some(p) = self.world_from_base {
            out.push(FrameTransform::new(WORLD_FRAME, BASE_FRAME, p));
        }
        if let Some(p) = self.base_from_ee {
            out.push(FrameTransform::new(BASE_FRAME, EE_FRAME, p));
        }
        for (name, p) in self.world_from_objects.iter().chain(&self.world_from_parts) {
            out.push(FrameTransform::new(WORLD_FRAME, name, *p));
        }
        out
    }
}

/// Shape of a [`GeomPrimitive`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeomKind {
    Box,
    Sphere,
    Cylinder,
    /// Rendered as a cylinder with a sphere at each end.
    Capsule,
}

/// One piece of kitchen geometry, sized with MuJoCo's `geom_size` conventions:
/// box `[hx, hy, hz]` half-extents; sphere `[radius, _, _]`; cylinder and capsule
/// `[radius, half_length, _]` with the axis along the geom's local z.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeomPrimitive {
    /// Scene entity this geom belongs to (e.g. "counter_3", "mug"); geoms sharing an entity
    /// and a frame are drawn as one Foxglove entity.
    pub entity: String,
    pub kind: GeomKind,
    pub size: [f64; 3],
    /// Geom centre in `frame`.
    pub pos: [f64; 3],
    /// Geom orientation in `frame`, `[w, x, y, z]`.
    pub quat_wxyz: [f64; 4],
    pub rgba: [f32; 4],
    /// [`WORLD_FRAME`] for static fixtures, the object's or part's frame for movable ones.
    pub frame: String,
}

/// Per-tick verifier state, logged on `/monitor`. Verifier fields are `None` when the mode
/// does not run the verifier (or before the first prediction exists).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MonitorRecord {
    pub tick: u64,
    /// Risk score r_t.
    pub r: Option<f64>,
    /// Calibrated threshold δ_t.
    pub delta: Option<f64>,
    /// Standardized discrepancy d_t.
    pub discrepancy: Option<f64>,
    /// Span ℓ of the discrepancy (ticks of prediction available).
    pub span: u32,
    /// Index of the executing chunk (0 = first committed chunk).
    pub chunk_index: u32,
    /// Position of the executed action inside its chunk.
    pub h: u32,
    /// Standardized exceedance e_t (≥ 0).
    pub exceedance: Option<f64>,
    pub mode: String,
}

/// Kinds of `/events` records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    ChunkCommit,
    Trigger,
    RewriteStart,
    Deploy,
    KeyframeWrite,
    PerturbationOnset,
    SubgoalDone,
    SubgoalRegressed,
    EpisodeEnd,
}

impl EventKind {
    pub const ALL: [EventKind; 9] = [
        EventKind::ChunkCommit,
        EventKind::Trigger,
        EventKind::RewriteStart,
        EventKind::Deploy,
        EventKind::KeyframeWrite,
        EventKind::PerturbationOnset,
        EventKind::SubgoalDone,
        EventKind::SubgoalRegressed,
        EventKind::EpisodeEnd,
    ];

    /// The snake_case name used on the wire and in the timeline.
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::ChunkCommit => "chunk_commit",
            EventKind::Trigger => "trigger",
            EventKind::RewriteStart => "rewrite_start",
            EventKind::Deploy => "deploy",
            EventKind::KeyframeWrite => "keyframe_write",
            EventKind::PerturbationOnset => "perturbation_onset",
            EventKind::SubgoalDone => "subgoal_done",
            EventKind::SubgoalRegressed => "subgoal_regressed",
            EventKind::EpisodeEnd => "episode_end",
        }
    }
}

impl std::fmt::Display for EventKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One `/events` record. `detail` is a JSON object of kind-specific fields; the constructors
/// below fix the field names the timeline knows how to print.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    pub tick: u64,
    pub kind: EventKind,
    pub detail: Value,
}

impl EventRecord {
    /// An event with arbitrary detail (should be a JSON object, or `Value::Null` for none).
    pub fn new(tick: u64, kind: EventKind, detail: Value) -> Self {
        EventRecord { tick, kind, detail }
    }

    pub fn chunk_commit(tick: u64, chunk_index: u32) -> Self {
        Self::new(
            tick,
            EventKind::ChunkCommit,
            json!({ "chunk_index": chunk_index }),
        )
    }

    /// `r` risk, `delta` threshold, `e` standardized exceedance at the trigger.
    pub fn trigger(tick: u64, r: f64, delta: f64, e: f64) -> Self {
        Self::new(
            tick,
            EventKind::Trigger,
            json!({ "r": r, "delta": delta, "e": e }),
        )
    }

    /// `d_lat` scheduled deployment delay in ticks.
    pub fn rewrite_start(tick: u64, d_lat: u32) -> Self {
        Self::new(tick, EventKind::RewriteStart, json!({ "d_lat": d_lat }))
    }

    /// `d_eff` effective delay in ticks (≥ d_lat), `switch_jump` ‖a_new − a_old‖ at the switch.
    pub fn deploy(tick: u64, d_eff: u32, switch_jump: f64) -> Self {
        Self::new(
            tick,
            EventKind::Deploy,
            json!({ "d_eff": d_eff, "switch_jump": switch_jump }),
        )
    }

    /// `bank_size` keyframes held after the write, `reason` why it was written.
    pub fn keyframe_write(tick: u64, bank_size: u32, reason: &str) -> Self {
        Self::new(
            tick,
            EventKind::KeyframeWrite,
            json!({ "bank_size": bank_size, "reason": reason }),
        )
    }

    pub fn perturbation_onset(tick: u64, family: &str, severity: f64) -> Self {
        Self::new(
            tick,
            EventKind::PerturbationOnset,
            json!({ "family": family, "severity": severity }),
        )
    }

    pub fn subgoal_done(tick: u64, subgoal: &str) -> Self {
        Self::new(tick, EventKind::SubgoalDone, json!({ "subgoal": subgoal }))
    }

    pub fn subgoal_regressed(tick: u64, subgoal: &str) -> Self {
        Self::new(
            tick,
            EventKind::SubgoalRegressed,
            json!({ "subgoal": subgoal }),
        )
    }

    pub fn episode_end(tick: u64, reason: &str, success: bool) -> Self {
        Self::new(
            tick,
            EventKind::EpisodeEnd,
            json!({ "reason": reason, "success": success }),
        )
    }
}

/// One `/actions` record per tick: the executed action, plus the whole committed chunk at
/// commit ticks and the replacement chunk at deployment ticks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ActionRecord {
    pub tick: u64,
    /// The action applied this tick, `(M,)`.
    pub executed: Vec<f64>,
    /// The newly committed chunk, `(H, M)`, at commit ticks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub committed: Option<Vec<Vec<f64>>>,
    /// The deployed replacement chunk, `(H, M)`, at deployment ticks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rewritten: Option<Vec<Vec<f64>>>,
}
