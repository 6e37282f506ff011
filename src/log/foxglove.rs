//! The Foxglove well-known schemas we write (JSON encoding) and the conversion from our records.
//!
//! The schema texts in `schemas/foxglove.*.json` are copied verbatim from
//! github.com/foxglove/foxglove-sdk (`schemas/jsonschema/`, commit ca8a1ce, MIT licence,
//! Foxglove Technologies Inc). Only the fields we fill are modelled here.

use super::records::{FrameTransform, GeomKind, GeomPrimitive, TICK_NS};
use serde::Serialize;

pub const FRAME_TRANSFORM_SCHEMA_NAME: &str = "foxglove.FrameTransform";
pub const FRAME_TRANSFORM_SCHEMA: &str = include_str!("schemas/foxglove.FrameTransform.json");
pub const SCENE_UPDATE_SCHEMA_NAME: &str = "foxglove.SceneUpdate";
pub const SCENE_UPDATE_SCHEMA: &str = include_str!("schemas/foxglove.SceneUpdate.json");

#[derive(Serialize, Clone, Copy)]
pub struct Time {
    pub sec: u64,
    pub nsec: u32,
}

impl Time {
    pub fn of_tick(tick: u64) -> Self {
        let ns = tick * TICK_NS;
        Time {
            sec: ns / 1_000_000_000,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

#[derive(Serialize, Clone, Copy)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl From<[f64; 3]> for Vector3 {
    fn from(v: [f64; 3]) -> Self {
        Vector3 {
            x: v[0],
            y: v[1],
            z: v[2],
        }
    }
}

#[derive(Serialize, Clone, Copy)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Quaternion {
    pub fn from_wxyz(q: [f64; 4]) -> Self {
        Quaternion {
            x: q[1],
            y: q[2],
            z: q[3],
            w: q[0],
        }
    }
}

#[derive(Serialize, Clone, Copy)]
pub struct Color {
    pub r: f32,
    pub g: f32,
    pub b: f32,
    pub a: f32,
}

#[derive(Serialize)]
pub struct FoxFrameTransform<'a> {
    pub timestamp: Time,
    pub parent_frame_id: &'a str,
    pub child_frame_id: &'a str,
    pub translation: Vector3,
    pub rotation: Quaternion,
}

pub fn frame_transform(tick: u64, tf: &FrameTransform) -> FoxFrameTransform<'_> {
    FoxFrameTransform {
        timestamp: Time::of_tick(tick),
        parent_frame_id: &tf.parent,
        child_frame_id: &tf.child,
        translation: tf.parent_from_child.p_in_parent.into(),
        rotation: Quaternion::from_wxyz(tf.parent_from_child.quat_wxyz),
    }
}

#[derive(Serialize, Clone, Copy)]
pub struct FoxPose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

#[derive(Serialize)]
pub struct CubePrimitive {
    pub pose: FoxPose,
    pub size: Vector3,
    pub color: Color,
}

#[derive(Serialize)]
pub struct SpherePrimitive {
    pub pose: FoxPose,
    pub size: Vector3,
    pub color: Color,
}

#[derive(Serialize)]
pub struct CylinderPrimitive {
    pub pose: FoxPose,
    pub size: Vector3,
    pub bottom_scale: f64,
    pub top_scale: f64,
    pub color: Color,
}

#[derive(Serialize)]
pub struct Duration {
    pub sec: i64,
    pub nsec: u32,
}

#[derive(Serialize)]
pub struct KeyValuePair {
    pub key: String,
    pub value: String,
}

#[derive(Serialize)]
pub struct SceneEntity {
    pub timestamp: Time,
    pub frame_id: String,
    pub id: String,
    pub lifetime: Duration,
    pub frame_locked: bool,
    pub metadata: Vec<KeyValuePair>,
    pub arrows: Vec<()>,
    pub cubes: Vec<CubePrimitive>,
    pub spheres: Vec<SpherePrimitive>,
    pub cylinders: Vec<CylinderPrimitive>,
    pub lines: Vec<()>,
    pub triangles: Vec<()>,
    pub texts: Vec<()>,
    pub models: Vec<()>,
}

#[derive(Serialize)]
pub struct SceneUpdate {
    pub deletions: Vec<()>,
    pub entities: Vec<SceneEntity>,
}

/// Rotate `v` by the unit quaternion `q` (`[w, x, y, z]`).
fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [w, x, y, z] = q;
    // t = 2 (q_vec × v); v' = v + w t + q_vec × t
    let t = [
        2.0 * (y * v[2] - z * v[1]),
        2.0 * (z * v[0] - x * v[2]),
        2.0 * (x * v[1] - y * v[0]),
    ];
    [
        v[0] + w * t[0] + (y * t[2] - z * t[1]),
        v[1] + w * t[1] + (z * t[0] - x * t[2]),
        v[2] + w * t[2] + (x * t[1] - y * t[0]),
    ]
}

/// Group geoms into entities by (entity, frame), in order of first appearance.
pub fn scene_update(tick: u64, geoms: &[GeomPrimitive]) -> SceneUpdate {
    let timestamp = Time::of_tick(tick);
    let mut entities: Vec<SceneEntity> = Vec::new();
    let mut keys: Vec<(&str, &str)> = Vec::new();
    for g in geoms {
        let key = (g.entity.as_str(), g.frame.as_str());
        let idx = match keys.iter().position(|k| *k == key) {
            Some(i) => i,
            None => {
                let clash = keys.iter().any(|k| k.0 == key.0);
                keys.push(key);
                entities.push(SceneEntity {
                    timestamp,
                    frame_id: g.frame.clone(),
                    id: if clash {
                        format!("{}@{}", g.entity, g.frame)
                    } else {
                        g.entity.clone()
                    },
                    lifetime: Duration { sec: 0, nsec: 0 },
                    frame_locked: true,
                    metadata: Vec::new(),
                    arrows: Vec::new(),
                    cubes: Vec::new(),
                    spheres: Vec::new(),
                    cylinders: Vec::new(),
                    lines: Vec::new(),
                    triangles: Vec::new(),
                    texts: Vec::new(),
                    models: Vec::new(),
                });
                keys.len() - 1
            }
        };
        let e = &mut entities[idx];
        let pose = FoxPose {
            position: g.pos.into(),
            orientation: Quaternion::from_wxyz(g.quat_wxyz),
        };
        let color = Color {
            r: g.rgba[0],
            g: g.rgba[1],
            b: g.rgba[2],
            a: g.rgba[3],
        };
        let [s0, s1, s2] = g.size;
        match g.kind {
            GeomKind::Box => e.cubes.push(CubePrimitive {
                pose,
                size: [2.0 * s0, 2.0 * s1, 2.0 * s2].into(),
                color,
            }),
            GeomKind::Sphere => e.spheres.push(SpherePrimitive {
                pose,
                size: [2.0 * s0; 3].into(),
                color,
            }),
            GeomKind::Cylinder => e.cylinders.push(CylinderPrimitive {
                pose,
                size: [2.0 * s0, 2.0 * s0, 2.0 * s1].into(),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color,
            }),
            GeomKind::Capsule => {
                e.cylinders.push(CylinderPrimitive {
                    pose,
                    size: [2.0 * s0, 2.0 * s0, 2.0 * s1].into(),
                    bottom_scale: 1.0,
                    top_scale: 1.0,
                    color,
                });
                for sign in [-1.0, 1.0] {
                    let off = rotate(g.quat_wxyz, [0.0, 0.0, sign * s1]);
                    e.spheres.push(SpherePrimitive {
                        pose: FoxPose {
                            position: [g.pos[0] + off[0], g.pos[1] + off[1], g.pos[2] + off[2]]
                                .into(),
                            orientation: pose.orientation,
                        },
                        size: [2.0 * s0; 3].into(),
                        color,
                    });
                }
            }
        }
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotating_z_by_a_quarter_turn_about_x_gives_minus_y() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let v = rotate([h, h, 0.0, 0.0], [0.0, 0.0, 1.0]);
        assert!((v[0]).abs() < 1e-12 && (v[1] + 1.0).abs() < 1e-12 && v[2].abs() < 1e-12);
    }
}
