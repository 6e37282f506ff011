//! Observation → network inputs: the hashed text of instruction and subtask prompt, the
//! proprio vector, and one feature row per visible entity (capped, deterministic order).
//! No learned weights here; the linear token embeddings live in `model`.

use checkvla_obs::{Entity, EntityKind, Observation, Seen};

use crate::config::PolicyConfig;
use crate::normalize::{Anchor, ChunkAnchor, HandTarget};
use crate::text;
use crate::PolicyError;

/// Per-entity scalar features before the category embedding: kind (2, one-hot), camera
/// (head, wrist flags: 2), position in base (3), yaw as sin, cos (2), half-size (3),
/// articulation state (1), in_gripper (1), and the entity's relevance to the language input
/// (2): the cosine between the hashed embedding of its category name and that of the
/// instruction, and of the subtask prompt (text-only grounding: "drawer handle" scores high
/// for "open the drawer", a distractor cup near zero; no simulator state is involved), and
/// its position relative to the end effector (3; base frame, from the proprioceptive
/// `ee_in_base`), so that "how far the hand still has to go" is a linear read-out.
pub const ENTITY_SCALAR_DIM: usize = 19;

/// What the prefix encoder reads from one observation.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsInputs {
    /// [embed(instruction); embed(subtask)], `(2 * text_dim)`.
    pub text: Vec<f32>,
    /// `Proprio::to_vec` and, with `range_scan_rays`, the scan's proximities
    /// 1 − min(r, R)/R, `(prefix_proprio_dim)`; the experts' state tokens read `..proprio_dim`.
    pub proprio: Vec<f32>,
    /// One row per kept entity, `(n_entities, entity_dim)` row-major (= column-major
    /// `(entity_dim, n_entities)`, one token column per entity).
    pub entities: Vec<f32>,
    pub n_entities: usize,
}

impl ObsInputs {
    /// The same inputs without their scene, as `PolicyConfig::scene_dropout` trains and scene
    /// guidance samples: no entity tokens, and the proprio vector's scene-derived tail (the
    /// target slots and the range scan, everything after `cfg.proprio_dim`) zeroed. The
    /// instruction, the robot's own state and its odometry stay.
    pub fn drop_scene(&mut self, cfg: &PolicyConfig) {
        self.entities.clear();
        self.n_entities = 0;
        if let Some(tail) = self.proprio.get_mut(cfg.proprio_dim..) {
            tail.fill(0.0);
        }
    }

    /// Drops each entity token whose relevance to the language input ([`entity_relevance`] of
    /// its row) is below `keep_relevance`, each with probability `p` drawn from `rng`, as
    /// `PolicyTrainConfig::entity_dropout` trains. Tokens at or above it always stay. Returns
    /// how many were dropped.
    pub fn drop_entities(
        &mut self,
        cfg: &PolicyConfig,
        p: f64,
        keep_relevance: f32,
        rng: &mut impl rand::Rng,
    ) -> usize {
        let ed = entity_dim(cfg);
        let mut kept = Vec::with_capacity(self.entities.len());
        for row in self.entities.chunks_exact(ed) {
            if entity_relevance(row) < keep_relevance && rng.gen_bool(p) {
                continue;
            }
            kept.extend_from_slice(row);
        }
        let dropped = self.n_entities - kept.len() / ed;
        self.entities = kept;
        self.n_entities -= dropped;
        dropped
    }
}

/// Column of an entity row holding its relevance to the instruction (the cosine between the
/// hashed embeddings of its category and of the instruction); the subtask prompt's follows.
pub const ENTITY_INSTRUCTION_RELEVANCE: usize = 14;

/// The relevance of the entity whose row is `row` to the language input: the larger of its
/// cosines with the instruction and with the subtask prompt.
pub fn entity_relevance(row: &[f32]) -> f32 {
    row[ENTITY_INSTRUCTION_RELEVANCE].max(row[ENTITY_INSTRUCTION_RELEVANCE + 1])
}

/// Position coordinates with Fourier features (`PolicyConfig::position_frequencies`): the
/// position in the base frame and the offset from the end effector.
pub const FOURIER_COORDS: usize = 6;

/// Width of one entity row: the scalars, the category embedding, the Fourier features of the
/// positions (sin, cos per coordinate and frequency), then the near-field features of the
/// offset from the end effector (three per scale).
pub fn entity_dim(cfg: &PolicyConfig) -> usize {
    ENTITY_SCALAR_DIM
        + cfg.category_dim
        + 2 * FOURIER_COORDS * cfg.position_frequencies
        + 3 * cfg.near_field_scales_m.len()
        + if cfg.host_frame {
            crate::config::HOST_FRAME_DIM
        } else {
            0
        }
}

/// The host of entity `i` (`PolicyConfig::host_frame`), among the other visible fixture parts
/// with half-widths of at least [`ANCHOR_MIN_HOLDER_HALF_M`] (counters, sinks, stoves, the
/// microwave's and cabinets' interiors, drawers; not handles, knobs or buttons). A part whose
/// category names a region's category as one of its words ("cabinet door handle": "cabinet",
/// "stove knob": "stove") is hosted by the nearest such region within
/// [`crate::config::HOST_NAMED_MAX_DISTANCE_M`]: an open door's handle stands a door's width in
/// front of its cabinet, farther than the counter below. Anything else, or a part whose named
/// region is not in view, by the region whose box (half-sizes about its centre, turned by its
/// heading) lies nearest, within [`crate::config::HOST_MAX_DISTANCE_M`]. Ties go to the larger
/// footprint, then to the earlier entity.
pub fn host_of(obs: &Observation, i: usize) -> Option<usize> {
    let e = obs.entities.get(i)?;
    let nearest = |named: bool, max_d: f32| {
        let mut best: Option<(f32, f32, usize)> = None;
        for (j, h) in obs.entities.iter().enumerate() {
            if j == i
                || h.kind != EntityKind::FixturePart
                || h.half_size[0].min(h.half_size[1]) < ANCHOR_MIN_HOLDER_HALF_M
                || (named && !e.category.split_whitespace().any(|w| w == h.category))
            {
                continue;
            }
            let l = in_host_frame(e.p_in_base, h);
            let out: [f32; 3] = std::array::from_fn(|k| (l[k].abs() - h.half_size[k]).max(0.0));
            let d = (out[0] * out[0] + out[1] * out[1] + out[2] * out[2]).sqrt();
            if d > max_d {
                continue;
            }
            let area = h.half_size[0] * h.half_size[1];
            if best.is_none_or(|(bd, ba, _)| d < bd || (d == bd && area > ba)) {
                best = Some((d, area, j));
            }
        }
        best.map(|b| b.2)
    };
    let named = (e.kind == EntityKind::FixturePart)
        .then(|| nearest(true, crate::config::HOST_NAMED_MAX_DISTANCE_M))
        .flatten();
    named.or_else(|| nearest(false, crate::config::HOST_MAX_DISTANCE_M))
}

/// `p` (base frame) in the frame of host `h`: offset from its centre along its x, y (turned
/// by its heading) and z.
fn in_host_frame(p: [f32; 3], h: &Entity) -> [f32; 3] {
    let (dx, dy) = (p[0] - h.p_in_base[0], p[1] - h.p_in_base[1]);
    let (s, c) = h.yaw_in_base.sin_cos();
    [c * dx + s * dy, -s * dx + c * dy, p[2] - h.p_in_base[2]]
}

/// The [`crate::config::HOST_FRAME_DIM`] host-frame values of entity `i`: 1, its offset in
/// the host's frame, sin and cos of its heading relative to the host's; zeros without a host.
fn push_host_frame(out: &mut Vec<f32>, obs: &Observation, i: usize) {
    match host_of(obs, i) {
        Some(j) => {
            let (e, h) = (&obs.entities[i], &obs.entities[j]);
            out.push(1.0);
            out.extend_from_slice(&in_host_frame(e.p_in_base, h));
            let rel = e.yaw_in_base - h.yaw_in_base;
            out.push(rel.sin());
            out.push(rel.cos());
        }
        None => out.extend_from_slice(&[0.0; crate::config::HOST_FRAME_DIM]),
    }
}

/// Appends sin(ω_k x), cos(ω_k x) for each coordinate x of `coords` and ω_k = (π/4)·2^k,
/// k < `n` (coordinate-major).
fn push_fourier(out: &mut Vec<f32>, coords: &[f32], n: usize) {
    for &x in coords {
        for k in 0..n {
            let w = std::f64::consts::FRAC_PI_4 * (1u64 << k) as f64;
            let (s, c) = (w * x as f64).sin_cos();
            out.push(s as f32);
            out.push(c as f32);
        }
    }
}

/// The visible entities of `kind` with their relevance to the subtask prompt `sub_v`, highest
/// first (ties: nearest to the hand).
fn ranked_by_relevance<'a>(
    cfg: &PolicyConfig,
    obs: &'a Observation,
    kind: EntityKind,
    sub_v: &[f32],
) -> Vec<(f32, &'a checkvla_obs::Entity)> {
    let ee = obs.proprio.ee_in_base;
    let mut ranked: Vec<(f32, f32, &checkvla_obs::Entity)> = obs
        .entities
        .iter()
        .filter(|e| e.kind == kind)
        .map(|e| {
            let rel = text::dot(&text::embed_cached(&e.category, cfg.text_dim), sub_v);
            let d2: f32 = (0..3).map(|k| (e.p_in_base[k] - ee[k]).powi(2)).sum();
            (rel, d2, e)
        })
        .collect();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.total_cmp(&b.1)));
    ranked.into_iter().map(|(rel, _, e)| (rel, e)).collect()
}

/// Appends the target slots (`PolicyConfig::target_slots`) to `out`: the objects most
/// relevant to the subtask prompt `sub_v`, then the fixture parts most relevant to it, each
/// highest relevance first (ties: nearest to the hand).
fn push_target_slots(out: &mut Vec<f32>, cfg: &PolicyConfig, obs: &Observation, sub_v: &[f32]) {
    let ee = obs.proprio.ee_in_base;
    for kind in [EntityKind::Object, EntityKind::FixturePart] {
        let ranked = ranked_by_relevance(cfg, obs, kind, sub_v);
        for slot in 0..cfg.target_slots {
            match ranked.get(slot) {
                Some(&(rel, e)) => {
                    out.extend((0..3).map(|k| e.p_in_base[k] - ee[k]));
                    out.extend_from_slice(&e.p_in_base);
                    out.push(rel);
                }
                None => out.extend([0.0; crate::config::TARGET_SLOT_DIM]),
            }
        }
    }
}

/// The visible entity of `kind` most relevant to `prompt` (ties: nearest to the hand), if its
/// relevance is at least `min_rel`: the target of the mobility and hand anchors.
fn most_relevant<'a>(
    cfg: &PolicyConfig,
    obs: &'a Observation,
    prompt: &str,
    kind: EntityKind,
    min_rel: f32,
) -> Option<&'a checkvla_obs::Entity> {
    most_relevant_kept(cfg, obs, prompt, kind, min_rel, |_| true)
}

/// [`most_relevant`] among the visible entities of `kind` that `keep` accepts.
fn most_relevant_kept<'a>(
    cfg: &PolicyConfig,
    obs: &'a Observation,
    prompt: &str,
    kind: EntityKind,
    min_rel: f32,
    keep: impl Fn(&checkvla_obs::Entity) -> bool,
) -> Option<&'a checkvla_obs::Entity> {
    let v = text::embed_cached(prompt, cfg.text_dim);
    ranked_by_relevance(cfg, obs, kind, &v)
        .into_iter()
        .find(|(_, e)| keep(e))
        .filter(|(rel, _)| *rel >= min_rel)
        .map(|(_, e)| e)
}

/// The visible fixture part of a `PolicyConfig::hand_anchor_parts` category most relevant to
/// `prompt` (ties: nearest to the hand), if its relevance is at least
/// [`crate::config::ANCHOR_MIN_RELEVANCE`]: the hand anchor's target of a subtask without an
/// object.
fn most_relevant_part<'a>(
    cfg: &PolicyConfig,
    obs: &'a Observation,
    prompt: &str,
) -> Option<&'a checkvla_obs::Entity> {
    if cfg.hand_anchor_parts.is_empty() {
        return None;
    }
    most_relevant_kept(
        cfg,
        obs,
        prompt,
        EntityKind::FixturePart,
        crate::config::ANCHOR_MIN_RELEVANCE,
        |e| cfg.hand_anchor_parts.contains(&e.category),
    )
}

/// The anchor pose of a chunk that starts at `obs` (`PolicyConfig::mobility_anchor_m`): a
/// stance in the base frame, (x, y) and heading. None when the option is off.
///
/// The target is the visible object most relevant to the subtask prompt when its relevance is
/// at least [`crate::config::ANCHOR_MIN_OBJECT_RELEVANCE`] (the object a pick drives to), else
/// the fixture part most relevant to it with at least [`crate::config::ANCHOR_MIN_RELEVANCE`]
/// (ties: nearest to the hand). The stance faces the fixture whose footprint holds the target
/// (the largest such: the counter under an object, the sink itself), heading = its yaw + π,
/// and stands `mobility_anchor_m` before the target along that heading, as the expert's pick
/// and navigation stances do.
///
/// While the gripper holds an object, the target is, with `mobility_anchor_place`, the fixture
/// part most relevant to the prompt's place clause ([`place_clause`]; the whole hashed sentence
/// scores a place's source, "counter", above its destination). Without the option there is no
/// anchor then.
///
/// (0, 0, 0), no anchor: when no entity is relevant enough, when no fixture's footprint holds
/// the target, or when a place's destination is one of several visible fixture parts of its
/// category more than [`ANCHOR_PLACE_SAME_SPOT_M`] apart (one counter of several).
pub fn mobility_anchor(cfg: &PolicyConfig, obs: &Observation) -> Option<Anchor> {
    let standoff = cfg.mobility_anchor_m;
    if standoff <= 0.0 {
        return None;
    }
    let best = |prompt: &str, kind, min_rel| most_relevant(cfg, obs, prompt, kind, min_rel);
    let target = if obs.entities.iter().any(|e| e.in_gripper) {
        let clause = place_clause(&obs.subtask).filter(|_| cfg.mobility_anchor_place);
        clause
            .and_then(|c| {
                best(
                    c,
                    EntityKind::FixturePart,
                    crate::config::ANCHOR_MIN_RELEVANCE,
                )
            })
            .filter(|t| {
                // a destination the clause does not single out (one of several counters): no
                // anchor, rather than a stance before the wrong one
                !obs.entities.iter().any(|e| {
                    e.kind == EntityKind::FixturePart
                        && e.category == t.category
                        && (e.p_in_base[0] - t.p_in_base[0]).hypot(e.p_in_base[1] - t.p_in_base[1])
                            > ANCHOR_PLACE_SAME_SPOT_M
                })
            })
    } else {
        best(
            &obs.subtask,
            EntityKind::Object,
            crate::config::ANCHOR_MIN_OBJECT_RELEVANCE,
        )
        .or_else(|| {
            best(
                &obs.subtask,
                EntityKind::FixturePart,
                crate::config::ANCHOR_MIN_RELEVANCE,
            )
        })
    };
    let Some(target) = target else {
        return Some([0.0; 3]);
    };
    let (tx, ty) = (target.p_in_base[0], target.p_in_base[1]);
    let holder = obs
        .entities
        .iter()
        .filter(|e| {
            e.kind == EntityKind::FixturePart
                && e.half_size[0].min(e.half_size[1]) >= ANCHOR_MIN_HOLDER_HALF_M
        })
        .filter(|e| {
            let [lx, ly, _] = in_host_frame([tx, ty, 0.0], e);
            lx.abs() <= e.half_size[0] + ANCHOR_FOOTPRINT_MARGIN_M
                && ly.abs() <= e.half_size[1] + ANCHOR_FOOTPRINT_MARGIN_M
        })
        .max_by(|a, b| {
            (a.half_size[0] * a.half_size[1]).total_cmp(&(b.half_size[0] * b.half_size[1]))
        });
    let Some(holder) = holder else {
        return Some([0.0; 3]);
    };
    let heading = wrap_angle(holder.yaw_in_base + std::f32::consts::PI);
    let (s, c) = heading.sin_cos();
    let pose = [tx - standoff * c, ty - standoff * s, heading];
    if pose.iter().all(|x| x.is_finite()) {
        Some(pose)
    } else {
        Some([0.0; 3])
    }
}

/// The hand target of a chunk that starts at `obs` (`PolicyConfig::hand_anchor_reach_m`): where
/// the subtask's object and the end effector stand in the base frame. None when the option is
/// off or there is no anchor.
///
/// The object is the visible object most relevant to the subtask prompt, with a relevance of
/// at least [`crate::config::ANCHOR_MIN_OBJECT_RELEVANCE`] (the object a pick reaches for);
/// without one, the fixture part of a `hand_anchor_parts` category most relevant to it
/// ([`most_relevant_part`]: the handle of the door a prompt opens).
/// While the gripper holds an object, the target is the hand's release point in the place
/// clause's destination when that is a region of a `hand_anchor_place` category
/// ([`place_point`]); otherwise there is no anchor then.
/// No anchor: while the base drives faster than
/// [`HAND_ANCHOR_MAX_BASE_SPEED_MPS`] (the chunk will move the object in the base frame), when
/// no object is relevant enough, or when the object stands farther than `hand_anchor_reach_m`
/// from the base centre or more than [`HAND_ANCHOR_MAX_BEARING_RAD`] off the base's heading (in
/// the plane: the base has yet to drive or turn to it).
pub fn hand_anchor(cfg: &PolicyConfig, obs: &Observation) -> Option<HandTarget> {
    let reach = cfg.hand_anchor_reach_m;
    if reach <= 0.0 {
        return None;
    }
    let vel = obs.proprio.base_vel;
    if vel[0].hypot(vel[1]) > HAND_ANCHOR_MAX_BASE_SPEED_MPS {
        return None;
    }
    let target = if let Some(held) = obs.entities.iter().find(|e| e.in_gripper) {
        place_point(cfg, obs, held)
    } else {
        most_relevant(
            cfg,
            obs,
            &obs.subtask,
            EntityKind::Object,
            crate::config::ANCHOR_MIN_OBJECT_RELEVANCE,
        )
        .or_else(|| most_relevant_part(cfg, obs, &obs.subtask))
        .map(|e| e.p_in_base)
    }
    .filter(|p| p[0].hypot(p[1]) <= reach && p[1].atan2(p[0]).abs() <= HAND_ANCHOR_MAX_BEARING_RAD);
    let t = HandTarget {
        object: target?,
        hand: obs.proprio.ee_in_base,
    };
    t.object
        .iter()
        .chain(&t.hand)
        .all(|x| x.is_finite())
        .then_some(t)
}

/// Where the hand would release `held` in the destination of the prompt's place clause
/// ([`place_clause`]), base frame (`PolicyConfig::hand_anchor_place`): the destination is the
/// visible fixture region of a `hand_anchor_place` category most relevant to the clause
/// (relevance at least [`crate::config::ANCHOR_MIN_RELEVANCE`]; ties: nearest to the hand, so
/// one counter of several is the one at hand). In the plane the point is the one of the
/// region's footprint nearest the base centre, inset by the held object's footprint half-width
/// plus [`PLACE_INSET_M`] (the region's centre line where it is narrower than that): a
/// counter's front edge straight ahead, the pulled-out front of a drawer whose back runs under
/// the counter top, an enclosure's opening, as the expert's spots are; up, the region's floor
/// plus the object's half-height plus [`PLACE_DROP_M`], plus the hand's height above the
/// object now, so the object would stand on the floor with the grasp unchanged. None: an empty
/// list, no place clause, no such region, or a non-finite pose.
pub fn place_point(
    cfg: &PolicyConfig,
    obs: &Observation,
    held: &checkvla_obs::Entity,
) -> Option<[f32; 3]> {
    if cfg.hand_anchor_place.is_empty() {
        return None;
    }
    let clause = place_clause(&obs.subtask)?;
    let region = most_relevant_kept(
        cfg,
        obs,
        clause,
        EntityKind::FixturePart,
        crate::config::ANCHOR_MIN_RELEVANCE,
        |e| cfg.hand_anchor_place.contains(&e.category),
    )?;
    let (c, h) = (region.p_in_base, region.half_size);
    let inset = held.half_size[0].max(held.half_size[1]) + PLACE_INSET_M;
    let (s, co) = region.yaw_in_base.sin_cos();
    // the base centre is the base frame's origin
    let (dx, dy) = (-c[0], -c[1]);
    let local = [co * dx + s * dy, -s * dx + co * dy];
    let lim = [(h[0] - inset).max(0.0), (h[1] - inset).max(0.0)];
    let (lx, ly) = (
        local[0].clamp(-lim[0], lim[0]),
        local[1].clamp(-lim[1], lim[1]),
    );
    let hand_above = obs.proprio.ee_in_base[2] - held.p_in_base[2];
    let p = [
        c[0] + co * lx - s * ly,
        c[1] + s * lx + co * ly,
        c[2] - h[2] + held.half_size[2] + PLACE_DROP_M + hand_above,
    ];
    p.iter().all(|x| x.is_finite()).then_some(p)
}

/// Clearance of a place point from its region's edge beyond the held object's half-width, m.
pub const PLACE_INSET_M: f32 = 0.03;
/// Height above its resting height at which a place point releases the object, m (the
/// expert's release height).
pub const PLACE_DROP_M: f32 = 0.012;

/// Fastest planar base speed at which a chunk's start gets a hand anchor, m/s: the expert's
/// base stands still at its pick stance (a drive runs at up to 0.5 m/s).
pub const HAND_ANCHOR_MAX_BASE_SPEED_MPS: f32 = 0.1;

/// Largest bearing of the object from the base's heading at which a chunk's start gets a hand
/// anchor, rad (about 57°; the expert's pick stances face the object).
pub const HAND_ANCHOR_MAX_BEARING_RAD: f32 = 1.0;

/// Every anchor of a chunk that starts at `obs`: [`mobility_anchor`], [`hand_anchor`] and
/// [`roll_anchor`].
pub fn chunk_anchor(cfg: &PolicyConfig, obs: &Observation) -> ChunkAnchor {
    ChunkAnchor {
        base: mobility_anchor(cfg, obs),
        hand: hand_anchor(cfg, obs),
        roll: roll_anchor(cfg, obs),
    }
}

/// Highest hand pitch at which a chunk's start gets a roll anchor, rad: the hand points down
/// (−π/2 in a top-down grasp), so its roll turns the opening in the horizontal plane.
pub const ROLL_ANCHOR_MAX_PITCH_RAD: f32 = -std::f32::consts::FRAC_PI_4;

/// The wrist turn of a chunk that starts at `obs` (`PolicyConfig::roll_anchor_reach_m`), rad:
/// how far the wrist roll must still turn for a downward gripper's opening to stand across the
/// object it reaches for ([`wrist_turn`]). None when the option is off, while the gripper
/// holds an object, while the hand does not point down (pitch above
/// [`ROLL_ANCHOR_MAX_PITCH_RAD`]: a side grasp, which the expert makes unrolled), and with the
/// gates of [`hand_anchor`]'s object: the base driving faster than
/// [`HAND_ANCHOR_MAX_BASE_SPEED_MPS`], no object relevant enough, the object beyond the reach
/// or more than [`HAND_ANCHOR_MAX_BEARING_RAD`] off the base's heading.
pub fn roll_anchor(cfg: &PolicyConfig, obs: &Observation) -> Option<f32> {
    let reach = cfg.roll_anchor_reach_m;
    let p = &obs.proprio;
    if reach <= 0.0
        || p.base_vel[0].hypot(p.base_vel[1]) > HAND_ANCHOR_MAX_BASE_SPEED_MPS
        || p.hand_pitch > ROLL_ANCHOR_MAX_PITCH_RAD
        || obs.entities.iter().any(|e| e.in_gripper)
    {
        return None;
    }
    let shoulder_yaw = *p.arm_q.first()?;
    let object = most_relevant(
        cfg,
        obs,
        &obs.subtask,
        EntityKind::Object,
        crate::config::ANCHOR_MIN_OBJECT_RELEVANCE,
    )?;
    let o = object.p_in_base;
    if o[0].hypot(o[1]) > reach || o[1].atan2(o[0]).abs() > HAND_ANCHOR_MAX_BEARING_RAD {
        return None;
    }
    let turn = wrist_turn(
        opening_heading(shoulder_yaw, p.hand_pitch, p.wrist_roll),
        grasp_opening(object),
        p.wrist_roll,
    );
    turn.is_finite().then_some(turn)
}

/// Heading in the base frame of the gripper's opening (the direction the fingers close along)
/// for the arm's shoulder yaw, hand pitch and wrist roll, rad: the arm is a yaw–pitch–pitch–
/// pitch–roll chain whose hand, pitched by P about its lateral axis and rolled by r about its
/// own, has its opening along (−sin r sin P, cos r) in the shoulder's frame. With the hand
/// pointing down (P = −π/2) that is the shoulder yaw plus π/2 minus the roll.
pub fn opening_heading(shoulder_yaw: f32, hand_pitch: f32, wrist_roll: f32) -> f32 {
    let (s, c) = wrist_roll.sin_cos();
    shoulder_yaw + c.atan2(-s * hand_pitch.sin())
}

/// Where a top-down grasp of `object` wants the gripper's opening, heading in the base frame,
/// rad (modulo π): across the narrow horizontal side of a box or loaf, across a straw (whose
/// length is its first extent), across the base's heading for a round object (equal
/// horizontal extents), as the scripted expert grasps them.
pub fn grasp_opening(object: &Entity) -> f32 {
    let [hx, hy, _] = object.half_size;
    if (hx - hy).abs() <= ROUND_EXTENT_TOLERANCE_M {
        std::f32::consts::FRAC_PI_2
    } else if hx < hy {
        object.yaw_in_base
    } else {
        object.yaw_in_base + std::f32::consts::FRAC_PI_2
    }
}

/// Largest difference of an object's two horizontal half-extents for it to count as round, m.
const ROUND_EXTENT_TOLERANCE_M: f32 = 1e-4;

/// The wrist roll's change that turns an opening at heading `current` to `wanted` (both base
/// frame, rad), from the roll `roll`: to [`checkvla_obs::grasp_roll_target`], the expert's
/// roll target.
pub fn wrist_turn(current: f32, wanted: f32, roll: f32) -> f32 {
    (checkvla_obs::grasp_roll_target(current as f64, wanted as f64, roll as f64) - roll as f64)
        as f32
}

/// The place clause of a pick-and-place prompt: the words after its last "place it" ("in the
/// sink" of "pick the cup from the counter and place it in the sink"); None without one.
pub fn place_clause(prompt: &str) -> Option<&str> {
    let (_, clause) = prompt.rsplit_once("place it ")?;
    let clause = clause.trim();
    (!clause.is_empty()).then_some(clause)
}

/// Farthest apart (in the plane) two visible fixture parts of a place destination's category
/// may be for the place clause to single out one destination (a stack of drawers), m.
const ANCHOR_PLACE_SAME_SPOT_M: f32 = 0.3;
/// Margin around a fixture's footprint within which it holds an anchor's target, m.
const ANCHOR_FOOTPRINT_MARGIN_M: f32 = 0.02;
/// Least half-width of a fixture that an anchor's stance faces, m: a station (counter, sink,
/// stove, microwave), not a handle, knob or button, whose yaw turns with its door.
const ANCHOR_MIN_HOLDER_HALF_M: f32 = 0.15;

/// `a` wrapped into [−π, π).
pub(crate) fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    (a + PI).rem_euclid(TAU) - PI
}

/// Encodes `obs`; errors on a proprio of the wrong length or non-finite values.
pub fn encode_observation(cfg: &PolicyConfig, obs: &Observation) -> Result<ObsInputs, PolicyError> {
    let mut text_v = Vec::with_capacity(2 * cfg.text_dim);
    text_v.extend_from_slice(&text::embed_cached(&obs.instruction, cfg.text_dim));
    text_v.extend_from_slice(&text::embed_cached(&obs.subtask, cfg.text_dim));
    let (instr_v, sub_v) = text_v.split_at(cfg.text_dim);
    let mut proprio = if cfg.hide_odometry {
        checkvla_obs::Proprio {
            base_odom: [0.0; 3],
            ..obs.proprio.clone()
        }
        .to_vec()
    } else {
        obs.proprio.to_vec()
    };
    if proprio.len() != cfg.proprio_dim {
        return Err(PolicyError::ProprioDim {
            expected: cfg.proprio_dim,
            got: proprio.len(),
        });
    }
    if proprio.iter().any(|x| !x.is_finite()) {
        return Err(PolicyError::NonFinite { what: "proprio" });
    }
    if cfg.target_slots > 0 {
        push_target_slots(&mut proprio, cfg, obs, sub_v);
        if proprio.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite { what: "entity" });
        }
    }
    if cfg.range_scan_rays > 0 {
        let scan = obs.range_scan.as_deref().unwrap_or(&[]);
        if scan.len() != cfg.range_scan_rays {
            return Err(PolicyError::RangeScan {
                expected: cfg.range_scan_rays,
                got: scan.len(),
            });
        }
        if scan.iter().any(|r| !r.is_finite()) {
            return Err(PolicyError::NonFinite { what: "range scan" });
        }
        let max = checkvla_obs::RANGE_SCAN_MAX_M;
        proprio.extend(scan.iter().map(|&r| 1.0 - r.clamp(0.0, max) / max));
    }
    // Keep the `max_entities` nearest to the base (ties: earlier first), in observation order.
    let mut idx: Vec<usize> = (0..obs.entities.len()).collect();
    if idx.len() > cfg.max_entities {
        let d2 = |i: usize| {
            let p = obs.entities[i].p_in_base;
            p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
        };
        idx.sort_by(|&a, &b| d2(a).total_cmp(&d2(b)).then(a.cmp(&b)));
        idx.truncate(cfg.max_entities);
        idx.sort_unstable();
    }
    let ed = entity_dim(cfg);
    let mut entities = Vec::with_capacity(idx.len() * ed);
    for &i in &idx {
        let e = &obs.entities[i];
        let start = entities.len();
        entities.push((e.kind == EntityKind::Object) as u8 as f32);
        entities.push((e.kind == EntityKind::FixturePart) as u8 as f32);
        entities.push(matches!(e.seen, Seen::Head | Seen::Both) as u8 as f32);
        entities.push(matches!(e.seen, Seen::Wrist | Seen::Both) as u8 as f32);
        entities.extend_from_slice(&e.p_in_base);
        entities.push(e.yaw_in_base.sin());
        entities.push(e.yaw_in_base.cos());
        entities.extend_from_slice(&e.half_size);
        entities.push(e.state);
        entities.push(e.in_gripper as u8 as f32);
        let cat = text::embed_cached(&e.category, cfg.text_dim);
        entities.push(text::dot(&cat, instr_v));
        entities.push(text::dot(&cat, sub_v));
        let ee = obs.proprio.ee_in_base;
        let from_ee: [f32; 3] = std::array::from_fn(|k| e.p_in_base[k] - ee[k]);
        entities.extend_from_slice(&from_ee);
        entities.extend_from_slice(&text::embed_cached(&e.category, cfg.category_dim));
        if cfg.position_frequencies > 0 {
            let coords: [f32; FOURIER_COORDS] = std::array::from_fn(|k| {
                if k < 3 {
                    e.p_in_base[k]
                } else {
                    from_ee[k - 3]
                }
            });
            push_fourier(&mut entities, &coords, cfg.position_frequencies);
        }
        for &s in &cfg.near_field_scales_m {
            entities.extend(from_ee.iter().map(|d| (d / s).tanh()));
        }
        if cfg.host_frame {
            push_host_frame(&mut entities, obs, i);
        }
        if entities[start..].iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite { what: "entity" });
        }
    }
    Ok(ObsInputs {
        text: text_v,
        proprio,
        entities,
        n_entities: idx.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MobilityFrame, TARGET_SLOT_DIM};
    use checkvla_obs::{Entity, Proprio};

    fn ent(kind: EntityKind, category: &str) -> Entity {
        Entity {
            kind,
            category: category.into(),
            seen: Seen::Head,
            p_in_base: [0.5, 0.0, 0.8],
            yaw_in_base: 0.0,
            half_size: [0.02, 0.06, 0.02],
            state: 0.0,
            in_gripper: false,
        }
    }

    /// `obs` encoded with the full preset's 256-wide text embedding, whose relevances separate
    /// named from unnamed categories; the configuration and the entity row width beside it.
    fn encoded_with_wide_text(obs: &Observation) -> (PolicyConfig, ObsInputs, usize) {
        let cfg = PolicyConfig {
            proprio_dim: obs.proprio.to_vec().len(),
            text_dim: 256,
            ..Default::default()
        };
        let x = encode_observation(&cfg, obs).unwrap();
        let ed = entity_dim(&cfg);
        (cfg, x, ed)
    }

    /// "pick the cup" with the hand at (0.4, 0.1, 0.9) in the base frame.
    fn hand_at_040_010_090(entities: Vec<Entity>) -> Observation {
        Observation {
            proprio: Proprio {
                ee_in_base: [0.4, 0.1, 0.9],
                ..Default::default()
            },
            entities,
            instruction: "pick the cup".into(),
            ..Default::default()
        }
    }

    #[test]
    fn entity_rows_carry_the_offset_from_the_end_effector() {
        let obs = hand_at_040_010_090(vec![ent(EntityKind::Object, "cup")]);
        let cfg = PolicyConfig {
            proprio_dim: obs.proprio.to_vec().len(),
            ..Default::default()
        };
        let x = encode_observation(&cfg, &obs).unwrap();
        let off = &x.entities[16..19];
        let want = [0.5 - 0.4, 0.0 - 0.1, 0.8 - 0.9];
        for k in 0..3 {
            assert!((off[k] - want[k]).abs() < 1e-6, "{off:?} vs {want:?}");
        }
    }

    #[test]
    fn position_fourier_features_follow_the_category_embedding() {
        let obs = hand_at_040_010_090(vec![
            ent(EntityKind::Object, "cup"),
            ent(EntityKind::Object, "bowl"),
        ]);
        let base = PolicyConfig {
            proprio_dim: obs.proprio.to_vec().len(),
            ..Default::default()
        };
        let cfg = PolicyConfig {
            position_frequencies: 3,
            ..base.clone()
        };
        assert_eq!(entity_dim(&cfg), entity_dim(&base) + 36);
        let (x0, x) = (
            encode_observation(&base, &obs).unwrap(),
            encode_observation(&cfg, &obs).unwrap(),
        );
        let (d0, d) = (entity_dim(&base), entity_dim(&cfg));
        assert_eq!(x.entities.len(), 2 * d);
        for i in 0..2 {
            // the rows without the features are unchanged
            assert_eq!(
                x.entities[i * d..i * d + d0],
                x0.entities[i * d0..(i + 1) * d0]
            );
            let f = &x.entities[i * d + d0..(i + 1) * d];
            let coords = [0.5, 0.0, 0.8, 0.5 - 0.4, -0.1, 0.8 - 0.9];
            for (c, &v) in coords.iter().enumerate() {
                for k in 0..3 {
                    let w = std::f32::consts::FRAC_PI_4 * (1 << k) as f32;
                    let (s, co) = (f[(c * 3 + k) * 2], f[(c * 3 + k) * 2 + 1]);
                    assert!((s - (w * v).sin()).abs() < 1e-5, "coord {c} k {k}: {s}");
                    assert!((co - (w * v).cos()).abs() < 1e-5, "coord {c} k {k}: {co}");
                }
            }
        }
        let bad = PolicyConfig {
            position_frequencies: crate::config::MAX_POSITION_FREQUENCIES + 1,
            ..base
        };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("position_frequencies"), "{err}");
    }

    #[test]
    fn near_field_features_resolve_centimetres_of_the_offset_from_the_hand() {
        let obs = hand_at_040_010_090(vec![
            ent(EntityKind::Object, "cup"),
            ent(EntityKind::Object, "bowl"),
        ]);
        let base = PolicyConfig {
            proprio_dim: obs.proprio.to_vec().len(),
            position_frequencies: 2,
            ..Default::default()
        };
        let cfg = PolicyConfig {
            near_field_scales_m: vec![0.05, 0.2],
            ..base.clone()
        };
        assert_eq!(entity_dim(&cfg), entity_dim(&base) + 6);
        let (x0, x) = (
            encode_observation(&base, &obs).unwrap(),
            encode_observation(&cfg, &obs).unwrap(),
        );
        let (d0, d) = (entity_dim(&base), entity_dim(&cfg));
        let off = [0.5f32 - 0.4, 0.0 - 0.1, 0.8 - 0.9];
        for i in 0..2 {
            assert_eq!(
                x.entities[i * d..i * d + d0],
                x0.entities[i * d0..(i + 1) * d0]
            );
            let f = &x.entities[i * d + d0..(i + 1) * d];
            for (j, s) in [0.05f32, 0.2].into_iter().enumerate() {
                for k in 0..3 {
                    let want = (off[k] / s).tanh();
                    assert!((f[3 * j + k] - want).abs() < 1e-6, "scale {s} coord {k}");
                }
            }
        }
        // a 2 cm move of the hand moves the 5 cm feature by about 0.4 near the object, the raw
        // offset by 0.02
        let mut near = hand_at_040_010_090(vec![ent(EntityKind::Object, "cup")]);
        near.proprio.ee_in_base = [0.5, 0.0, 0.8];
        let mut moved = near.clone();
        moved.proprio.ee_in_base[1] -= 0.02;
        let (a, b) = (
            encode_observation(&cfg, &near).unwrap().entities,
            encode_observation(&cfg, &moved).unwrap().entities,
        );
        // the raw offset's sideways coordinate closes the entity scalars (x, y, z last)
        let raw_y = ENTITY_SCALAR_DIM - 2;
        assert!((b[raw_y] - a[raw_y] - 0.02).abs() < 1e-6);
        assert!((b[d0 + 1] - a[d0 + 1] - (0.4f32).tanh()).abs() < 1e-5);
        for bad in [vec![0.0], vec![f32::NAN], vec![0.1; 9]] {
            let cfg = PolicyConfig {
                near_field_scales_m: bad,
                ..base.clone()
            };
            let err = cfg.validate().unwrap_err().to_string();
            assert!(err.contains("near_field_scales_m"), "{err}");
        }
    }

    #[test]
    fn entities_named_by_the_language_input_score_high_relevance() {
        let obs = Observation {
            tick: 0,
            proprio: Proprio::default(),
            entities: vec![
                ent(EntityKind::FixturePart, "drawer handle"),
                ent(EntityKind::Object, "cup"),
                ent(EntityKind::FixturePart, "microwave button"),
            ],
            instruction: "open the drawer and put the cup in it".into(),
            subtask: "open the drawer".into(),
            head_depth: None,
            wrist_depth: None,
            range_scan: None,
        };
        let (_, x, ed) = encoded_with_wide_text(&obs);
        let rel = |i: usize, k: usize| x.entities[i * ed + ENTITY_INSTRUCTION_RELEVANCE + k];
        // subtask relevance: the handle of the named fixture, not the cup or the button
        assert!(rel(0, 1) > 0.3, "drawer handle: {}", rel(0, 1));
        assert!(rel(0, 1) > rel(1, 1) + 0.25 && rel(0, 1) > rel(2, 1) + 0.25);
        // the instruction names both the drawer and the cup
        assert!(
            rel(1, 0) > rel(2, 0) + 0.1,
            "cup {} vs button {}",
            rel(1, 0),
            rel(2, 0)
        );
    }

    #[test]
    fn a_range_scan_becomes_proximities_after_the_proprio_vector_and_is_required() {
        let mut obs = Observation {
            range_scan: Some(vec![0.0, 1.0, 4.0, 9.0]),
            ..Default::default()
        };
        let p = obs.proprio.to_vec();
        let cfg = PolicyConfig {
            proprio_dim: p.len(),
            range_scan_rays: 4,
            ..Default::default()
        };
        let x = encode_observation(&cfg, &obs).unwrap();
        assert_eq!(x.proprio.len(), cfg.prefix_proprio_dim());
        assert_eq!(&x.proprio[..p.len()], &p[..]);
        // 1 - min(r, 4 m) / 4 m: touching 1, beyond the range 0
        assert_eq!(&x.proprio[p.len()..], &[1.0, 0.75, 0.0, 0.0]);
        // a policy without the scan ignores it
        let plain = PolicyConfig {
            range_scan_rays: 0,
            ..cfg.clone()
        };
        assert_eq!(encode_observation(&plain, &obs).unwrap().proprio, p);
        // missing or of the wrong length: refused, naming both lengths and the setting
        for scan in [None, Some(vec![1.0; 3])] {
            obs.range_scan = scan;
            let e = encode_observation(&cfg, &obs).unwrap_err().to_string();
            assert!(
                e.contains("4-ray") && e.contains("range_scan_rays = 4"),
                "{e}"
            );
        }
        obs.range_scan = Some(vec![1.0, f32::NAN, 1.0, 1.0]);
        assert!(encode_observation(&cfg, &obs).is_err());
    }

    #[test]
    fn hidden_odometry_reads_every_pose_as_the_start_pose_and_keeps_the_rest() {
        let mut obs = Observation::default();
        obs.proprio.base_vel = [0.2, -0.1, 0.3];
        obs.proprio.base_odom = [1.5, -2.0, 0.7];
        obs.proprio.torso_m = 0.25;
        let p = obs.proprio.to_vec();
        let cfg = PolicyConfig {
            proprio_dim: p.len(),
            hide_odometry: true,
            ..Default::default()
        };
        let x = encode_observation(&cfg, &obs).unwrap().proprio;
        assert_eq!(&x[3..7], &[0.0, 0.0, 0.0, 1.0]);
        assert_eq!(&x[..3], &p[..3], "base velocity stays");
        assert_eq!(&x[7..], &p[7..], "arm, torso and gripper state stay");
        // two poses, one encoding; without the setting the pose is read
        let mut moved = obs.clone();
        moved.proprio.base_odom = [-3.0, 0.5, -2.0];
        assert_eq!(encode_observation(&cfg, &moved).unwrap().proprio, x);
        let plain = PolicyConfig {
            hide_odometry: false,
            ..cfg.clone()
        };
        assert_eq!(encode_observation(&plain, &obs).unwrap().proprio, p);
        assert_ne!(encode_observation(&plain, &moved).unwrap().proprio, p);
    }

    #[test]
    fn target_slots_carry_the_named_object_and_fixture_part_first_and_pad_with_zeros() {
        let ent = |kind: EntityKind, category: &str, p: [f32; 3]| Entity {
            kind,
            category: category.into(),
            seen: Seen::Head,
            p_in_base: p,
            yaw_in_base: 0.0,
            half_size: [0.03; 3],
            state: 0.0,
            in_gripper: false,
        };
        let mut obs = Observation {
            subtask: "pick the cup from the counter and place it in the sink".into(),
            ..Default::default()
        };
        obs.proprio.ee_in_base = [0.4, 0.0, 1.0];
        obs.entities = vec![
            ent(EntityKind::Object, "apple", [0.5, 0.2, 0.9]),
            ent(EntityKind::FixturePart, "sink", [1.2, 0.5, 0.85]),
            ent(EntityKind::Object, "cup", [0.7, -0.1, 0.95]),
        ];
        let p = obs.proprio.to_vec();
        let cfg = PolicyConfig {
            proprio_dim: p.len(),
            target_slots: 2,
            ..Default::default()
        };
        let x = encode_observation(&cfg, &obs).unwrap().proprio;
        assert_eq!(x.len(), cfg.prefix_proprio_dim());
        assert_eq!(x.len(), p.len() + 4 * TARGET_SLOT_DIM);
        assert_eq!(&x[..p.len()], &p[..]);
        let slot =
            |i: usize| &x[p.len() + i * TARGET_SLOT_DIM..p.len() + (i + 1) * TARGET_SLOT_DIM];
        // objects first, the named cup before the apple; then the sink; offsets from the hand
        assert_eq!(&slot(0)[3..6], &[0.7, -0.1, 0.95]);
        assert!((slot(0)[0] - 0.3).abs() < 1e-6 && (slot(0)[2] + 0.05).abs() < 1e-6);
        assert_eq!(&slot(1)[3..6], &[0.5, 0.2, 0.9]);
        assert!(
            slot(0)[6] > slot(1)[6] + 0.1,
            "relevance {} vs {}",
            slot(0)[6],
            slot(1)[6]
        );
        assert_eq!(&slot(2)[3..6], &[1.2, 0.5, 0.85]);
        // one fixture part for two slots: the second is zeros
        assert!(slot(3).iter().all(|&v| v == 0.0));
        // a non-finite entity is refused even when it is not among the kept tokens
        obs.entities[0].p_in_base[0] = f32::NAN;
        assert!(encode_observation(&cfg, &obs).is_err());
    }

    #[test]
    fn the_mobility_anchor_is_a_stance_facing_the_fixture_that_holds_the_named_target() {
        let at = |kind, category: &str, p: [f32; 2], yaw: f32, half: [f32; 2]| Entity {
            p_in_base: [p[0], p[1], 0.9],
            yaw_in_base: yaw,
            half_size: [half[0], half[1], 0.02],
            ..ent(kind, category)
        };
        use std::f32::consts::{FRAC_PI_2, PI};
        let mut obs = Observation {
            entities: vec![
                at(
                    EntityKind::FixturePart,
                    "counter",
                    [2.0, 0.0],
                    PI,
                    [0.3, 0.5],
                ),
                at(EntityKind::Object, "cup", [2.1, 0.2], 0.4, [0.04, 0.04]),
                at(EntityKind::Object, "plate", [-1.0, 0.0], 0.0, [0.1, 0.1]),
                at(
                    EntityKind::FixturePart,
                    "sink",
                    [1.5, -1.0],
                    FRAC_PI_2,
                    [0.2, 0.3],
                ),
            ],
            instruction: "pick the cup from the counter and place it in the sink".into(),
            subtask: "pick the cup from the counter and place it in the sink".into(),
            ..Default::default()
        };
        let off = PolicyConfig {
            text_dim: 256,
            ..Default::default()
        };
        assert_eq!(mobility_anchor(&off, &obs), None);
        let cfg = PolicyConfig {
            mobility_anchor_m: 0.6,
            ..off
        };
        let close = |a: Anchor, b: Anchor| a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5);
        // the named cup, on a counter whose front faces the base: stand 0.6 m before it
        let a = mobility_anchor(&cfg, &obs).unwrap();
        assert!(close(a, [1.5, 0.2, 0.0]), "{a:?}");
        // a counter turned by a quarter: the stance turns with it
        obs.entities[0] = at(
            EntityKind::FixturePart,
            "counter",
            [0.0, 2.0],
            -FRAC_PI_2,
            [0.3, 0.5],
        );
        obs.entities[1].p_in_base = [0.1, 2.1, 0.9];
        let a = mobility_anchor(&cfg, &obs).unwrap();
        assert!(close(a, [0.1, 1.5, FRAC_PI_2]), "{a:?}");
        // off every footprint: no anchor
        obs.entities[1].p_in_base = [0.9, 2.1, 0.9];
        assert_eq!(mobility_anchor(&cfg, &obs), Some([0.0; 3]));
        // no anchor while the gripper holds an object
        obs.entities[1].p_in_base = [0.1, 2.1, 0.9];
        obs.entities[1].in_gripper = true;
        assert_eq!(mobility_anchor(&cfg, &obs), Some([0.0; 3]));
        // with mobility_anchor_place: the destination the place clause names, the sink,
        // whose front faces -y, even though the whole sentence names the counter more
        let place = PolicyConfig {
            mobility_anchor_place: true,
            ..cfg.clone()
        };
        let a = mobility_anchor(&place, &obs).unwrap();
        assert!(close(a, [1.5, -0.4, -FRAC_PI_2]), "{a:?}");
        obs.subtask = "pick the cup from the sink and place it on the counter".into();
        let a = mobility_anchor(&place, &obs).unwrap();
        assert!(close(a, [0.0, 1.4, FRAC_PI_2]), "{a:?}");
        // one of two counters: the clause does not say which, no anchor
        let mut two = obs.clone();
        two.entities.push(at(
            EntityKind::FixturePart,
            "counter",
            [-1.5, 2.0],
            -FRAC_PI_2,
            [0.3, 0.5],
        ));
        assert_eq!(mobility_anchor(&place, &two), Some([0.0; 3]));
        // holding, with no place clause: no anchor
        obs.subtask = "open the microwave door".into();
        assert_eq!(mobility_anchor(&place, &obs), Some([0.0; 3]));
        assert_eq!(
            place_clause("pick the cup from the counter and place it in the sink"),
            Some("in the sink")
        );
        assert_eq!(place_clause("go to the sink"), None);
        assert_eq!(place_clause("place it "), None);
        let err = PolicyConfig {
            proprio_dim: 20,
            mobility_anchor_place: true,
            ..Default::default()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("mobility_anchor_place") && err.contains("mobility_anchor_m"),
            "{err}"
        );
        // a named fixture part holds itself: the sink, whose front faces -y
        obs.entities[1].in_gripper = false;
        obs.subtask = "go to the sink".into();
        let a = mobility_anchor(&cfg, &obs).unwrap();
        assert!(close(a, [1.5, -0.4, -FRAC_PI_2]), "{a:?}");
        // nothing the subtask names is visible: no anchor
        obs.subtask = "press the microwave button".into();
        assert_eq!(mobility_anchor(&cfg, &obs), Some([0.0; 3]));
        // the anchor needs the base's running sums in the chunk frame, and a sane distance
        let with = |cumulative: Vec<usize>, m: f32| PolicyConfig {
            proprio_dim: 20,
            cumulative_channels: cumulative,
            mobility_anchor_m: m,
            mobility_frame: MobilityFrame::Chunk,
            ..Default::default()
        };
        assert!(with(vec![0, 1, 2], 0.85).validate().is_ok());
        let base_frame = PolicyConfig {
            mobility_frame: MobilityFrame::Base,
            ..with(vec![0, 1, 2], 0.85)
        };
        for bad in [
            base_frame,
            with(vec![0, 1], 0.85),
            with(vec![], 0.85),
            with(vec![0, 2], 0.85),
            with(vec![0, 1], -1.0),
            with(vec![0, 1], 3.0),
            with(vec![0, 1], f32::NAN),
        ] {
            let err = bad.validate().unwrap_err().to_string();
            assert!(err.contains("mobility_anchor_m"), "{err}");
        }
    }

    #[test]
    fn the_hand_anchor_is_the_named_object_and_the_hand_once_the_base_stands_within_reach() {
        let obj = |category: &str, p: [f32; 3]| Entity {
            p_in_base: p,
            ..ent(EntityKind::Object, category)
        };
        let mut obs = Observation {
            entities: vec![
                obj("plate", [0.5, -0.2, 0.9]),
                obj("cup", [0.65, 0.1, 0.95]),
                Entity {
                    p_in_base: [0.7, 0.0, 0.85],
                    ..ent(EntityKind::FixturePart, "counter")
                },
            ],
            subtask: "pick the cup from the counter and place it in the sink".into(),
            ..Default::default()
        };
        obs.proprio.ee_in_base = [0.3, 0.0, 1.1];
        let off = PolicyConfig {
            text_dim: 256,
            ..Default::default()
        };
        assert_eq!(hand_anchor(&off, &obs), None);
        assert_eq!(chunk_anchor(&off, &obs), ChunkAnchor::default());
        let cfg = PolicyConfig {
            hand_anchor_reach_m: 0.9,
            ..off
        };
        // the named cup, not the nearer plate, and the hand
        let t = hand_anchor(&cfg, &obs).unwrap();
        assert_eq!(
            t,
            HandTarget {
                object: [0.65, 0.1, 0.95],
                hand: [0.3, 0.0, 1.1]
            }
        );
        assert_eq!(chunk_anchor(&cfg, &obs).hand, Some(t));
        assert_eq!(chunk_anchor(&cfg, &obs).base, None);
        // the cup beyond the reach from the base centre (the base still has to drive): none
        obs.entities[1].p_in_base = [0.8, 0.5, 0.95];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        // within reach but beside or behind the base (it has to turn first): none
        obs.entities[1].p_in_base = [0.3, 0.6, 0.95];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.entities[1].p_in_base = [-0.5, 0.1, 0.95];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.entities[1].p_in_base = [0.65, 0.1, 0.95];
        // while the base still drives: none
        obs.proprio.base_vel = [0.3, 0.0, 0.0];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.proprio.base_vel = [0.05, -0.05, 0.8];
        assert_eq!(hand_anchor(&cfg, &obs), Some(t));
        // while anything is held: none
        obs.entities[1].in_gripper = true;
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.entities[1].in_gripper = false;
        // a prompt that names no visible object: none
        obs.subtask = "open the drawer".into();
        assert_eq!(hand_anchor(&cfg, &obs), None);
        // the reach needs per-tick end-effector steps and a sane distance
        let with = |cumulative: Vec<usize>, r: f32| PolicyConfig {
            proprio_dim: 20,
            cumulative_channels: cumulative,
            hand_anchor_reach_m: r,
            ..Default::default()
        };
        assert!(with(vec![0, 1, 2], 0.9).validate().is_ok());
        for bad in [
            with(vec![0, 1, 2, 3], 0.9),
            with(vec![5], 0.9),
            with(vec![], -0.1),
            with(vec![], 2.5),
            with(vec![], f32::NAN),
        ] {
            let err = bad.validate().unwrap_err().to_string();
            assert!(err.contains("hand_anchor_reach_m"), "{err}");
        }
    }
    #[test]
    fn a_subtask_without_an_object_anchors_the_hand_on_a_listed_part_the_prompt_names() {
        let part = |category: &str, p: [f32; 3]| Entity {
            p_in_base: p,
            ..ent(EntityKind::FixturePart, category)
        };
        let mut obs = Observation {
            entities: vec![
                Entity {
                    p_in_base: [0.6, 0.0, 1.5],
                    half_size: [0.3, 0.2, 0.2],
                    ..ent(EntityKind::FixturePart, "cabinet")
                },
                part("drawer handle", [0.5, 0.05, 0.7]),
                part("cabinet door handle", [0.62, -0.18, 1.48]),
                part("stove knob", [0.55, 0.3, 0.9]),
                Entity {
                    p_in_base: [0.5, 0.3, 0.9],
                    ..ent(EntityKind::Object, "cup")
                },
            ],
            subtask: "open the cabinet door".into(),
            ..Default::default()
        };
        obs.proprio.ee_in_base = [0.36, 0.0, 1.02];
        let objects_only = PolicyConfig {
            text_dim: 256,
            proprio_dim: 20,
            hand_anchor_reach_m: 0.9,
            ..Default::default()
        };
        assert_eq!(hand_anchor(&objects_only, &obs), None);
        let cfg = PolicyConfig {
            hand_anchor_parts: vec!["cabinet door handle".into(), "drawer handle".into()],
            ..objects_only.clone()
        };
        // the handle of the door the prompt names, not the drawer's nearer one
        let door = HandTarget {
            object: [0.62, -0.18, 1.48],
            hand: [0.36, 0.0, 1.02],
        };
        assert_eq!(hand_anchor(&cfg, &obs), Some(door));
        assert_eq!(chunk_anchor(&cfg, &obs).hand, Some(door));
        // a category off the list is never a target, however relevant
        obs.subtask = "turn on the stove knob".into();
        assert_eq!(hand_anchor(&cfg, &obs), None);
        // a relevant object comes first
        obs.subtask = "pick the cup from the counter and place it in the cabinet".into();
        assert_eq!(
            hand_anchor(&cfg, &obs).map(|t| t.object),
            Some([0.5, 0.3, 0.9])
        );
        // the same gates: beyond reach, off the heading, while driving or holding
        obs.subtask = "open the cabinet door".into();
        obs.entities[2].p_in_base = [0.2, 0.8, 1.48];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.entities[2].p_in_base = [0.62, -0.18, 1.48];
        obs.proprio.base_vel = [0.3, 0.0, 0.0];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.proprio.base_vel = [0.0; 3];
        obs.entities[4].in_gripper = true;
        assert_eq!(hand_anchor(&cfg, &obs), None);
        // the list needs the reach and names without blanks
        assert!(cfg.validate().is_ok());
        for bad in [
            PolicyConfig {
                hand_anchor_reach_m: 0.0,
                ..cfg.clone()
            },
            PolicyConfig {
                hand_anchor_parts: vec![" stove knob".into()],
                ..cfg.clone()
            },
            PolicyConfig {
                hand_anchor_parts: vec![String::new()],
                ..cfg.clone()
            },
        ] {
            let err = bad.validate().unwrap_err().to_string();
            assert!(err.contains("hand_anchor_parts"), "{err}");
        }
        // the feedback path needs the reach too
        let feedback = PolicyConfig {
            hand_anchor_feedback: true,
            ..cfg.clone()
        };
        assert!(feedback.validate().is_ok());
        let err = PolicyConfig {
            hand_anchor_reach_m: 0.0,
            hand_anchor_parts: Vec::new(),
            ..feedback
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(err.contains("hand_anchor_feedback"), "{err}");
        // and so does the waiting path
        let err = PolicyConfig {
            hand_anchor_wait_drive: true,
            hand_anchor_reach_m: 0.0,
            hand_anchor_parts: Vec::new(),
            ..cfg.clone()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(err.contains("hand_anchor_wait_drive"), "{err}");
        // the torso-carried path needs the reach, and the torso channel per tick
        let torso = PolicyConfig {
            hand_anchor_torso: true,
            ..cfg.clone()
        };
        assert!(torso.validate().is_ok());
        for bad in [
            PolicyConfig {
                hand_anchor_reach_m: 0.0,
                hand_anchor_parts: Vec::new(),
                ..torso.clone()
            },
            PolicyConfig {
                cumulative_channels: vec![0, 1, 2, 9],
                ..torso.clone()
            },
        ] {
            let err = bad.validate().unwrap_err().to_string();
            assert!(err.contains("hand_anchor_torso"), "{err}");
        }
    }

    #[test]
    fn while_holding_the_place_anchor_is_the_release_point_in_the_named_region_at_hand() {
        let region = |category: &str, p: [f32; 3], half: [f32; 3], yaw: f32| Entity {
            p_in_base: p,
            half_size: half,
            yaw_in_base: yaw,
            ..ent(EntityKind::FixturePart, category)
        };
        let cup = Entity {
            p_in_base: [0.45, 0.05, 1.0],
            half_size: [0.04, 0.04, 0.05],
            in_gripper: true,
            ..ent(EntityKind::Object, "cup")
        };
        let mut obs = Observation {
            entities: vec![
                cup.clone(),
                // the counter the cup came from, and the sink it goes to (floor at z 0.75)
                region("counter", [0.6, 0.0, 0.95], [0.3, 0.6, 0.05], 0.0),
                region("sink", [0.7, -0.3, 0.85], [0.2, 0.15, 0.1], 0.0),
                // a drawer's interior, whose category is not listed
                region("drawer", [0.5, 0.0, 0.6], [0.2, 0.3, 0.08], 0.0),
            ],
            subtask: "pick the cup from the counter and place it in the sink".into(),
            ..Default::default()
        };
        obs.proprio.ee_in_base = [0.45, 0.05, 1.08];
        let reach = PolicyConfig {
            text_dim: 256,
            proprio_dim: 64,
            hand_anchor_reach_m: 0.9,
            ..Default::default()
        };
        // without the option: no anchor while holding
        assert_eq!(hand_anchor(&reach, &obs), None);
        let cfg = PolicyConfig {
            hand_anchor_place: vec!["sink".into(), "counter".into()],
            ..reach
        };
        cfg.validate().unwrap();
        let t = hand_anchor(&cfg, &obs).unwrap();
        assert_eq!(t.hand, [0.45, 0.05, 1.08]);
        // the sink's footprint point nearest the base centre, inset by 0.04 + 0.03: x clamps
        // to 0.7 - 0.13, y to -0.3 + 0.08; up, the floor 0.75 + 0.05 + 0.012 + the hand's 0.08
        let want = [0.57, -0.22, 0.75 + 0.05 + PLACE_DROP_M + 0.08];
        for i in 0..3 {
            assert!(
                (t.object[i] - want[i]).abs() < 1e-5,
                "{:?} {want:?}",
                t.object
            );
        }
        // a turned region: the point is inset in the region's own frame
        obs.entities[2].yaw_in_base = std::f32::consts::FRAC_PI_2;
        let turned = hand_anchor(&cfg, &obs).unwrap().object;
        // local frame: x along base y, y along -base x; clamps to +-0.13 along base y and
        // +-0.08 along base x
        assert!(
            (turned[0] - 0.62).abs() < 1e-5 && (turned[1] + 0.17).abs() < 1e-5,
            "{turned:?}"
        );
        obs.entities[2].yaw_in_base = 0.0;
        // a region narrower than the inset: its centre line
        obs.entities[2].half_size = [0.05, 0.15, 0.1];
        let narrow = hand_anchor(&cfg, &obs).unwrap().object;
        assert!((narrow[0] - 0.7).abs() < 1e-5, "{narrow:?}");
        obs.entities[2].half_size = [0.2, 0.15, 0.1];
        // the same gates as the reach: a destination beyond it, a driving base
        obs.entities[2].p_in_base = [1.2, -0.3, 0.85];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.entities[2].p_in_base = [0.7, -0.3, 0.85];
        obs.proprio.base_vel = [0.3, 0.0, 0.0];
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.proprio.base_vel = [0.0; 3];
        // no place clause, or no region it names in view: none
        obs.subtask = "pick the cup from the counter".into();
        assert_eq!(hand_anchor(&cfg, &obs), None);
        obs.subtask = "pick the cup from the counter and place it in the microwave".into();
        assert_eq!(hand_anchor(&cfg, &obs), None);
        // a destination whose category is not listed: none
        obs.subtask = "pick the cup from the counter and place it in the drawer".into();
        assert_eq!(hand_anchor(&cfg, &obs), None);
        // not holding: the pick's reach for the cup, as without the option
        obs.subtask = "pick the cup from the counter and place it in the sink".into();
        obs.entities[0].in_gripper = false;
        assert_eq!(hand_anchor(&cfg, &obs).unwrap().object, cup.p_in_base);
        // the list needs the reach, and names without blanks around them
        for bad in [
            PolicyConfig {
                hand_anchor_reach_m: 0.0,
                ..cfg.clone()
            },
            PolicyConfig {
                hand_anchor_place: vec!["sink ".into()],
                ..cfg.clone()
            },
            PolicyConfig {
                hand_anchor_place: vec![String::new()],
                ..cfg
            },
        ] {
            let err = bad.validate().unwrap_err().to_string();
            assert!(err.contains("hand_anchor_place"), "{err}");
        }
    }

    #[test]
    fn host_frame_features_give_the_pose_on_the_nearest_fixture() {
        // a counter 1 m ahead facing the robot (its x points back at the base), a cabinet
        // above it, a cup on the counter, an open cabinet door's handle 0.3 m in front of the
        // cabinet swung by +1.2 rad, and a cup far from everything
        let region = |cat: &str, p: [f32; 3], half: [f32; 3]| Entity {
            kind: EntityKind::FixturePart,
            category: cat.into(),
            p_in_base: p,
            yaw_in_base: std::f32::consts::PI,
            half_size: half,
            ..ent(EntityKind::FixturePart, cat)
        };
        let counter = region("counter", [1.0, 0.0, 0.9], [0.3, 0.6, 0.02]);
        let cabinet = region("cabinet", [1.1, 0.0, 1.5], [0.2, 0.4, 0.2]);
        let cup = Entity {
            p_in_base: [0.9, 0.2, 0.95],
            yaw_in_base: 0.5,
            ..ent(EntityKind::Object, "cup")
        };
        let handle = Entity {
            p_in_base: [0.6, -0.3, 1.5],
            yaw_in_base: std::f32::consts::PI + 1.2,
            ..ent(EntityKind::FixturePart, "cabinet door handle")
        };
        let far = Entity {
            p_in_base: [-2.0, 3.0, 0.9],
            ..ent(EntityKind::Object, "cup")
        };
        let obs = hand_at_040_010_090(vec![counter, cabinet, cup, handle, far]);
        assert_eq!(host_of(&obs, 2), Some(0), "the cup stands on the counter");
        assert_eq!(host_of(&obs, 3), Some(1), "the handle is the cabinet's");
        assert_eq!(
            host_of(&obs, 4),
            None,
            "nothing within reach of the far cup"
        );
        assert_eq!(
            host_of(&obs, 1),
            Some(0),
            "the cabinet sits over the counter"
        );
        // a handle 0.75 m out in front of its cabinet and nearer the counter's box is still
        // the cabinet's; a cup there would be the counter's
        let mut out_front = obs.clone();
        out_front.entities[3].p_in_base = [0.2, -0.3, 1.2];
        out_front.entities[4].p_in_base = [0.2, -0.3, 1.2];
        assert_eq!(host_of(&out_front, 3), Some(1));
        assert_eq!(host_of(&out_front, 4), Some(0));
        let base = PolicyConfig {
            proprio_dim: obs.proprio.to_vec().len(),
            near_field_scales_m: vec![0.1],
            ..Default::default()
        };
        let cfg = PolicyConfig {
            host_frame: true,
            ..base.clone()
        };
        let (d0, d) = (entity_dim(&base), entity_dim(&cfg));
        assert_eq!(d, d0 + crate::config::HOST_FRAME_DIM);
        let (x0, x) = (
            encode_observation(&base, &obs).unwrap(),
            encode_observation(&cfg, &obs).unwrap(),
        );
        let row = |i: usize| &x.entities[i * d + d0..(i + 1) * d];
        for i in 0..5 {
            assert_eq!(
                x.entities[i * d..i * d + d0],
                x0.entities[i * d0..(i + 1) * d0]
            );
        }
        // the cup: 0.1 m toward the base (the counter's +x), 0.2 m to the base's left (the
        // counter's −y), 5 cm above its centre; heading 0.5 − π
        let want = [
            1.0,
            0.1,
            -0.2,
            0.05,
            (0.5 - std::f32::consts::PI).sin(),
            (0.5f32 - std::f32::consts::PI).cos(),
        ];
        for (k, (&g, &w)) in row(2).iter().zip(&want).enumerate() {
            assert!((g - w).abs() < 1e-5, "cup {k}: {g} vs {w}");
        }
        // the handle: swung by +1.2 rad relative to its cabinet (the other hinge side gives −)
        assert!((row(3)[4] - 1.2f32.sin()).abs() < 1e-5 && (row(3)[5] - 1.2f32.cos()).abs() < 1e-5);
        assert!((row(3)[1] - 0.5).abs() < 1e-5 && (row(3)[2] - 0.3).abs() < 1e-5);
        assert_eq!(row(4), &[0.0; crate::config::HOST_FRAME_DIM]);
        // old configurations deserialise with the features off, and off stays unserialised
        let json = serde_json::to_string(&base).unwrap();
        assert!(!json.contains("host_frame"));
        let back: PolicyConfig = serde_json::from_str(&json).unwrap();
        assert!(!back.host_frame);
    }

    #[test]
    fn entity_dropout_drops_only_unnamed_tokens_at_its_rate_and_reads_the_relevance_columns() {
        use rand::SeedableRng;
        let mut obs = hand_at_040_010_090(vec![
            ent(EntityKind::Object, "cup"),
            ent(EntityKind::FixturePart, "counter"),
            ent(EntityKind::FixturePart, "sink"),
            ent(EntityKind::Object, "plate"),
            ent(EntityKind::FixturePart, "stove knob"),
            ent(EntityKind::FixturePart, "microwave button"),
        ]);
        obs.instruction = "pick the cup from the counter and place it in the sink".into();
        obs.subtask = obs.instruction.clone();
        let (cfg, x, ed) = encoded_with_wide_text(&obs);
        // the relevance read from a row is the cosine of its category with the language input
        let (iv, sv) = (
            text::embed_cached(&obs.instruction, cfg.text_dim),
            text::embed_cached(&obs.subtask, cfg.text_dim),
        );
        let rel: Vec<f32> = x.entities.chunks_exact(ed).map(entity_relevance).collect();
        for (e, &r) in obs.entities.iter().zip(&rel) {
            let c = text::embed_cached(&e.category, cfg.text_dim);
            assert_eq!(
                r,
                text::dot(&c, &iv).max(text::dot(&c, &sv)),
                "{}",
                e.category
            );
        }
        let keep = crate::config::ENTITY_DROPOUT_KEEP_RELEVANCE;
        let named: Vec<bool> = rel.iter().map(|&r| r >= keep).collect();
        assert_eq!(
            named,
            [true, true, true, false, false, false],
            "the object, its source and destination are named, the rest not: {rel:?}"
        );
        // over many draws: named tokens always stay, the others go at the rate asked for
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut dropped, draws) = ([0usize; 6], 2000);
        for _ in 0..draws {
            let mut y = x.clone();
            let n = y.drop_entities(&cfg, 0.3, keep, &mut rng);
            assert_eq!(y.n_entities, 6 - n);
            assert_eq!(y.entities.len(), y.n_entities * ed);
            let rows: Vec<&[f32]> = y.entities.chunks_exact(ed).collect();
            for (i, r) in x.entities.chunks_exact(ed).enumerate() {
                // rows are distinct (their categories differ), so presence identifies them
                if !rows.contains(&r) {
                    dropped[i] += 1;
                }
            }
            // the kept rows keep their order
            let order: Vec<usize> = rows
                .iter()
                .map(|r| x.entities.chunks_exact(ed).position(|q| q == *r).unwrap())
                .collect();
            assert!(order.windows(2).all(|w| w[0] < w[1]), "{order:?}");
        }
        for i in 0..6 {
            let rate = dropped[i] as f64 / draws as f64;
            if named[i] {
                assert_eq!(dropped[i], 0, "{}", obs.entities[i].category);
            } else {
                assert!(
                    (rate - 0.3).abs() < 0.05,
                    "{}: {rate}",
                    obs.entities[i].category
                );
            }
        }
        // text and proprio are untouched; a threshold above every relevance with p close to
        // 1 leaves no token, one below every relevance leaves every token
        let mut y = x.clone();
        y.drop_entities(&cfg, 0.3, keep, &mut rng);
        assert_eq!((&y.text, &y.proprio), (&x.text, &x.proprio));
        let mut none = x.clone();
        assert_eq!(none.drop_entities(&cfg, 0.999_999, 2.0, &mut rng), 6);
        let mut all = x.clone();
        assert_eq!(all.drop_entities(&cfg, 0.999_999, -2.0, &mut rng), 0);
        assert_eq!(all, x);
    }
}
