//! A compiled kitchen: the spec, the MuJoCo model and every id the environment needs, resolved
//! once by name so the per-tick code indexes arrays directly. Shared read-only across episodes.

use std::sync::Arc;

use anyhow::{Context, Result};

use super::layout::{ArticulationKind, KitchenSpec};
use super::robot;
use crate::mujoco::{ActuatorId, BodyId, GeomId, JointId, Model, SiteId};

/// qpos / qvel addresses of a 1-dof joint.
#[derive(Clone, Copy, Debug)]
pub struct Dof {
    pub joint: JointId,
    pub qadr: usize,
    pub dadr: usize,
    pub range: Option<(f64, f64)>,
}

#[derive(Clone, Debug)]
pub struct ObjectIds {
    pub name: String,
    pub category: String,
    pub body: BodyId,
    pub geom: GeomId,
    /// qpos address of the free joint (position xyz then quaternion wxyz)
    pub qadr: usize,
    /// qvel address of the free joint (linear then angular)
    pub dadr: usize,
    pub half_size: [f64; 3],
}

/// MuJoCo's mjtGeom value of a box.
const MJ_GEOM_BOX: i32 = 6;

#[derive(Clone, Debug)]
pub struct ArticulationIds {
    pub name: String,
    pub kind: ArticulationKind,
    pub dof: Dof,
    pub range: (f64, f64),
    pub body: BodyId,
    pub handle_site: SiteId,
    pub handle_geom: GeomId,
    /// The largest box geom of the moving body other than the handle (a door's panel, a
    /// drawer's front), whose face the observation can probe besides the handle
    /// (`EnvConfig::articulation_panel_probes`); None when the body has no other box.
    pub panel_geom: Option<GeomId>,
}

#[derive(Clone, Debug)]
pub struct RegionIds {
    pub name: String,
    pub body: BodyId,
    pub center_in_body: [f64; 3],
    pub half_size_m: [f64; 3],
}

/// Robot joint and actuator ids, in the order the controllers use them.
#[derive(Clone, Debug)]
pub struct RobotIds {
    pub base_x: Dof,
    pub base_y: Dof,
    pub base_yaw: Dof,
    pub torso: Dof,
    /// shoulder_yaw, shoulder_pitch, elbow, wrist_pitch, wrist_roll
    pub arm: [Dof; 5],
    pub fingers: [Dof; 2],
    pub act_base: [ActuatorId; 3],
    pub act_torso: ActuatorId,
    pub act_arm: [ActuatorId; 5],
    pub act_fingers: [ActuatorId; 2],
    pub base_body: BodyId,
    pub hand_body: BodyId,
    pub wrist_body: BodyId,
    pub finger_pads: [GeomId; 2],
    pub ee_site: SiteId,
    pub head_cam: SiteId,
    pub head_cam_rear: SiteId,
    pub wrist_cam: SiteId,
    /// bodies that belong to the robot (for contact classification)
    pub bodies: Vec<BodyId>,
}

/// A kitchen ready to simulate.
pub struct KitchenWorld {
    pub spec: KitchenSpec,
    pub model: Arc<Model>,
    pub robot: RobotIds,
    pub objects: Vec<ObjectIds>,
    pub articulations: Vec<ArticulationIds>,
    pub regions: Vec<RegionIds>,
    /// physics steps per 100 ms control tick
    pub substeps: usize,
}

fn dof(model: &Model, name: &str) -> Result<Dof> {
    let j = model.joint(name)?;
    Ok(Dof {
        joint: j,
        qadr: model.jnt_qposadr(j),
        dadr: model.jnt_dofadr(j),
        range: model.jnt_range(j),
    })
}

impl KitchenWorld {
    /// Generate kitchen `seed`, compile it and resolve ids.
    pub fn build(seed: u64) -> Result<KitchenWorld> {
        let (spec, xml) = super::generate(seed);
        let model = Model::from_xml_str(&format!("kitchen-{seed}"), &xml)
            .with_context(|| format!("compiling the MJCF of kitchen seed {seed}"))?;
        Self::from_parts(spec, Arc::new(model))
    }

    pub fn from_parts(spec: KitchenSpec, model: Arc<Model>) -> Result<KitchenWorld> {
        let m = model.as_ref();
        let arm_names = [
            "shoulder_yaw",
            "shoulder_pitch",
            "elbow",
            "wrist_pitch",
            "wrist_roll",
        ];
        let arm = [
            dof(m, arm_names[0])?,
            dof(m, arm_names[1])?,
            dof(m, arm_names[2])?,
            dof(m, arm_names[3])?,
            dof(m, arm_names[4])?,
        ];
        let act = |n: &str| m.actuator(n);
        let base_body = m.body(robot::BASE_BODY)?;
        let bodies: Vec<BodyId> = (0..m.nbody())
            .map(BodyId)
            .filter(|&b| {
                let mut cur = b;
                loop {
                    if cur == base_body {
                        return true;
                    }
                    if cur.0 == 0 {
                        return false;
                    }
                    cur = m.body_parent(cur);
                }
            })
            .collect();
        let robot = RobotIds {
            base_x: dof(m, "base_x")?,
            base_y: dof(m, "base_y")?,
            base_yaw: dof(m, "base_yaw")?,
            torso: dof(m, "torso_lift")?,
            arm,
            fingers: [dof(m, "finger_l")?, dof(m, "finger_r")?],
            act_base: [act("base_x_vel")?, act("base_y_vel")?, act("base_yaw_vel")?],
            act_torso: act("torso_lift")?,
            act_arm: [
                act(arm_names[0])?,
                act(arm_names[1])?,
                act(arm_names[2])?,
                act(arm_names[3])?,
                act(arm_names[4])?,
            ],
            act_fingers: [act("finger_l")?, act("finger_r")?],
            base_body,
            hand_body: m.body(robot::HAND_BODY)?,
            wrist_body: m.body("wrist")?,
            finger_pads: [m.geom(robot::FINGER_L_PAD)?, m.geom(robot::FINGER_R_PAD)?],
            ee_site: m.site(robot::EE_SITE)?,
            head_cam: m.site(robot::HEAD_CAM_SITE)?,
            head_cam_rear: m.site(robot::HEAD_CAM_REAR_SITE)?,
            wrist_cam: m.site(robot::WRIST_CAM_SITE)?,
            bodies,
        };
        let mut objects = Vec::new();
        for o in &spec.objects {
            let j = m.joint(&o.joint)?;
            let half_size = match o.shape {
                super::layout::Shape::Sphere { radius_m } => [radius_m; 3],
                super::layout::Shape::Cylinder {
                    radius_m,
                    half_height_m,
                } => [radius_m, radius_m, half_height_m],
                super::layout::Shape::Capsule {
                    radius_m,
                    half_length_m,
                } => [half_length_m + radius_m, radius_m, radius_m],
                super::layout::Shape::Box { half_size_m } => half_size_m,
            };
            objects.push(ObjectIds {
                name: o.name.clone(),
                category: o.category.as_str().to_string(),
                body: m.body(&o.name)?,
                geom: m.geom(&o.geom)?,
                qadr: m.jnt_qposadr(j),
                dadr: m.jnt_dofadr(j),
                half_size,
            });
        }
        let mut articulations = Vec::new();
        for a in spec.articulations() {
            let d = dof(m, &a.joint)?;
            let body = m.body(&a.body)?;
            let handle_geom = m.geom(&a.handle_geom)?;
            let panel_geom = (0..m.ngeom())
                .map(GeomId)
                .filter(|&g| {
                    g != handle_geom && m.geom_body(g) == body && m.geom_type(g) == MJ_GEOM_BOX
                })
                .map(|g| {
                    let h = m.geom_size(g);
                    (g, h[0] * h[1] * h[2])
                })
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(g, _)| g);
            articulations.push(ArticulationIds {
                name: a.name.clone(),
                kind: a.kind,
                dof: d,
                range: (a.range[0], a.range[1]),
                body,
                handle_site: m.site(&a.handle_site)?,
                handle_geom,
                panel_geom,
            });
        }
        let mut regions = Vec::new();
        for r in spec.regions() {
            regions.push(RegionIds {
                name: r.name.clone(),
                body: m.body(&r.body)?,
                center_in_body: r.center_in_body,
                half_size_m: r.half_size_m,
            });
        }
        let substeps = (0.1 / m.timestep_s()).round().max(1.0) as usize;
        Ok(KitchenWorld {
            spec,
            model,
            robot,
            objects,
            articulations,
            regions,
            substeps,
        })
    }

    pub fn object(&self, name: &str) -> Option<&ObjectIds> {
        self.objects.iter().find(|o| o.name == name)
    }
    pub fn articulation(&self, name: &str) -> Option<&ArticulationIds> {
        self.articulations.iter().find(|a| a.name == name)
    }
    pub fn region(&self, name: &str) -> Option<&RegionIds> {
        self.regions.iter().find(|r| r.name == name)
    }
}
