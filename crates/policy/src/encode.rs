//! Observation → network inputs: the hashed text of instruction and subtask prompt, the
//! proprio vector, and one feature row per visible entity (capped, deterministic order).
//! No learned weights here; the linear token embeddings live in `model`.

use checkvla_obs::{EntityKind, Observation, Seen};

use crate::config::PolicyConfig;
use crate::text;
use crate::PolicyError;

/// Per-entity scalar features before the category embedding: kind (2, one-hot), camera
/// (head, wrist flags: 2), position in base (3), yaw as sin, cos (2), half-size (3),
/// articulation state (1), in_gripper (1).
pub const ENTITY_SCALAR_DIM: usize = 14;

/// What the prefix encoder reads from one observation.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsInputs {
    /// [embed(instruction); embed(subtask)], `(2 * text_dim)`.
    pub text: Vec<f32>,
    /// `Proprio::to_vec`, `(proprio_dim)`.
    pub proprio: Vec<f32>,
    /// One row per kept entity, `(n_entities, entity_dim)` row-major (= column-major
    /// `(entity_dim, n_entities)`, one token column per entity).
    pub entities: Vec<f32>,
    pub n_entities: usize,
}

/// Width of one entity row.
pub fn entity_dim(cfg: &PolicyConfig) -> usize {
    ENTITY_SCALAR_DIM + cfg.category_dim
}

/// Encodes `obs`; errors on a proprio of the wrong length or non-finite values.
pub fn encode_observation(cfg: &PolicyConfig, obs: &Observation) -> Result<ObsInputs, PolicyError> {
    let mut text_v = text::embed(&obs.instruction, cfg.text_dim);
    text_v.extend(text::embed(&obs.subtask, cfg.text_dim));
    let proprio = obs.proprio.to_vec();
    if proprio.len() != cfg.proprio_dim {
        return Err(PolicyError::ProprioDim {
            expected: cfg.proprio_dim,
            got: proprio.len(),
        });
    }
    if proprio.iter().any(|x| !x.is_finite()) {
        return Err(PolicyError::NonFinite { what: "proprio" });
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
        entities.extend(text::embed(&e.category, cfg.category_dim));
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
