//! Procedural kitchens: a seed fixes the layout, fixtures, objects and robot spawn
//! ([`layout`]), which become one MJCF document ([`mjcf`]) holding kitchen and robot ([`robot`]).
//! Not here: tasks, predicates, the expert, observations, perturbations (later modules).

pub mod env;
pub mod expert;
pub mod ik;
pub mod layout;
pub mod mjcf;
pub mod perturb;
pub mod robot;
pub mod tasks;
pub mod world;

#[cfg(test)]
mod tests;

pub use layout::{
    generate_spec, seeds_in_split, split_of, Articulation, ArticulationKind, KitchenSpec,
    ObjectCategory, ObjectSpec, Pose2, Region, RegionKind, Room, Shape, Split, Station,
    StationGeometry, StationKind, Wall, LAYOUT_VERSION,
};
pub use mjcf::{
    kitchen_mjcf, kitchen_mjcf_with, Integrator, MjcfOptions, NCONMAX, NJMAX, TIMESTEP_S,
};
pub use robot::{ActionGroup, ActuatorKind, JointType, RobotActuator, RobotJoint, RobotSpec};

/// The kitchen of `seed`: its spec and its MJCF text (same seed → byte-identical XML).
/// This is what `checkvla kitchen --seed S --out k.xml` writes.
pub fn generate(seed: u64) -> (KitchenSpec, String) {
    let spec = generate_spec(seed);
    let xml = kitchen_mjcf(&spec);
    (spec, xml)
}
