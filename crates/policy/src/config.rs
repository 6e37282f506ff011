//! `PolicyConfig`: the network's architecture and I/O sizes (CPU-sized, see DESIGN.md §5), and
//! `PolicyTrainConfig`: the training run. Pure data with validation; no model code here.

use serde::{Deserialize, Serialize};

use crate::PolicyError;

/// Architecture of the flow-matching policy. `Default` is the CPU-sized configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// C: token width of prefix and experts; also the pooled feature token width.
    pub d_model: usize,
    pub n_heads: usize,
    /// Hidden width of every MLP.
    pub d_ff: usize,
    /// Prefix blocks before the pooled features F_t are read (memory-free).
    pub prefix_pre_layers: usize,
    /// Prefix blocks after the gated cross-attention to the keyframe bank.
    pub prefix_post_layers: usize,
    /// N: expert blocks (each: per-expert AdaLN/QKV/out/FFN around one joint attention).
    pub expert_layers: usize,
    /// Width of each hashed text embedding (instruction and subtask prompt).
    pub text_dim: usize,
    /// Width of the hashed embedding of an entity's category name.
    pub category_dim: usize,
    /// At most this many visible entities become tokens (the nearest to the base are kept).
    pub max_entities: usize,
    /// Length of `Proprio::to_vec`; 0 = taken from the demonstrations by `train_policy`.
    pub proprio_dim: usize,
    /// Leading proprio entries that are base state (base_vel 3, odom x, y, sin, cos = 7);
    /// the rest is arm/gripper/torso state for the manipulation expert.
    pub base_state_dim: usize,
    /// H.
    pub horizon: usize,
    /// M.
    pub action_dim: usize,
    /// Channels `0..mobility_channels` are the mobility expert's, the rest manipulation's.
    pub mobility_channels: usize,
    /// Consecutive chunk positions per action token (H must be a multiple).
    pub patch: usize,
    /// Pooled feature tokens F_t (= the bank's tokens_per_keyframe).
    pub pooled_tokens: usize,
    /// Bank positions with their own learned embedding (later positions share the last).
    pub max_bank_entries: usize,
    /// Width of the sinusoidal flow-time embedding.
    pub time_dim: usize,
    /// Action channels the flow model sees as scaled running sums over the chunk (where the
    /// rate command has taken the robot by each position) instead of per-tick values; see
    /// `ActionNormalizer`. Ascending, each < action_dim. Empty: every channel per tick.
    pub cumulative_channels: Vec<usize>,
    /// What the denoising heads output: the velocity (default) or the clean chunk, from which
    /// the velocity is derived. Left out of the serialised config when it is the default.
    #[serde(skip_serializing_if = "Prediction::is_velocity")]
    pub prediction: Prediction,
    /// Rays of the observation's planar range scan (`Observation::range_scan`) that the prefix
    /// reads with the proprio vector, as proximity 1 − min(r, R)/R; 0: no scan. The
    /// environment must then record scans of this many rays (`[env] range_scan_rays`). Left
    /// out of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub range_scan_rays: usize,
    /// The frame the flow model sees the base's velocity commands in (`ActionNormalizer`'s
    /// chunk frame); the environment always receives base-frame commands. Left out of the
    /// serialised config when it is the default.
    #[serde(skip_serializing_if = "MobilityFrame::is_base")]
    pub mobility_frame: MobilityFrame,
    /// Fourier features of every entity's position in the base frame and of its offset from
    /// the end effector (6 coordinates): sin and cos of ω_k x with ω_k = (π/4)·2^k rad/m for
    /// k < position_frequencies (wavelengths from 8 m down to 8/2^(n−1) m), appended to the
    /// entity row beside the raw coordinates. 0: raw coordinates only. Left out of the
    /// serialised config when 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub position_frequencies: usize,
    /// The policy sees the base's odometry pose (x, y and heading in the episode's start frame)
    /// as the start pose (0, 0, 0) at every tick. That frame moves with every episode's start,
    /// so the pose says nothing about where things are; what it does is tell training episodes
    /// apart, which lets a policy recall a demonstration's reach from the pose instead of
    /// reading it off the object. Base velocity stays. Left out of the serialised config when
    /// false.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub hide_odometry: bool,
    /// Target slots per entity kind: the objects most relevant to the subtask prompt (the
    /// dot product of the category's and the prompt's text embeddings, ties broken by distance
    /// to the hand), this many, then as many fixture parts ranked the same way; each slot is
    /// the entity's offset from the end effector, its position in the base frame and the
    /// relevance ([`TARGET_SLOT_DIM`] values; zeros where fewer are visible), read beside the
    /// proprio vector by the prefix and by the manipulation expert's state token. The entity
    /// tokens carry the same numbers; the slots give the expert's state a direct path to
    /// them. 0: none. Left out of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero")]
    pub target_slots: usize,
    /// Near-field features of every entity's offset from the end effector: tanh(d / s) of
    /// each of its three coordinates d for each scale s here (metres), appended to the entity
    /// row. A linear embedding of raw metres moves by 0.02 w for a 2 cm change, next to
    /// one-hot flags and category embeddings of order 1; tanh(d / 0.1) has slope 10 per metre
    /// within the last decimetre of a reach and saturates beyond it, so the centimetres that
    /// decide a grasp become an input of order 1. Empty: raw coordinates only. Left out of the
    /// serialised config when empty.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub near_field_scales_m: Vec<f32>,
    /// Every entity row also carries its pose in the frame of its host fixture
    /// (`encode::host_of`: the station-sized fixture region, half-widths of at least 0.15 m,
    /// that its category names, else whose box lies nearest): a flag that it has one, its
    /// offset from the host's centre along the host's x, y and z, and the sine and cosine of
    /// its heading relative to the host's. Where an object stands on a counter, and which way
    /// an open door has swung (the sign of a handle's relative heading is the hinge side), are
    /// then inputs instead of differences the network must form between two tokens. Off: none.
    /// Left out of the serialised config when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub host_frame: bool,
    /// Goal-anchored base running sums (needs `cumulative_channels` to hold the base's
    /// channels 0, 1 and 2, and `mobility_frame = "chunk"`, under which those sums are the
    /// base's position and heading change in the chunk-start frame). The flow model sees them
    /// minus a drive toward an anchor pose (`encode::mobility_anchor`): a stance this many
    /// metres before the subtask's target entity (the named object, else the named fixture
    /// part), facing the fixture that holds it; none while the gripper holds an object. The
    /// path drives straight at the base's full speed and turns at its full rate, stopping at
    /// the anchor, as the expert's drives do. Where a drive ends at such a stance, the model's
    /// target is then nearly the same for every target position, and the position itself
    /// enters exactly, by the normaliser, instead of through what the network reads off the
    /// entity tokens. 0: off. Left out of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub mobility_anchor_m: f32,
    /// With `mobility_anchor_m`, an anchor also while the gripper holds an object: a stance
    /// the same distance before the fixture part that the prompt's place clause names (the
    /// words after its last "place it": "in the sink", "on the counter"), facing the fixture
    /// that holds it, so the carry of a pick-and-place drives toward its destination as the
    /// pick's drive does toward the object. Off: no anchor while holding. Left out of the
    /// serialised config when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub mobility_anchor_place: bool,
    /// Reach-anchored end-effector steps: while the gripper holds nothing, the base stands
    /// still and the subtask's object (the visible object most relevant to the prompt, as for
    /// `mobility_anchor_m`) stands within this horizontal distance of the base centre and
    /// roughly ahead of it, the flow model sees the hand's step commands (channels 3-5, per
    /// tick) minus a reach toward the object: each tick a step of at most the hand's full step
    /// straight toward where the object then stands in the base frame, the base moved by the
    /// chunk's own base commands (`encode::hand_anchor`, `normalize::HandAnchor`). With exact
    /// stances every demonstration's reach ends at nearly the same spot of the base frame, so
    /// the network never learns to follow an object that stands elsewhere; anchored, the
    /// object's position enters exactly, through the normaliser. The three channels must stay
    /// per tick (not in `cumulative_channels`). 0: off. Left out of the serialised config
    /// when 0.
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub hand_anchor_reach_m: f32,
    /// With `hand_anchor_reach_m`, a subtask with no object relevant enough anchors the reach
    /// on the visible fixture part of one of these categories that is most relevant to the
    /// prompt (relevance at least [`ANCHOR_MIN_RELEVANCE`]; categories as the environment
    /// names them, e.g. "cabinet door handle", "microwave door handle", "drawer handle",
    /// "stove knob", "microwave button"), with the same gates. Empty (the default): such
    /// subtasks get no hand anchor. Left out of the serialised config when empty.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub hand_anchor_parts: Vec<String>,
    /// With `hand_anchor_reach_m`, the feedback form of the anchor path
    /// (`normalize::HandAnchor::feedback`): each tick's step heads for the object from where
    /// the chunk's own hand commands so far have put the hand, so the model's per-tick residual
    /// says where the reach ends, not how it got there, and a lagging start (a guided prefix)
    /// no longer leaves the hand short. Off: the open path. Left out of the serialised config
    /// when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub hand_anchor_feedback: bool,
    /// With `hand_anchor_reach_m`, the anchor path's hand waits while the chunk's own base
    /// commands drive (`normalize::HandAnchor::wait_drive`): a chunk that starts with the base
    /// still but drives to a stance first gets a path that reaches once the base stands, as
    /// the expert does, not one that chases the target as it moves in the base frame. Off: the
    /// path reaches whatever the base does. Left out of the serialised config when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub hand_anchor_wait_drive: bool,
    /// With `hand_anchor_reach_m`, the anchor path's hand is carried by the chunk's own torso
    /// commands (`normalize::HandAnchor::torso`), as the environment raises the hand with the
    /// torso: a reach or a place that also lowers the torso (into a drawer) gets a path that
    /// ends on its target. Needs the torso channel 9 per tick (not in `cumulative_channels`).
    /// Off: the path ignores the torso. Left out of the serialised config when off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub hand_anchor_torso: bool,
    /// With `hand_anchor_reach_m`, an anchor also while the gripper holds an object and the
    /// prompt's place clause names a fixture region of one of these categories (as the
    /// environment names them, e.g. "counter", "sink", "microwave", "drawer", "cabinet"): the
    /// hand reaches for where it would release the object there (`encode::place_point`: the
    /// point of the region's floor nearest the base, inset by the object's footprint, at the
    /// object's resting height plus the hand's height above it now), with the same reach,
    /// bearing and base-speed gates. So the place's end enters exactly, as the grasp's object
    /// does. Empty (the default): no hand anchor while holding. Left out of the serialised
    /// config when empty.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub hand_anchor_place: Vec<String>,
    /// Turn-anchored wrist roll: while the gripper holds nothing, points down (hand pitch
    /// below −π/4, a top-down grasp), the base stands still and the subtask's object (as for
    /// `hand_anchor_reach_m`, with the same bearing gate) stands within this horizontal
    /// distance of the base centre, the flow model sees the wrist roll's commands (channel 7,
    /// per tick) minus a turn at the full roll rate by the angle that brings the opening
    /// across the object (`encode::roll_anchor`: a box's or loaf's narrow side, across a
    /// straw, across the base's heading for round objects, from the object's yaw and extents
    /// and the arm's joints, as the expert turns it), stopping there (`normalize::RollAnchor`).
    /// The turn's size and sign then enter exactly instead of being a short burst that the
    /// network has to read off the object's yaw. The channel must stay per tick (not in
    /// `cumulative_channels`). 0: off. Left out of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub roll_anchor_reach_m: f32,
    /// Probability that a training sample is shown without its scene: no entity tokens and
    /// an empty keyframe bank, the instruction, proprioception and odometry kept. The network
    /// then also learns the scene-free chunk of each prompt, the unconditional branch that
    /// classifier-free guidance (`PolicyRuntimeConfig::scene_guidance`) extrapolates away
    /// from. A training setting recorded here because it decides what the checkpoint can do:
    /// a runtime scene guidance other than 1 is refused on a checkpoint trained with 0. 0 (the
    /// default): never. Left out of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub scene_dropout: f32,
}

/// Least relevance to the subtask prompt of a mobility anchor's fixture part
/// (`PolicyConfig::mobility_anchor_m`).
pub const ANCHOR_MIN_RELEVANCE: f32 = 0.3;
/// Least relevance to the subtask prompt of a mobility anchor's object: a whole pick-and-place
/// sentence gives the object's one word about 0.2, distractor objects about 0.
pub const ANCHOR_MIN_OBJECT_RELEVANCE: f32 = 0.1;
/// Largest `PolicyConfig::mobility_anchor_m`.
pub const MAX_MOBILITY_ANCHOR_M: f32 = 2.0;
/// Largest `PolicyConfig::hand_anchor_reach_m` and `roll_anchor_reach_m`.
pub const MAX_ANCHOR_REACH_M: f32 = 2.0;

/// Farthest an entity may be from a fixture region's box for the region to be its host
/// (`PolicyConfig::host_frame`, `encode::host_of`), m.
pub const HOST_MAX_DISTANCE_M: f32 = 0.6;
/// The same for a fixture part and the region its category names ("cabinet door handle" and
/// "cabinet"), m: an open door's handle stands up to a door's width, 0.8 m, in front of its
/// cabinet's interior.
pub const HOST_NAMED_MAX_DISTANCE_M: f32 = 1.2;

/// Values `PolicyConfig::host_frame` appends to an entity row.
pub const HOST_FRAME_DIM: usize = 6;

/// Most near-field scales a policy may have (`PolicyConfig::near_field_scales_m`).
pub const MAX_NEAR_FIELD_SCALES: usize = 8;

/// Values per target slot (`PolicyConfig::target_slots`): offset from the end effector (3),
/// position in the base frame (3), relevance to the subtask prompt (1).
pub const TARGET_SLOT_DIM: usize = 7;
/// Most target slots a policy may have.
pub const MAX_TARGET_SLOTS: usize = 4;

/// Frame of the base velocity commands in the flow model's action space.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MobilityFrame {
    /// the base's own frame at every tick (what the environment executes)
    #[default]
    Base,
    /// the frame the base had at the chunk's first position, turned by the chunk's own
    /// yaw-rate commands (a straight drive while turning is a constant command)
    Chunk,
}

impl MobilityFrame {
    pub fn is_base(&self) -> bool {
        *self == MobilityFrame::Base
    }
    /// The normaliser's rotation for this frame.
    pub fn chunk_frame(self) -> Option<crate::normalize::ChunkFrame> {
        match self {
            MobilityFrame::Base => None,
            MobilityFrame::Chunk => Some(crate::normalize::ChunkFrame::base_velocity()),
        }
    }
}

fn is_zero_f64(x: &f64) -> bool {
    *x == 0.0
}

fn is_zero_f32(x: &f32) -> bool {
    *x == 0.0
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The quantity the denoising heads regress. Both give the sampler a velocity v(y, u); the
/// training loss is the same velocity loss (Eq. S2) either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Prediction {
    /// v_θ(y, u) directly (π0; Eq. S1-S2).
    #[default]
    Velocity,
    /// The clean chunk Â_θ(y, u); v = (Â − y) / max(1 − u, [`SAMPLE_MIN_GAP`]). The heads need
    /// not carry the noise through the network, which at u ≈ 0 is most of a velocity target
    /// (x-prediction, as in Li and He 2025, "Back to Basics: Let Denoising Generative Models
    /// Denoise"). On the Euler grid 1 − u ≥ Δu, so the clamp acts in training only.
    Sample,
}

/// Floor of 1 − u in the sample → velocity map (it bounds the map's gain near the data).
pub const SAMPLE_MIN_GAP: f64 = 0.05;

/// Upper bound of `PolicyConfig::position_frequencies`.
pub const MAX_POSITION_FREQUENCIES: usize = 12;

impl Prediction {
    pub fn is_velocity(&self) -> bool {
        *self == Prediction::Velocity
    }
    /// The gain s of v = (head − y) · s (Sample), or None (Velocity: v = head).
    pub fn sample_gain(self, u: f64) -> Option<f64> {
        match self {
            Prediction::Velocity => None,
            Prediction::Sample => Some(1.0 / (1.0 - u).max(SAMPLE_MIN_GAP)),
        }
    }
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            d_model: 64,
            n_heads: 4,
            d_ff: 128,
            prefix_pre_layers: 1,
            prefix_post_layers: 1,
            expert_layers: 3,
            text_dim: 64,
            category_dim: 16,
            max_entities: 24,
            proprio_dim: 0,
            base_state_dim: 7,
            horizon: 50,
            action_dim: checkvla_obs::action::DIM,
            mobility_channels: checkvla_obs::action::MOBILITY.end,
            patch: 5,
            pooled_tokens: 4,
            max_bank_entries: 8,
            time_dim: 32,
            cumulative_channels: Vec::new(),
            prediction: Prediction::Velocity,
            range_scan_rays: 0,
            mobility_frame: MobilityFrame::Base,
            position_frequencies: 0,
            hide_odometry: false,
            target_slots: 0,
            near_field_scales_m: Vec::new(),
            host_frame: false,
            mobility_anchor_m: 0.0,
            mobility_anchor_place: false,
            hand_anchor_reach_m: 0.0,
            hand_anchor_parts: Vec::new(),
            hand_anchor_feedback: false,
            hand_anchor_wait_drive: false,
            hand_anchor_torso: false,
            hand_anchor_place: Vec::new(),
            roll_anchor_reach_m: 0.0,
            scene_dropout: 0.0,
        }
    }
}

impl PolicyConfig {
    /// Action tokens per expert: H / patch.
    pub fn action_tokens(&self) -> usize {
        self.horizon / self.patch.max(1)
    }
    /// Channels of the manipulation expert.
    pub fn manip_channels(&self) -> usize {
        self.action_dim - self.mobility_channels
    }
    /// Length of the prefix's proprio input: the proprio vector, the target slots and the
    /// range scan.
    pub fn prefix_proprio_dim(&self) -> usize {
        self.state_dim() + self.range_scan_rays
    }
    /// Length of the proprio vector and the target slots (the experts' state tokens read
    /// `..state_dim`: mobility `..base_state_dim`, manipulation the rest).
    pub fn state_dim(&self) -> usize {
        self.proprio_dim + 2 * TARGET_SLOT_DIM * self.target_slots
    }
    /// The normaliser's goal anchor for this configuration (`mobility_anchor_m`).
    pub fn anchor(&self) -> Option<crate::normalize::MobilityAnchor> {
        (self.mobility_anchor_m > 0.0).then(crate::normalize::MobilityAnchor::base_velocity)
    }
    /// The normaliser's hand anchor for this configuration (`hand_anchor_reach_m`).
    pub fn hand_anchor(&self) -> Option<crate::normalize::HandAnchor> {
        (self.hand_anchor_reach_m > 0.0).then(|| {
            crate::normalize::HandAnchor::end_effector_with_feedback(self.hand_anchor_feedback)
                .with_wait_drive(self.hand_anchor_wait_drive)
                .with_torso(self.hand_anchor_torso)
        })
    }
    /// The normaliser's roll anchor for this configuration (`roll_anchor_reach_m`).
    pub fn roll_anchor(&self) -> Option<crate::normalize::RollAnchor> {
        (self.roll_anchor_reach_m > 0.0).then(crate::normalize::RollAnchor::wrist)
    }
    /// Length of the pooled feature F_t: pooled_tokens × d_model.
    pub fn feature_len(&self) -> usize {
        self.pooled_tokens * self.d_model
    }

    /// Checks every field; returns the first problem found.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let bad =
            |field: &'static str, why: &'static str| Err(PolicyError::InvalidConfig { field, why });
        if self.d_model == 0 || self.n_heads == 0 || self.d_model % self.n_heads != 0 {
            return bad("d_model", "must be a positive multiple of n_heads");
        }
        if self.d_ff == 0 || self.time_dim < 2 || self.time_dim % 2 != 0 {
            return bad(
                "d_ff/time_dim",
                "d_ff must be positive, time_dim even and >= 2",
            );
        }
        if self.expert_layers == 0 {
            return bad("expert_layers", "must be at least 1");
        }
        if self.text_dim == 0 || self.category_dim == 0 {
            return bad("text_dim/category_dim", "must be positive");
        }
        if self.proprio_dim == 0 {
            return bad(
                "proprio_dim",
                "must be set (train_policy infers it from the demos)",
            );
        }
        if self.base_state_dim == 0 || self.base_state_dim >= self.proprio_dim {
            return bad("base_state_dim", "must lie in 1..proprio_dim");
        }
        if self.target_slots > MAX_TARGET_SLOTS {
            return bad("target_slots", "must be at most 4");
        }
        if self.patch == 0 || self.horizon == 0 || self.horizon % self.patch != 0 {
            return bad("patch", "horizon must be a positive multiple of patch");
        }
        if self.mobility_channels == 0 || self.mobility_channels >= self.action_dim {
            return bad("mobility_channels", "must lie in 1..action_dim");
        }
        if self.cumulative_channels.windows(2).any(|w| w[0] >= w[1])
            || self
                .cumulative_channels
                .iter()
                .any(|&c| c >= self.action_dim)
        {
            return bad(
                "cumulative_channels",
                "must be ascending, without repeats, each below action_dim",
            );
        }
        if self.pooled_tokens == 0 || self.max_bank_entries == 0 {
            return bad("pooled_tokens/max_bank_entries", "must be at least 1");
        }
        if self.mobility_frame == MobilityFrame::Chunk
            && (self.mobility_channels < 3 || self.action_dim != checkvla_obs::action::DIM)
        {
            return bad(
                "mobility_frame",
                "\"chunk\" needs the environment's action layout (forward, lateral and yaw-rate channels 0-2)",
            );
        }
        if self.range_scan_rays > checkvla_obs::RANGE_SCAN_MAX_RAYS {
            return bad("range_scan_rays", "at most 360 rays (0: no scan)");
        }
        if self.position_frequencies > MAX_POSITION_FREQUENCIES {
            return bad(
                "position_frequencies",
                "at most 12 (the finest wavelength is then 4 mm; 0: raw coordinates only)",
            );
        }
        if self.near_field_scales_m.len() > MAX_NEAR_FIELD_SCALES
            || self
                .near_field_scales_m
                .iter()
                .any(|s| !(s.is_finite() && *s >= 1e-3))
        {
            return bad(
                "near_field_scales_m",
                "at most 8 scales, each a finite length of at least 0.001 m (e.g. [0.1]; []: none)",
            );
        }
        if !(self.mobility_anchor_m.is_finite()
            && (0.0..=MAX_MOBILITY_ANCHOR_M).contains(&self.mobility_anchor_m))
        {
            return bad(
                "mobility_anchor_m",
                "a distance in [0, 2] m (e.g. 0.7; 0: off)",
            );
        }
        if self.mobility_anchor_m > 0.0
            && (self.action_dim != checkvla_obs::action::DIM
                || self.mobility_frame != MobilityFrame::Chunk
                || !(0..3).all(|c| self.cumulative_channels.contains(&c)))
        {
            return bad(
                "mobility_anchor_m",
                "needs the environment's action layout, the base's running sums (cumulative_channels holding 0, 1 and 2) and mobility_frame = \"chunk\", where those sums are where the base will be",
            );
        }
        // the anchors' reaches: a distance from the base centre, 0 for off
        for (reach, field) in [
            (self.hand_anchor_reach_m, "hand_anchor_reach_m"),
            (self.roll_anchor_reach_m, "roll_anchor_reach_m"),
        ] {
            if !(reach.is_finite() && (0.0..=MAX_ANCHOR_REACH_M).contains(&reach)) {
                return bad(
                    field,
                    "a distance in [0, 2] m from the base centre (e.g. 0.9; 0: off)",
                );
            }
        }
        if self.hand_anchor_reach_m > 0.0
            && (self.action_dim != checkvla_obs::action::DIM
                || crate::normalize::HandAnchor::end_effector()
                    .channels
                    .iter()
                    .any(|c| self.cumulative_channels.contains(c)))
        {
            return bad(
                "hand_anchor_reach_m",
                "needs the environment's action layout with the end effector's step channels 3, 4 and 5 per tick (not in cumulative_channels)",
            );
        }
        if self.hand_anchor_torso
            && self
                .cumulative_channels
                .contains(&crate::normalize::TorsoLift::torso().channel)
        {
            return bad(
                "hand_anchor_torso",
                "needs the torso channel 9 per tick (not in cumulative_channels)",
            );
        }
        if self.roll_anchor_reach_m > 0.0
            && (self.action_dim != checkvla_obs::action::DIM
                || self
                    .cumulative_channels
                    .contains(&crate::normalize::RollAnchor::wrist().channel))
        {
            return bad(
                "roll_anchor_reach_m",
                "needs the environment's action layout with the wrist roll's channel 7 per tick (not in cumulative_channels)",
            );
        }
        // the keys that refine the hand anchor need it on
        if self.hand_anchor_reach_m <= 0.0 {
            let needs_reach = [
                (
                    self.hand_anchor_feedback,
                    "hand_anchor_feedback",
                    "needs hand_anchor_reach_m > 0 (e.g. 0.9), the anchor whose path it closes",
                ),
                (
                    self.hand_anchor_wait_drive,
                    "hand_anchor_wait_drive",
                    "needs hand_anchor_reach_m > 0 (e.g. 0.9), the anchor whose path it holds",
                ),
                (
                    self.hand_anchor_torso,
                    "hand_anchor_torso",
                    "needs hand_anchor_reach_m > 0 (e.g. 0.9), the anchor whose path the torso carries",
                ),
                (
                    !self.hand_anchor_place.is_empty(),
                    "hand_anchor_place",
                    "needs hand_anchor_reach_m > 0 (e.g. 0.9), the reach within which it anchors the hand",
                ),
                (
                    !self.hand_anchor_parts.is_empty(),
                    "hand_anchor_parts",
                    "needs hand_anchor_reach_m > 0 (e.g. 0.9), the reach within which it anchors the hand",
                ),
            ];
            if let Some(&(_, field, why)) = needs_reach.iter().find(|(on, _, _)| *on) {
                return bad(field, why);
            }
        }
        let category_lists = [
            (
                &self.hand_anchor_place,
                "hand_anchor_place",
                "fixture-region categories as the environment names them, without blanks around them (e.g. [\"counter\", \"sink\", \"microwave\"])",
            ),
            (
                &self.hand_anchor_parts,
                "hand_anchor_parts",
                "fixture-part categories as the environment names them, without blanks around them (e.g. [\"cabinet door handle\", \"microwave door handle\"])",
            ),
        ];
        for (list, field, why) in category_lists {
            if list.iter().any(|c| c.trim().is_empty() || c.trim() != c) {
                return bad(field, why);
            }
        }
        if !(0.0..1.0).contains(&self.scene_dropout) {
            return bad(
                "scene_dropout",
                "must lie in [0, 1): the share of training samples shown without their scene (e.g. 0.1)",
            );
        }
        if self.mobility_anchor_place && self.mobility_anchor_m <= 0.0 {
            return bad(
                "mobility_anchor_place",
                "needs mobility_anchor_m > 0 (e.g. 0.7), the stance distance it anchors the carry with",
            );
        }
        Ok(())
    }
}

/// Default `PolicyTrainConfig::entity_dropout_keep_relevance`.
pub const ENTITY_DROPOUT_KEEP_RELEVANCE: f32 = 0.15;

fn is_default_keep_relevance(x: &f32) -> bool {
    *x == ENTITY_DROPOUT_KEEP_RELEVANCE
}

/// A training run of [`crate::train::train_policy`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyTrainConfig {
    pub model: PolicyConfig,
    /// Keyframe-bank rules used to rebuild real banks offline (tokens_per_keyframe is
    /// overridden by `model.pooled_tokens`).
    pub memory: checkvla_memory::MemoryConfig,
    pub optimizer: checkvla_nn::AdamWConfig,
    /// Optimiser steps.
    pub steps: usize,
    /// Samples (trajectory, tick, u, ε) per step; gradients are averaged.
    pub batch_size: usize,
    /// Features F are recomputed with the current model, and banks rebuilt from them, every
    /// this many steps (a "round").
    pub refresh_every_steps: usize,
    /// Linear warm-up steps, then cosine decay to `min_lr_frac` × lr.
    pub warmup_steps: usize,
    pub min_lr_frac: f64,
    /// Std floor of the action normaliser.
    pub normalizer_min_std: f32,
    /// Probability that a sample presents its first k ~ U{1..=clean_prefix_max_rows} rows as
    /// clean actions without loss, as the hard prefix does at inference (0 disables).
    pub clean_prefix_prob: f64,
    pub clean_prefix_max_rows: usize,
    /// Draw each sample's task uniformly first (then a chunk window of it uniformly); off:
    /// windows uniformly over all demonstrations, which favours long tasks.
    pub task_balanced: bool,
    /// Exponential moving average of the weights, the checkpoint's weights: per step
    /// `θ̄ ← d θ̄ + (1 − d) θ` with `d = min(ema_decay, (1 + step) / (10 + step))`; 0 keeps the
    /// last iterate.
    pub ema_decay: f64,
    /// Flow samples (u, ε, clean rows) per sampled observation: they share one prefix
    /// forward and backward, so K > 1 gives K loss terms for much less than K times the cost.
    /// The batch holds `batch_size` observations, `batch_size × flow_samples` loss terms.
    pub flow_samples: usize,
    /// How the flow time u of a sample is drawn.
    pub time_sampling: TimeSampling,
    /// How a sample's velocity loss is weighted by its flow time (left out of the serialised
    /// config when uniform).
    #[serde(skip_serializing_if = "LossWeighting::is_uniform")]
    pub loss_weighting: LossWeighting,
    /// Probability that a sample's chunk window starts at a chunk boundary of its
    /// demonstration (a tick that is a multiple of the horizon H: 0, H, 2H, ...), where an
    /// open-loop chunked policy is called; otherwise (and always at 0) the window is drawn
    /// uniformly over the task's windows. Left out of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero_f64")]
    pub boundary_sample_prob: f64,
    /// Touch force (N) above which a tick's fingers count as on a fixture (no object held),
    /// so that the tick's base commands are relabelled with the base's own motion over it
    /// (`relabel::held_base_labels`); 0, the default, keeps the recorded commands. Left out
    /// of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub relabel_held_base_force_n: f32,
    /// Probability with which a training sample loses each entity token whose relevance to the
    /// language input (the larger of its cosines with the instruction and with the subtask
    /// prompt, [`crate::encode::entity_relevance`]) is below `entity_dropout_keep_relevance`:
    /// the distractors and the fixtures nobody named. The named object, its source and
    /// destination and the part a subtask acts on stay, so a chunk still has what it needs,
    /// while the kitchen around it changes from sample to sample and identifies the kitchen
    /// less. Drawn per sample and token from the sample's own seed (thread count independent).
    /// 0, the default, keeps every token; left out of the serialised config when 0.
    #[serde(skip_serializing_if = "is_zero_f64")]
    pub entity_dropout: f64,
    /// Least relevance of an entity token that `entity_dropout` never drops. With the hashed
    /// text embedding a pick-and-place sentence gives its object, source and destination
    /// 0.19-0.25 and a distractor object at most 0.04 (`examples/entity_relevance`). Left out
    /// of the serialised config at its default.
    #[serde(skip_serializing_if = "is_default_keep_relevance")]
    pub entity_dropout_keep_relevance: f32,
    /// Worker threads for the per-sample forward/backward (results do not depend on it).
    pub threads: usize,
}

/// The distribution of the flow time u in training (u = 0 is pure noise, u = 1 the clean
/// chunk).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimeSampling {
    /// u ~ U(0, 1).
    Uniform,
    /// π0's schedule: u = s (1 − x), x ~ Beta(1.5, 1), s = 0.999. It puts more samples at the
    /// noisy end, where the velocity field must commit to the observation's chunk, and none
    /// in the last 0.1 % before the data, where the target is dominated by the noise.
    Beta,
}

/// Weight of a training sample's velocity loss as a function of its flow time u.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossWeighting {
    /// 1 for every u (Eq. S2).
    #[default]
    Uniform,
    /// max(1 − u, [`SAMPLE_MIN_GAP`])²: the squared error of the implied clean chunk
    /// Â = y + (1 − u) v (an x-loss). It moves the weight from nearly clean chunks, where the
    /// target is mostly the noise, to noisy ones, where the chunk must be read from the
    /// observation.
    Sample,
}

impl LossWeighting {
    pub fn is_uniform(&self) -> bool {
        *self == LossWeighting::Uniform
    }
    /// The factor on the loss of a sample at flow time u.
    pub fn weight(self, u: f64) -> f64 {
        match self {
            LossWeighting::Uniform => 1.0,
            LossWeighting::Sample => (1.0 - u).max(SAMPLE_MIN_GAP).powi(2),
        }
    }
}

impl TimeSampling {
    /// One u from a uniform draw `r` in [0, 1).
    pub fn u_from_uniform(self, r: f64) -> f64 {
        match self {
            Self::Uniform => r,
            // Beta(1.5, 1) has CDF x^1.5: x = r^(2/3)
            Self::Beta => 0.999 * (1.0 - r.powf(2.0 / 3.0)),
        }
    }
}

impl Default for PolicyTrainConfig {
    fn default() -> Self {
        let model = PolicyConfig::default();
        let memory = checkvla_memory::MemoryConfig {
            tokens_per_keyframe: model.pooled_tokens,
            ..Default::default()
        };
        Self {
            model,
            memory,
            optimizer: checkvla_nn::AdamWConfig {
                lr: 1e-3,
                weight_decay: 1e-4,
                max_grad_norm: Some(1.0),
                ..Default::default()
            },
            steps: 20_000,
            batch_size: 32,
            refresh_every_steps: 500,
            warmup_steps: 200,
            min_lr_frac: 0.05,
            normalizer_min_std: 1e-2,
            clean_prefix_prob: 0.3,
            clean_prefix_max_rows: 8,
            task_balanced: true,
            ema_decay: 0.999,
            flow_samples: 1,
            boundary_sample_prob: 0.0,
            relabel_held_base_force_n: 0.0,
            entity_dropout: 0.0,
            entity_dropout_keep_relevance: ENTITY_DROPOUT_KEEP_RELEVANCE,
            time_sampling: TimeSampling::Uniform,
            loss_weighting: LossWeighting::Uniform,
            threads: 2,
        }
    }
}
