//! The task registry: atomic and composite kitchen tasks, their instructions, subgoal
//! predicates in RoboCasa's style, and the per-tick task state (progress, regressions, phase).
//! Predicates read privileged state through [`WorldView`]; the policy never sees this module.

use serde::{Deserialize, Serialize};

use super::layout::{
    ArticulationKind, KitchenSpec, ObjectCategory, Pose2, RegionKind, StationKind,
};

/// Read-only privileged state that predicates evaluate on (implemented by the kitchen env).
pub trait WorldView {
    /// object body position in the world frame
    fn object_pos(&self, object: &str) -> [f64; 3];
    /// is world point `p` inside `region`, `margin_m` inside its side walls and between floor
    /// and top (`layout::box_contains`; region frames move with drawers)
    fn in_region(&self, region: &str, p_in_world: [f64; 3], margin_m: f64) -> bool;
    /// normalised articulation state in [0, 1] (0 closed/off, 1 open/on)
    fn articulation(&self, name: &str) -> f64;
    /// end-effector (grasp centre) position in the world frame
    fn ee_pos(&self) -> [f64; 3];
    /// is the object held between the fingers
    fn grasped(&self, object: &str) -> bool;
    /// base pose in the world frame
    fn base_pose(&self) -> Pose2;
}

/// Task families as listed by `checkvla tasks`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TaskKind {
    Atomic,
    CompositeSeen,
    CompositeUnseen,
}

impl TaskKind {
    pub fn as_str(self) -> &'static str {
        match self {
            TaskKind::Atomic => "atomic",
            TaskKind::CompositeSeen => "composite-seen",
            TaskKind::CompositeUnseen => "composite-unseen",
        }
    }
}

/// Where objects go: the fixture region a pick-place starts from or ends in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Place {
    Counter,
    Sink,
    Cabinet,
    Drawers,
    Microwave,
    Dining,
    Stove,
}

impl Place {
    pub fn region_kind(self) -> RegionKind {
        match self {
            Place::Counter => RegionKind::CounterTop,
            Place::Sink => RegionKind::SinkBasin,
            Place::Cabinet => RegionKind::CabinetInterior,
            Place::Drawers => RegionKind::DrawerInterior,
            Place::Microwave => RegionKind::MicrowaveInterior,
            Place::Dining => RegionKind::DiningTop,
            Place::Stove => RegionKind::StoveTop,
        }
    }
    pub fn station_kind(self) -> StationKind {
        match self {
            Place::Counter => StationKind::Counter,
            Place::Sink => StationKind::Sink,
            Place::Cabinet => StationKind::Cabinet,
            Place::Drawers => StationKind::DrawerStack,
            Place::Microwave => StationKind::Microwave,
            Place::Dining => StationKind::Dining,
            Place::Stove => StationKind::Stove,
        }
    }
    /// words used in instructions
    pub fn phrase(self) -> &'static str {
        match self {
            Place::Counter => "on the counter",
            Place::Sink => "in the sink",
            Place::Cabinet => "in the cabinet",
            Place::Drawers => "in the drawer",
            Place::Microwave => "in the microwave",
            Place::Dining => "on the dining counter",
            Place::Stove => "on the stove",
        }
    }
    pub fn from_phrase(self) -> &'static str {
        match self {
            Place::Counter => "from the counter",
            Place::Sink => "from the sink",
            Place::Cabinet => "from the cabinet",
            Place::Drawers => "from the drawer",
            Place::Microwave => "from the microwave",
            Place::Dining => "from the dining counter",
            Place::Stove => "from the stove",
        }
    }
}

/// Articulated fixtures a subgoal can act on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fixture {
    Drawer,
    CabinetDoor,
    MicrowaveDoor,
    MicrowaveButton,
    StoveKnob,
}

impl Fixture {
    pub fn station_kind(self) -> StationKind {
        match self {
            Fixture::Drawer => StationKind::DrawerStack,
            Fixture::CabinetDoor => StationKind::Cabinet,
            Fixture::MicrowaveDoor | Fixture::MicrowaveButton => StationKind::Microwave,
            Fixture::StoveKnob => StationKind::Stove,
        }
    }
    pub fn articulation_kind(self) -> ArticulationKind {
        match self {
            Fixture::Drawer => ArticulationKind::Drawer,
            Fixture::CabinetDoor | Fixture::MicrowaveDoor => ArticulationKind::Door,
            Fixture::MicrowaveButton => ArticulationKind::Button,
            Fixture::StoveKnob => ArticulationKind::Knob,
        }
    }
    pub fn noun(self) -> &'static str {
        match self {
            Fixture::Drawer => "the drawer",
            Fixture::CabinetDoor => "the cabinet door",
            Fixture::MicrowaveDoor => "the microwave door",
            Fixture::MicrowaveButton => "the microwave button",
            Fixture::StoveKnob => "the stove knob",
        }
    }
}

/// One step of a task, before it is bound to a kitchen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "step", rename_all = "snake_case")]
pub enum Step {
    /// move the task object from `from` to `to`, then release it
    PickPlace { from: Place, to: Place },
    /// open (normalised ≥ 0.95) or close (≤ 0.05) an articulated fixture
    Articulate { fixture: Fixture, open: bool },
    /// press a button (latched once pressed)
    Press { fixture: Fixture },
    /// turn a knob on (turned at least [`KNOB_ON_RAD`] from off, as in RoboCasa)
    TurnOn { fixture: Fixture },
    /// drive the base to a station's navigation pose
    Navigate { to: Place },
}

impl Step {
    /// the station the robot must be at to perform this step
    pub fn station_kind(self) -> StationKind {
        match self {
            Step::PickPlace { to, .. } => to.station_kind(),
            Step::Articulate { fixture, .. }
            | Step::Press { fixture }
            | Step::TurnOn { fixture } => fixture.station_kind(),
            Step::Navigate { to } => to.station_kind(),
        }
    }

    /// `self` (performed later in a task) deliberately reverses the effect of `earlier`: it
    /// moves the task object away again, or drives the same fixture the other way.
    pub fn undoes(self, earlier: Step) -> bool {
        match (earlier, self) {
            (Step::PickPlace { .. }, Step::PickPlace { .. }) => true,
            (
                Step::Articulate {
                    fixture: f0,
                    open: o0,
                },
                Step::Articulate {
                    fixture: f1,
                    open: o1,
                },
            ) => f0 == f1 && o0 != o1,
            _ => false,
        }
    }

    pub fn prompt(self, object: &str) -> String {
        match self {
            Step::PickPlace { from, to } => format!(
                "pick the {object} {} and place it {}",
                from.from_phrase(),
                to.phrase()
            ),
            Step::Articulate { fixture, open } => {
                format!("{} {}", if open { "open" } else { "close" }, fixture.noun())
            }
            Step::Press { fixture } => format!("press {}", fixture.noun()),
            Step::TurnOn { fixture } => format!(
                "turn on {}",
                fixture.noun().replace("the stove knob", "the stove")
            ),
            Step::Navigate { to } => format!(
                "go to the {}",
                match to {
                    Place::Counter => "counter",
                    Place::Sink => "sink",
                    Place::Cabinet => "cabinet",
                    Place::Drawers => "drawers",
                    Place::Microwave => "microwave",
                    Place::Dining => "dining counter",
                    Place::Stove => "stove",
                }
            ),
        }
    }
}

/// Initial-state changes a task needs (e.g. a door open so something can be put inside).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "init", rename_all = "snake_case")]
pub enum InitOp {
    /// start with a fixture fully open
    Open(Fixture),
    /// start with the task object in this place instead of on a counter
    ObjectAt(Place),
    /// start the robot in front of this station instead of the room centre
    RobotAt(Place),
}

/// A task definition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskDef {
    pub name: &'static str,
    pub kind: TaskKind,
    /// instruction template; `{object}` is replaced by the task object's category
    pub instruction: &'static str,
    pub steps: Vec<Step>,
    pub init: Vec<InitOp>,
    /// categories the task object may be drawn from (empty: any graspable category)
    pub objects: Vec<ObjectCategory>,
}

impl TaskDef {
    /// Episode horizon in control ticks (100 ms): a budget per step plus slack.
    pub fn horizon_ticks(&self) -> u64 {
        let per_step: u64 = self
            .steps
            .iter()
            .map(|s| match s {
                Step::PickPlace { .. } => 260,
                Step::Articulate { .. } => 200,
                Step::Press { .. } => 120,
                Step::TurnOn { .. } => 160,
                Step::Navigate { .. } => 120,
            })
            .sum();
        per_step + 60
    }
    pub fn needs_object(&self) -> bool {
        self.steps
            .iter()
            .any(|s| matches!(s, Step::PickPlace { .. }))
    }
    /// does the task require driving the base between stations
    pub fn needs_base_motion(&self) -> bool {
        let mut stations: Vec<StationKind> = self.steps.iter().map(|s| s.station_kind()).collect();
        let start = self.init.iter().find_map(|i| match i {
            InitOp::RobotAt(p) => Some(p.station_kind()),
            _ => None,
        });
        if let Some(s) = start {
            stations.insert(0, s);
        } else {
            return true; // starts in the room centre
        }
        for step in &self.steps {
            if let Step::PickPlace { from, .. } = step {
                stations.push(from.station_kind());
            }
        }
        stations.windows(2).any(|w| w[0] != w[1])
            || self
                .steps
                .iter()
                .any(|s| matches!(s, Step::Navigate { .. }))
    }
}

/// Graspable categories (plates are too flat for the parallel gripper from the side).
pub const GRASPABLE: [ObjectCategory; 7] = [
    ObjectCategory::Fruit,
    ObjectCategory::Cup,
    ObjectCategory::Bread,
    ObjectCategory::Bottle,
    ObjectCategory::Can,
    ObjectCategory::Box,
    ObjectCategory::Straw,
];

/// Small enough for the drawer, cabinet and microwave.
pub const COMPACT: [ObjectCategory; 4] = [
    ObjectCategory::Fruit,
    ObjectCategory::Can,
    ObjectCategory::Box,
    ObjectCategory::Cup,
];

/// Every task checkvla knows.
pub fn registry() -> Vec<TaskDef> {
    use Fixture::*;
    use InitOp::*;
    use Place::*;
    use Step::*;
    use TaskKind::*;
    let t = |name,
             kind,
             instruction,
             steps: Vec<Step>,
             init: Vec<InitOp>,
             objects: &[ObjectCategory]| TaskDef {
        name,
        kind,
        instruction,
        steps,
        init,
        objects: objects.to_vec(),
    };
    vec![
        // ---- atomic ----
        t("pick-counter-to-sink", Atomic, "pick the {object} from the counter and place it in the sink",
          vec![PickPlace { from: Counter, to: Sink }], vec![RobotAt(Sink)], &GRASPABLE),
        t("pick-sink-to-counter", Atomic, "pick the {object} from the sink and place it on the counter",
          vec![PickPlace { from: Sink, to: Counter }], vec![ObjectAt(Sink), RobotAt(Sink)], &GRASPABLE),
        t("pick-counter-to-cabinet", Atomic, "pick the {object} from the counter and place it in the cabinet",
          vec![PickPlace { from: Counter, to: Cabinet }], vec![Open(CabinetDoor), RobotAt(Cabinet)], &COMPACT),
        t("pick-counter-to-drawer", Atomic, "pick the {object} from the counter and place it in the drawer",
          vec![PickPlace { from: Counter, to: Drawers }], vec![Open(Drawer), RobotAt(Drawers)], &COMPACT),
        t("pick-counter-to-microwave", Atomic, "pick the {object} from the counter and place it in the microwave",
          vec![PickPlace { from: Counter, to: Microwave }], vec![Open(MicrowaveDoor), RobotAt(Microwave)], &COMPACT),
        t("pick-microwave-to-counter", Atomic, "pick the {object} from the microwave and place it on the counter",
          vec![PickPlace { from: Microwave, to: Counter }], vec![Open(MicrowaveDoor), ObjectAt(Microwave), RobotAt(Microwave)], &COMPACT),
        t("open-drawer", Atomic, "open the drawer", vec![Articulate { fixture: Drawer, open: true }], vec![RobotAt(Drawers)], &[]),
        t("close-drawer", Atomic, "close the drawer", vec![Articulate { fixture: Drawer, open: false }], vec![Open(Drawer), RobotAt(Drawers)], &[]),
        t("open-cabinet", Atomic, "open the cabinet door", vec![Articulate { fixture: CabinetDoor, open: true }], vec![RobotAt(Cabinet)], &[]),
        t("close-cabinet", Atomic, "close the cabinet door", vec![Articulate { fixture: CabinetDoor, open: false }], vec![Open(CabinetDoor), RobotAt(Cabinet)], &[]),
        t("open-microwave", Atomic, "open the microwave door", vec![Articulate { fixture: MicrowaveDoor, open: true }], vec![RobotAt(Microwave)], &[]),
        t("close-microwave", Atomic, "close the microwave door", vec![Articulate { fixture: MicrowaveDoor, open: false }], vec![Open(MicrowaveDoor), RobotAt(Microwave)], &[]),
        t("press-microwave-button", Atomic, "press the microwave button", vec![Press { fixture: MicrowaveButton }], vec![RobotAt(Microwave)], &[]),
        t("turn-on-stove", Atomic, "turn on the stove", vec![TurnOn { fixture: StoveKnob }], vec![RobotAt(Stove)], &[]),
        t("navigate-to-sink", Atomic, "go to the sink", vec![Navigate { to: Sink }], vec![], &[]),
        t("navigate-to-stove", Atomic, "go to the stove", vec![Navigate { to: Stove }], vec![], &[]),
        // ---- composite, seen ----
        t("store-in-drawer", CompositeSeen, "open the drawer and put the {object} in it",
          vec![Articulate { fixture: Drawer, open: true }, PickPlace { from: Counter, to: Drawers }], vec![RobotAt(Drawers)], &COMPACT),
        t("microwave-and-close", CompositeSeen, "put the {object} in the microwave and close it",
          vec![PickPlace { from: Counter, to: Microwave }, Articulate { fixture: MicrowaveDoor, open: false }], vec![Open(MicrowaveDoor), RobotAt(Microwave)], &COMPACT),
        t("heat-object", CompositeSeen, "heat the {object} in the microwave",
          vec![Articulate { fixture: MicrowaveDoor, open: true }, PickPlace { from: Counter, to: Microwave },
               Articulate { fixture: MicrowaveDoor, open: false }, Press { fixture: MicrowaveButton }], vec![RobotAt(Microwave)], &COMPACT),
        t("store-in-cabinet", CompositeSeen, "put the {object} away in the cabinet and close it",
          vec![Articulate { fixture: CabinetDoor, open: true }, PickPlace { from: Counter, to: Cabinet },
               Articulate { fixture: CabinetDoor, open: false }], vec![RobotAt(Cabinet)], &COMPACT),
        t("rinse-then-stove", CompositeSeen, "put the {object} in the sink, then turn on the stove",
          vec![PickPlace { from: Counter, to: Sink }, Navigate { to: Stove }, TurnOn { fixture: StoveKnob }], vec![RobotAt(Sink)], &GRASPABLE),
        t("clear-dining", CompositeSeen, "bring the {object} from the dining counter to the sink",
          vec![Navigate { to: Dining }, PickPlace { from: Dining, to: Sink }], vec![ObjectAt(Dining)], &GRASPABLE),
        t("close-drawer-and-cabinet", CompositeSeen, "close the drawer and the cabinet door",
          vec![Articulate { fixture: Drawer, open: false }, Navigate { to: Cabinet }, Articulate { fixture: CabinetDoor, open: false }],
          vec![Open(Drawer), Open(CabinetDoor), RobotAt(Drawers)], &[]),
        t("serve-from-microwave", CompositeSeen, "take the {object} out of the microwave, close it, and bring the {object} to the dining counter",
          vec![PickPlace { from: Microwave, to: Counter }, Articulate { fixture: MicrowaveDoor, open: false }, PickPlace { from: Counter, to: Dining }],
          vec![Open(MicrowaveDoor), ObjectAt(Microwave), RobotAt(Microwave)], &COMPACT),
        t("start-cooking", CompositeSeen, "go to the stove and turn it on, then open the microwave",
          vec![Navigate { to: Stove }, TurnOn { fixture: StoveKnob }, Navigate { to: Microwave }, Articulate { fixture: MicrowaveDoor, open: true }],
          vec![], &[]),
        // ---- composite, unseen ----
        t("drawer-then-close", CompositeUnseen, "put the {object} in the drawer and close it",
          vec![PickPlace { from: Counter, to: Drawers }, Articulate { fixture: Drawer, open: false }], vec![Open(Drawer), RobotAt(Drawers)], &COMPACT),
        t("open-cabinet-and-drawer", CompositeUnseen, "open the cabinet door and the drawer",
          vec![Articulate { fixture: CabinetDoor, open: true }, Navigate { to: Drawers }, Articulate { fixture: Drawer, open: true }], vec![RobotAt(Cabinet)], &[]),
        t("stove-then-sink", CompositeUnseen, "turn on the stove and put the {object} in the sink",
          vec![TurnOn { fixture: StoveKnob }, Navigate { to: Sink }, PickPlace { from: Counter, to: Sink }], vec![RobotAt(Stove)], &GRASPABLE),
        t("heat-and-serve", CompositeUnseen, "heat the {object} and serve it on the dining counter",
          vec![PickPlace { from: Counter, to: Microwave }, Articulate { fixture: MicrowaveDoor, open: false }, Press { fixture: MicrowaveButton },
               Articulate { fixture: MicrowaveDoor, open: true }, PickPlace { from: Microwave, to: Dining }],
          vec![Open(MicrowaveDoor), RobotAt(Microwave)], &COMPACT),
    ]
}

/// Look a task up by name; the error lists every valid name.
pub fn task(name: &str) -> anyhow::Result<TaskDef> {
    let all = registry();
    if let Some(t) = all.iter().find(|t| t.name == name) {
        return Ok(t.clone());
    }
    let names: Vec<&str> = all.iter().map(|t| t.name).collect();
    let close = crate::mujoco::closest_names(name, names.iter().copied());
    anyhow::bail!(
        "unknown task `{name}`{}; valid tasks: {}",
        if close.is_empty() {
            String::new()
        } else {
            format!(" (did you mean {}?)", close.join(", "))
        },
        names.join(", ")
    )
}

// ---- binding to a kitchen and tracking progress -------------------------------------------

/// A predicate on privileged state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "pred", rename_all = "snake_case")]
pub enum Predicate {
    /// object inside a region (with margin) and the gripper released it and moved away
    ObjectInRegion {
        object: String,
        region: String,
        margin_m: f64,
        gripper_far_m: f64,
        /// further regions that count as well: "on the counter" is any counter of the kitchen
        /// (the expert places on `region`, the first)
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        also_regions: Vec<String>,
    },
    /// normalised articulation ≥ at_least (or ≤ at_most)
    Articulation {
        name: String,
        at_least: Option<f64>,
        at_most: Option<f64>,
        /// further articulations of which any one counts as well: "turn on the stove" is any
        /// burner's knob (the expert turns `name`, the first, or with
        /// `ExpertConfig::nearest_articulation` the one nearest its base)
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        also: Vec<String>,
    },
    /// the base within `tol_m` (and `tol_yaw_rad`) of a navigation pose
    BaseAt {
        pose: Pose2,
        tol_m: f64,
        tol_yaw_rad: f64,
    },
}

impl Predicate {
    pub fn holds(&self, w: &dyn WorldView) -> bool {
        match self {
            Predicate::ObjectInRegion {
                object,
                region,
                margin_m,
                gripper_far_m,
                also_regions,
            } => {
                let p = w.object_pos(object);
                let e = w.ee_pos();
                let far =
                    (0..3).map(|i| (p[i] - e[i]).powi(2)).sum::<f64>().sqrt() > *gripper_far_m;
                let inside = std::iter::once(region)
                    .chain(also_regions)
                    .any(|r| w.in_region(r, p, *margin_m));
                inside && far && !w.grasped(object)
            }
            Predicate::Articulation {
                name,
                at_least,
                at_most,
                also,
            } => std::iter::once(name).chain(also).any(|n| {
                let q = w.articulation(n);
                at_least.is_none_or(|lo| q >= lo) && at_most.is_none_or(|hi| q <= hi)
            }),
            Predicate::BaseAt {
                pose,
                tol_m,
                tol_yaw_rad,
            } => {
                let b = w.base_pose();
                let d = (b.x_m - pose.x_m).hypot(b.y_m - pose.y_m);
                let dyaw = wrap(b.yaw_rad - pose.yaw_rad).abs();
                d <= *tol_m && dyaw <= *tol_yaw_rad
            }
        }
    }
}

pub(crate) fn wrap(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a < -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// One bound subgoal.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Subgoal {
    pub step: Step,
    pub prompt: String,
    pub predicate: Predicate,
    /// once satisfied it stays done (buttons, knob turns, navigation); otherwise a later
    /// violation is a completed-subgoal regression
    pub latching: bool,
    /// the station where the step is performed
    pub station: String,
    /// the articulation acted on, if any
    pub articulation: Option<String>,
    /// the destination region, for pick-place
    pub region: Option<String>,
}

/// A task bound to one kitchen: concrete object, fixtures and regions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoundTask {
    pub name: String,
    pub kind: TaskKind,
    pub instruction: String,
    pub object: Option<String>,
    pub object_category: Option<String>,
    pub subgoals: Vec<Subgoal>,
    pub horizon_ticks: u64,
}

/// thresholds of the predicates (RoboCasa-style)
pub const OPEN_AT_LEAST: f64 = 0.95;
pub const CLOSED_AT_MOST: f64 = 0.05;
pub const REGION_MARGIN_M: f64 = 0.005;
pub const GRIPPER_FAR_M: f64 = 0.10;
/// Version of the success and subgoal predicates, recorded with a calibration (its nominal
/// successes are episodes these predicates call successful). 2: a knob is on from
/// [`KNOB_ON_RAD`] (1: at 0.95 of its range).
pub const PREDICATES_VERSION: u32 = 2;

/// A knob is on once turned at least this far from off, rad: RoboCasa's burner test
/// (`0.35 <= |q| <= 2π − 0.35`; our knobs turn one way only, 0-1.6 rad)
pub const KNOB_ON_RAD: f64 = 0.35;

/// The normalised state at which knob `a` is on ([`KNOB_ON_RAD`] over its range).
pub fn knob_on_at_least(a: &super::layout::Articulation) -> f64 {
    KNOB_ON_RAD / (a.range[1] - a.range[0])
}

fn articulation_for(
    spec: &KitchenSpec,
    fixture: Fixture,
) -> anyhow::Result<&super::layout::Articulation> {
    let st = spec
        .station_of_kind(fixture.station_kind())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "kitchen {} has no {:?} station",
                spec.seed,
                fixture.station_kind()
            )
        })?;
    st.articulations
        .iter()
        .find(|a| a.kind == fixture.articulation_kind())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "kitchen {} station {} has no {:?}",
                spec.seed,
                st.name,
                fixture.articulation_kind()
            )
        })
}

impl Subgoal {
    /// The articulations that satisfy this subgoal: the bound one first, then the others that
    /// count as well (every knob of the stove for "turn on the stove"). Empty for subgoals
    /// without one (only articulation predicates bind one).
    pub fn articulation_candidates(&self) -> Vec<&str> {
        match &self.predicate {
            Predicate::Articulation { name, also, .. } => std::iter::once(name.as_str())
                .chain(also.iter().map(String::as_str))
                .collect(),
            _ => Vec::new(),
        }
    }
}

/// The region of `place` in `spec` (the first one of its kind; drawers: the top drawer).
pub fn region_for(spec: &KitchenSpec, place: Place) -> anyhow::Result<String> {
    spec.regions()
        .find(|r| serves_place(r, place))
        .map(|r| r.name.clone())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "kitchen {} has no {:?} region",
                spec.seed,
                place.region_kind()
            )
        })
}

/// For a place on the counter, every counter region of `spec` other than `first` (the one
/// [`region_for`] gives): "place it on the counter" does not say which, so any counter
/// counts. Empty for other places.
pub fn other_counters(spec: &KitchenSpec, place: Place, first: &str) -> Vec<String> {
    if place != Place::Counter {
        return Vec::new();
    }
    spec.regions()
        .filter(|r| serves_place(r, place) && r.name != first)
        .map(|r| r.name.clone())
        .collect()
}

/// Is `r` a region of `place`: its kind, and for the counter a counter station's top (not the
/// drawer stack's or the dining counter's, which share the region kind)?
fn serves_place(r: &super::layout::Region, place: Place) -> bool {
    r.kind == place.region_kind() && (place != Place::Counter || r.name.starts_with("counter"))
}

pub fn station_for(spec: &KitchenSpec, place: Place) -> anyhow::Result<&super::layout::Station> {
    let kind = place.station_kind();
    spec.stations
        .iter()
        .find(|s| s.kind == kind)
        .ok_or_else(|| anyhow::anyhow!("kitchen {} has no {:?} station", spec.seed, kind))
}

impl TaskDef {
    /// Bind to a kitchen with a chosen task object (None for tasks without one).
    pub fn bind(
        &self,
        spec: &KitchenSpec,
        object: Option<(&str, ObjectCategory)>,
    ) -> anyhow::Result<BoundTask> {
        let obj_name = object.map(|(n, _)| n.to_string());
        let cat = object.map(|(_, c)| c.as_str().to_string());
        let mut subgoals = Vec::new();
        for &step in &self.steps {
            let station = spec.station_of_kind(step.station_kind()).ok_or_else(|| {
                anyhow::anyhow!("kitchen {} lacks a {:?}", spec.seed, step.station_kind())
            })?;
            let (predicate, latching, articulation, region) = match step {
                Step::PickPlace { to, .. } => {
                    let region = region_for(spec, to)?;
                    let object = obj_name
                        .clone()
                        .ok_or_else(|| anyhow::anyhow!("task {} needs an object", self.name))?;
                    (
                        Predicate::ObjectInRegion {
                            object,
                            also_regions: other_counters(spec, to, &region),
                            region: region.clone(),
                            margin_m: REGION_MARGIN_M,
                            gripper_far_m: GRIPPER_FAR_M,
                        },
                        false,
                        None,
                        Some(region),
                    )
                }
                Step::Articulate { fixture, open } => {
                    let a = articulation_for(spec, fixture)?;
                    let p = if open {
                        Predicate::Articulation {
                            name: a.name.clone(),
                            at_least: Some(OPEN_AT_LEAST),
                            at_most: None,
                            also: Vec::new(),
                        }
                    } else {
                        Predicate::Articulation {
                            name: a.name.clone(),
                            at_least: None,
                            at_most: Some(CLOSED_AT_MOST),
                            also: Vec::new(),
                        }
                    };
                    (p, false, Some(a.name.clone()), None)
                }
                Step::Press { fixture } | Step::TurnOn { fixture } => {
                    let a = articulation_for(spec, fixture)?;
                    // "turn on the stove" names no burner: any knob of the stove counts
                    let also = match step {
                        Step::TurnOn { .. } => spec
                            .station(&a.station)
                            .into_iter()
                            .flat_map(|st| &st.articulations)
                            .filter(|o| o.kind == a.kind && o.name != a.name)
                            .map(|o| o.name.clone())
                            .collect(),
                        _ => Vec::new(),
                    };
                    // a button is pressed at the end of its travel; a knob is on once
                    // turned past RoboCasa's burner threshold
                    let at_least = match step {
                        Step::TurnOn { .. } => knob_on_at_least(a),
                        _ => OPEN_AT_LEAST,
                    };
                    (
                        Predicate::Articulation {
                            name: a.name.clone(),
                            at_least: Some(at_least),
                            at_most: None,
                            also,
                        },
                        true,
                        Some(a.name.clone()),
                        None,
                    )
                }
                Step::Navigate { to } => {
                    let st = station_for(spec, to)?;
                    (
                        Predicate::BaseAt {
                            pose: st.nav_pose_in_world,
                            tol_m: 0.15,
                            tol_yaw_rad: 0.3,
                        },
                        true,
                        None,
                        None,
                    )
                }
            };
            subgoals.push(Subgoal {
                step,
                prompt: step.prompt(cat.as_deref().unwrap_or("object")),
                predicate,
                latching,
                station: station.name.clone(),
                articulation,
                region,
            });
        }
        // A subgoal that a later step of the same task deliberately undoes (the door opened
        // to load the microwave and closed afterwards; the object placed on the counter and
        // carried on) latches: otherwise undoing it would count as a regression and the task
        // could never succeed.
        for (i, sg) in subgoals.iter_mut().enumerate() {
            let undone_later = self.steps[i + 1..]
                .iter()
                .any(|&later| Step::undoes(later, self.steps[i]));
            if undone_later {
                sg.latching = true;
            }
        }
        Ok(BoundTask {
            name: self.name.to_string(),
            kind: self.kind,
            instruction: self
                .instruction
                .replace("{object}", cat.as_deref().unwrap_or("object")),
            object: obj_name,
            object_category: cat,
            subgoals,
            horizon_ticks: self.horizon_ticks(),
        })
    }
}

/// Task phase of a tick (perturbation onsets are balanced over these).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Navigation,
    PreContact,
    Transport,
    ApplianceInteraction,
    Done,
}

/// What changed in the task state during a tick.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TaskUpdate {
    pub done: Vec<usize>,
    pub regressed: Vec<usize>,
}

/// Per-episode progress: which subgoals are done, regressions, success.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskState {
    pub done: Vec<bool>,
    pub regressions: u32,
    /// tick at which the object was last seen grasped (for the automatic onset rule)
    pub last_grasp_tick: Option<u64>,
    pub grasp_lost_ticks: Vec<u64>,
}

impl TaskState {
    pub fn new(task: &BoundTask) -> TaskState {
        TaskState {
            done: vec![false; task.subgoals.len()],
            regressions: 0,
            last_grasp_tick: None,
            grasp_lost_ticks: Vec::new(),
        }
    }

    /// index of the first subgoal not done yet
    pub fn current(&self) -> Option<usize> {
        self.done.iter().position(|d| !d)
    }

    /// Evaluate predicates after a tick. Subgoals complete in order; a completed non-latching
    /// subgoal whose predicate fails again is a regression (it is marked not done).
    pub fn update(&mut self, task: &BoundTask, w: &dyn WorldView, tick: u64) -> TaskUpdate {
        let mut up = TaskUpdate::default();
        if let Some(obj) = &task.object {
            let g = w.grasped(obj);
            if g {
                self.last_grasp_tick = Some(tick);
            } else if self.last_grasp_tick == Some(tick.saturating_sub(1)) && tick > 0 {
                self.grasp_lost_ticks.push(tick);
            }
        }
        for (i, sg) in task.subgoals.iter().enumerate() {
            if self.done[i] && !sg.latching && !sg.predicate.holds(w) {
                self.done[i] = false;
                self.regressions += 1;
                up.regressed.push(i);
            }
        }
        while let Some(i) = self.current() {
            if task.subgoals[i].predicate.holds(w) {
                self.done[i] = true;
                up.done.push(i);
            } else {
                break;
            }
        }
        up
    }

    /// every subgoal done and every non-latching one still holding
    pub fn success(&self, task: &BoundTask, w: &dyn WorldView) -> bool {
        self.done.iter().all(|d| *d)
            && task
                .subgoals
                .iter()
                .all(|sg| sg.latching || sg.predicate.holds(w))
    }

    /// The phase of the current tick from the current subgoal and privileged state.
    pub fn phase(&self, task: &BoundTask, spec: &KitchenSpec, w: &dyn WorldView) -> Phase {
        let Some(i) = self.current() else {
            return Phase::Done;
        };
        let sg = &task.subgoals[i];
        if let Step::Navigate { .. } = sg.step {
            return Phase::Navigation;
        }
        // for pick-place the robot first goes to the object's station, then to the target's
        let station = match (sg.step, &task.object) {
            (Step::PickPlace { .. }, Some(obj)) if !w.grasped(obj) => spec
                .stations
                .iter()
                .find(|s| {
                    s.regions
                        .iter()
                        .any(|r| w.in_region(&r.name, w.object_pos(obj), -0.05))
                })
                .map(|s| s.name.clone())
                .unwrap_or_else(|| sg.station.clone()),
            _ => sg.station.clone(),
        };
        if let Some(st) = spec.station(&station) {
            let b = w.base_pose();
            let n = st.nav_pose_in_world;
            if (b.x_m - n.x_m).hypot(b.y_m - n.y_m) > 0.3 {
                return Phase::Navigation;
            }
        }
        match (sg.step, &task.object) {
            (Step::PickPlace { .. }, Some(obj)) if w.grasped(obj) => Phase::Transport,
            (Step::PickPlace { .. }, _) => Phase::PreContact,
            _ => Phase::ApplianceInteraction,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    /// A hand-set world for predicate tests: regions are axis-aligned boxes in the world frame.
    #[derive(Default)]
    struct Fake {
        objects: HashMap<String, [f64; 3]>,
        regions: HashMap<String, ([f64; 3], [f64; 3])>,
        joints: HashMap<String, f64>,
        ee: [f64; 3],
        grasped: Option<String>,
        base: Option<Pose2>,
    }
    impl WorldView for Fake {
        fn object_pos(&self, o: &str) -> [f64; 3] {
            self.objects[o]
        }
        fn in_region(&self, r: &str, p: [f64; 3], margin: f64) -> bool {
            let (c, h) = self.regions[r];
            crate::kitchen::layout::box_contains(c, h, p, margin)
        }
        fn articulation(&self, n: &str) -> f64 {
            self.joints[n]
        }
        fn ee_pos(&self) -> [f64; 3] {
            self.ee
        }
        fn grasped(&self, o: &str) -> bool {
            self.grasped.as_deref() == Some(o)
        }
        fn base_pose(&self) -> Pose2 {
            self.base.unwrap_or(Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            })
        }
    }

    fn world() -> Fake {
        let mut w = Fake::default();
        w.objects.insert("cup".into(), [1.0, 0.0, 0.9]);
        w.regions
            .insert("sink_basin".into(), ([1.0, 0.0, 0.85], [0.2, 0.2, 0.1]));
        w.joints.insert("drawer".into(), 0.0);
        w.ee = [0.0, 0.0, 1.2];
        w
    }

    fn in_sink() -> Predicate {
        Predicate::ObjectInRegion {
            object: "cup".into(),
            region: "sink_basin".into(),
            margin_m: 0.005,
            gripper_far_m: 0.1,
            also_regions: Vec::new(),
        }
    }

    #[test]
    fn on_the_counter_is_any_counter_of_the_kitchen() {
        // bound in kitchens with one and with two counters: the predicate names the first as
        // its region and the others as also counting; other places name one region only
        let t = task("pick-sink-to-counter").unwrap();
        let mut seen = [false; 2];
        for seed in 0..40u64 {
            let spec = crate::kitchen::layout::generate_spec(seed);
            let counters: Vec<String> = spec
                .regions()
                .filter(|r| r.kind == Place::Counter.region_kind() && r.name.starts_with("counter"))
                .map(|r| r.name.clone())
                .collect();
            let Ok(b) = t.bind(&spec, Some(("cup_0", ObjectCategory::Cup))) else {
                continue;
            };
            let Predicate::ObjectInRegion {
                region,
                also_regions,
                ..
            } = &b.subgoals[0].predicate
            else {
                panic!("{:?}", b.subgoals[0].predicate)
            };
            let mut all = vec![region.clone()];
            all.extend(also_regions.iter().cloned());
            assert_eq!(all, counters, "kitchen {seed}");
            assert_eq!(b.subgoals[0].region.as_ref(), Some(region));
            seen[counters.len().min(2) - 1] = true;
        }
        assert_eq!(
            seen,
            [true, true],
            "kitchens with one and with two counters"
        );
        let spec = crate::kitchen::layout::generate_spec(3);
        let b = task("pick-counter-to-sink")
            .unwrap()
            .bind(&spec, Some(("cup_0", ObjectCategory::Cup)))
            .unwrap();
        assert!(matches!(
            &b.subgoals[0].predicate,
            Predicate::ObjectInRegion { also_regions, .. } if also_regions.is_empty()
        ));
        // the predicate holds in a second counter as in the first
        let mut w = world();
        w.regions
            .insert("counter_0_top".into(), ([3.0, 0.0, 0.9], [0.3, 0.3, 0.1]));
        w.regions
            .insert("counter_1_top".into(), ([1.0, 0.0, 0.9], [0.3, 0.3, 0.1]));
        let on_counter = Predicate::ObjectInRegion {
            object: "cup".into(),
            region: "counter_0_top".into(),
            margin_m: 0.005,
            gripper_far_m: 0.1,
            also_regions: vec!["counter_1_top".into()],
        };
        assert!(on_counter.holds(&w));
        w.objects.insert("cup".into(), [2.0, 0.0, 0.9]);
        assert!(!on_counter.holds(&w));
    }

    #[test]
    fn turning_on_the_stove_is_any_knob_of_the_stove() {
        // bound in kitchens with two to four knobs: the predicate names the first knob and
        // every other knob of the stove as counting too; pressing the microwave button names
        // one articulation only
        let t = task("turn-on-stove").unwrap();
        let mut counts = std::collections::BTreeSet::new();
        for seed in 0..30u64 {
            let spec = crate::kitchen::layout::generate_spec(seed);
            let knobs: Vec<String> = spec
                .articulations()
                .filter(|a| a.kind == ArticulationKind::Knob)
                .map(|a| a.name.clone())
                .collect();
            let b = t.bind(&spec, None).unwrap();
            let sg = &b.subgoals[0];
            assert_eq!(sg.articulation_candidates(), knobs, "kitchen {seed}");
            assert_eq!(sg.articulation.as_deref(), Some(knobs[0].as_str()));
            counts.insert(knobs.len());
        }
        assert!(
            counts.len() > 1 && counts.iter().all(|n| (2..=4).contains(n)),
            "{counts:?}"
        );
        let spec = crate::kitchen::layout::generate_spec(3);
        let b = task("press-microwave-button")
            .unwrap()
            .bind(&spec, None)
            .unwrap();
        assert_eq!(b.subgoals[0].articulation_candidates().len(), 1);
        // a knob is on from RoboCasa's 0.35 rad on (0.21875 of the 1.6 rad range), the button
        // pressed only at 0.95 of its travel
        let at_least =
            |t: &str| match &task(t).unwrap().bind(&spec, None).unwrap().subgoals[0].predicate {
                Predicate::Articulation { at_least, .. } => at_least.unwrap(),
                p => panic!("{p:?}"),
            };
        assert!((at_least("turn-on-stove") - 0.35 / 1.6).abs() < 1e-12);
        assert_eq!(at_least("press-microwave-button"), OPEN_AT_LEAST);
        // the predicate holds when any one knob is on, and not when none is
        let mut w = world();
        w.joints.insert("stove_knob_0".into(), 0.0);
        w.joints.insert("stove_knob_1".into(), 0.0);
        let on = Predicate::Articulation {
            name: "stove_knob_0".into(),
            at_least: Some(OPEN_AT_LEAST),
            at_most: None,
            also: vec!["stove_knob_1".into()],
        };
        assert!(!on.holds(&w));
        w.joints.insert("stove_knob_1".into(), 1.0);
        assert!(on.holds(&w));
        w.joints.insert("stove_knob_1".into(), 0.0);
        w.joints.insert("stove_knob_0".into(), 0.96);
        assert!(on.holds(&w));
    }

    #[test]
    fn object_in_region_needs_the_object_inside_with_margin() {
        let mut w = world();
        assert!(in_sink().holds(&w));
        w.objects.insert("cup".into(), [1.198, 0.0, 0.9]); // inside, but within the margin
        assert!(!in_sink().holds(&w));
        w.objects.insert("cup".into(), [1.5, 0.0, 0.9]);
        assert!(!in_sink().holds(&w));
    }

    #[test]
    fn a_thin_object_lying_on_the_region_floor_is_inside() {
        let mut w = world();
        // sink floor at z 0.75: a straw of radius 4 mm lying on it has its centre 4 mm up,
        // closer to the floor than the side-wall margin
        w.objects.insert("cup".into(), [1.0, 0.0, 0.754]);
        assert!(in_sink().holds(&w));
        w.objects.insert("cup".into(), [1.0, 0.0, 0.749]); // below the floor
        assert!(!in_sink().holds(&w));
        w.objects.insert("cup".into(), [1.0, 0.0, 0.951]); // above the top
        assert!(!in_sink().holds(&w));
    }

    #[test]
    fn object_in_region_needs_the_gripper_released_and_far() {
        let mut w = world();
        w.ee = [1.0, 0.0, 0.95];
        assert!(!in_sink().holds(&w), "gripper too close");
        w.ee = [1.0, 0.0, 1.3];
        w.grasped = Some("cup".into());
        assert!(!in_sink().holds(&w), "still held");
        w.grasped = None;
        assert!(in_sink().holds(&w));
    }

    #[test]
    fn articulation_thresholds_are_open_at_095_and_closed_at_005() {
        let mut w = world();
        let open = Predicate::Articulation {
            name: "drawer".into(),
            at_least: Some(OPEN_AT_LEAST),
            at_most: None,
            also: Vec::new(),
        };
        let closed = Predicate::Articulation {
            name: "drawer".into(),
            at_least: None,
            at_most: Some(CLOSED_AT_MOST),
            also: Vec::new(),
        };
        for (q, o, c) in [
            (0.0, false, true),
            (0.05, false, true),
            (0.06, false, false),
            (0.94, false, false),
            (0.95, true, false),
            (1.0, true, false),
        ] {
            w.joints.insert("drawer".into(), q);
            assert_eq!(open.holds(&w), o, "open at {q}");
            assert_eq!(closed.holds(&w), c, "closed at {q}");
        }
    }

    #[test]
    fn base_at_checks_distance_and_heading() {
        let mut w = world();
        let p = Predicate::BaseAt {
            pose: Pose2 {
                x_m: 1.0,
                y_m: 1.0,
                yaw_rad: 3.1,
            },
            tol_m: 0.15,
            tol_yaw_rad: 0.3,
        };
        w.base = Some(Pose2 {
            x_m: 1.1,
            y_m: 1.0,
            yaw_rad: -3.1,
        }); // heading wraps around ±π
        assert!(p.holds(&w));
        w.base = Some(Pose2 {
            x_m: 1.3,
            y_m: 1.0,
            yaw_rad: 3.1,
        });
        assert!(!p.holds(&w));
        w.base = Some(Pose2 {
            x_m: 1.0,
            y_m: 1.0,
            yaw_rad: 2.5,
        });
        assert!(!p.holds(&w));
    }

    fn two_step_task() -> BoundTask {
        let sg = |predicate, latching| Subgoal {
            step: Step::Articulate {
                fixture: Fixture::Drawer,
                open: true,
            },
            prompt: String::new(),
            predicate,
            latching,
            station: "drawers".into(),
            articulation: None,
            region: None,
        };
        BoundTask {
            name: "t".into(),
            kind: TaskKind::CompositeSeen,
            instruction: String::new(),
            object: Some("cup".into()),
            object_category: Some("cup".into()),
            subgoals: vec![
                sg(
                    Predicate::Articulation {
                        name: "drawer".into(),
                        at_least: Some(0.95),
                        at_most: None,
                        also: Vec::new(),
                    },
                    false,
                ),
                sg(in_sink(), false),
            ],
            horizon_ticks: 100,
        }
    }

    #[test]
    fn subgoals_complete_in_order_and_a_violated_one_is_a_regression() {
        let task = two_step_task();
        let mut st = TaskState::new(&task);
        let mut w = world();
        // the cup is already in the sink, but the drawer is closed: nothing is done yet
        assert_eq!(st.update(&task, &w, 0), TaskUpdate::default());
        w.joints.insert("drawer".into(), 1.0);
        let up = st.update(&task, &w, 1);
        assert_eq!(up.done, vec![0, 1]);
        assert!(st.success(&task, &w));
        w.joints.insert("drawer".into(), 0.5);
        let up = st.update(&task, &w, 2);
        assert_eq!(up.regressed, vec![0]);
        assert_eq!(st.regressions, 1);
        assert!(!st.success(&task, &w));
    }

    #[test]
    fn a_latched_subgoal_stays_done() {
        let mut task = two_step_task();
        task.subgoals[0].latching = true;
        let mut st = TaskState::new(&task);
        let mut w = world();
        w.joints.insert("drawer".into(), 1.0);
        st.update(&task, &w, 0);
        w.joints.insert("drawer".into(), 0.0); // a released button springs back
        let up = st.update(&task, &w, 1);
        assert!(up.regressed.is_empty());
        assert!(st.success(&task, &w));
    }

    #[test]
    fn losing_a_grasp_is_recorded_for_the_onset_rule() {
        let task = two_step_task();
        let mut st = TaskState::new(&task);
        let mut w = world();
        w.grasped = Some("cup".into());
        st.update(&task, &w, 5);
        w.grasped = None;
        st.update(&task, &w, 6);
        assert_eq!(st.grasp_lost_ticks, vec![6]);
    }

    #[test]
    fn the_registry_has_the_required_task_families() {
        let all = registry();
        let count = |k| all.iter().filter(|t| t.kind == k).count();
        assert!(count(TaskKind::Atomic) >= 10);
        assert!(count(TaskKind::CompositeSeen) >= 8);
        assert!(count(TaskKind::CompositeUnseen) >= 4);
        let composites: Vec<&TaskDef> = all.iter().filter(|t| t.kind != TaskKind::Atomic).collect();
        assert!(
            composites.iter().all(|t| (2..=5).contains(&t.steps.len())),
            "composites chain 2-5 subgoals"
        );
        let moving = composites.iter().filter(|t| t.needs_base_motion()).count();
        assert!(
            2 * moving >= composites.len(),
            "{moving} of {} composites move the base",
            composites.len()
        );
        let mut names: Vec<&str> = all.iter().map(|t| t.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), all.len(), "task names are unique");
    }

    #[test]
    fn an_unknown_task_lists_the_valid_ones() {
        let e = task("pick-counter-to-snk").unwrap_err().to_string();
        assert!(
            e.contains("did you mean")
                && e.contains("pick-counter-to-sink")
                && e.contains("open-drawer"),
            "{e}"
        );
    }

    #[test]
    fn every_task_binds_in_every_kitchen() {
        for seed in 0..20 {
            let spec = crate::kitchen::generate_spec(seed);
            for t in registry() {
                let obj = spec.objects.first().map(|o| (o.name.as_str(), o.category));
                let b = t
                    .bind(&spec, obj)
                    .unwrap_or_else(|e| panic!("{} in kitchen {seed}: {e}", t.name));
                assert_eq!(b.subgoals.len(), t.steps.len());
                assert!(!b.instruction.contains('{'));
            }
        }
    }
    /// A subgoal that a later step deliberately undoes latches (else the task could never
    /// succeed); the others keep regression semantics.
    #[test]
    fn subgoals_undone_by_a_later_step_latch() {
        let spec = crate::kitchen::generate_spec(3);
        let obj = spec.objects.first().map(|o| (o.name.as_str(), o.category));
        let latching = |name: &str| -> Vec<bool> {
            task(name)
                .unwrap()
                .bind(&spec, obj)
                .unwrap()
                .subgoals
                .iter()
                .map(|s| s.latching)
                .collect()
        };
        // open microwave (closed later), place in it, close it, press the button
        assert_eq!(latching("heat-object"), vec![true, false, false, true]);
        // place in microwave (taken out later), close (reopened later), press, open, place
        assert_eq!(
            latching("heat-and-serve"),
            vec![true, true, true, false, false]
        );
        // nothing is undone
        assert_eq!(latching("microwave-and-close"), vec![false, false]);
        assert_eq!(latching("store-in-drawer"), vec![false, false]);
    }
}
