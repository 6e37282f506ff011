//! Procedural kitchen layout: a [`KitchenSpec`] drawn deterministically from a kitchen seed.
//! Pure geometry, names and numbers; no MuJoCo here (`mjcf.rs` turns a spec into MJCF text).
//! Frames: world z up, floor at z = 0; every station has a frame (see [`Station`]).

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::robot::{self, RobotSpec};

/// Bumped whenever the same seed would give a different layout or MJCF.
pub const LAYOUT_VERSION: u32 = 3;

/// Planar pose: position on the floor and heading about world +z.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose2 {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
}

impl Pose2 {
    /// Map a point given in this pose's frame (x forward, y left, z up) to the parent frame.
    pub fn apply(&self, p_local: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw_rad.sin_cos();
        [
            self.x_m + c * p_local[0] - s * p_local[1],
            self.y_m + s * p_local[0] + c * p_local[1],
            p_local[2],
        ]
    }
    /// Inverse of [`Pose2::apply`].
    pub fn apply_inverse(&self, p_parent: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw_rad.sin_cos();
        let dx = p_parent[0] - self.x_m;
        let dy = p_parent[1] - self.y_m;
        [c * dx + s * dy, -s * dx + c * dy, p_parent[2]]
    }
}

/// Dataset split of a kitchen seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Calib,
    Test,
}

impl Split {
    pub const ALL: [Split; 4] = [Split::Train, Split::Val, Split::Calib, Split::Test];
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Calib => "calib",
            Split::Test => "test",
        }
    }

    /// Parses `train`, `val`, `calib` or `test`; the error lists the valid names.
    pub fn parse(name: &str) -> Result<Split, String> {
        Split::ALL
            .into_iter()
            .find(|s| s.as_str() == name)
            .ok_or_else(|| {
                format!("unknown split `{name}`: valid splits are train, val, calib, test")
            })
    }
}

/// splitmix64 finaliser: a fixed, well-mixed 64-bit hash.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The split of a kitchen seed: `splitmix64(seed ^ 0x6b69_7463_6865_6e21) % 100` is
/// < 70 → train, < 80 → val, < 90 → calib, else test (so about 70/10/10/10 %).
/// Pure function of the seed; never changes without bumping [`LAYOUT_VERSION`].
pub fn split_of(kitchen_seed: u64) -> Split {
    match splitmix64(kitchen_seed ^ 0x6b69_7463_6865_6e21) % 100 {
        0..=69 => Split::Train,
        70..=79 => Split::Val,
        80..=89 => Split::Calib,
        _ => Split::Test,
    }
}

/// The first `count` kitchen seeds (scanning 0, 1, 2, ...) that fall in `split`.
pub fn seeds_in_split(split: Split, count: usize) -> Vec<u64> {
    (0u64..)
        .filter(|&s| split_of(s) == split)
        .take(count)
        .collect()
}

/// The wall a station stands against. The room spans x in [0, size_x], y in [0, size_y].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Wall {
    /// x = 0, station fronts face +x
    West,
    /// y = size_y, fronts face -y
    North,
    /// x = size_x, fronts face -x
    East,
}

impl Wall {
    /// Heading of the station frame's +x (out of the station front, into the room).
    pub fn facing_yaw_rad(self) -> f64 {
        match self {
            Wall::West => 0.0,
            Wall::North => -std::f64::consts::FRAC_PI_2,
            Wall::East => std::f64::consts::PI,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StationKind {
    Counter,
    Sink,
    DrawerStack,
    Cabinet,
    Microwave,
    Stove,
    Dining,
}

/// What a region is for (predicates such as "object inside region with a margin").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RegionKind {
    /// free counter surface (the volume just above it)
    CounterTop,
    SinkBasin,
    DrawerInterior,
    CabinetInterior,
    MicrowaveInterior,
    StoveTop,
    DiningTop,
}

/// Axis-aligned box in a body's frame. Static regions live on a station body (whose frame is
/// `world_from_station`); drawer interiors live on the drawer body and move with it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Region {
    pub name: String,
    pub kind: RegionKind,
    /// MuJoCo body whose frame the box is expressed in
    pub body: String,
    pub center_in_body: [f64; 3],
    pub half_size_m: [f64; 3],
}

impl Region {
    /// Whether a point (in the region's body frame) lies inside the box, see [`box_contains`].
    pub fn contains_in_body(&self, p_in_body: [f64; 3], margin_m: f64) -> bool {
        box_contains(self.center_in_body, self.half_size_m, p_in_body, margin_m)
    }
}

/// Whether an object's centre `p` lies inside a region box (`z` up): at least `margin_m` inside
/// each side wall (a negative margin grows the box), and between its floor and top. The floor
/// is the supporting surface, so vertically there is no margin: a thin object lying on the
/// floor has its centre one radius above it, which can be less than the margin (a straw).
pub fn box_contains(center: [f64; 3], half: [f64; 3], p: [f64; 3], margin_m: f64) -> bool {
    (0..2).all(|i| (p[i] - center[i]).abs() <= half[i] - margin_m)
        && (p[2] - center[2]).abs() <= half[2]
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArticulationKind {
    /// slide joint; q = pulled-out distance (m)
    Drawer,
    /// hinge on a vertical axis; q = opening angle (rad)
    Door,
    /// slide joint with a return spring; q = pressed-in depth (m)
    Button,
    /// hinge on an axis pointing out of the station front; q = turned angle (rad)
    Knob,
}

/// One jointed fixture part. `normalised(q)` is 0 closed/off and 1 fully open/on/pressed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Articulation {
    pub name: String,
    pub kind: ArticulationKind,
    /// the station this part belongs to
    pub station: String,
    /// MuJoCo names: the moving body, its joint, the grasp/contact geom and a site at its centre
    pub body: String,
    pub joint: String,
    pub handle_geom: String,
    pub handle_site: String,
    /// joint limits [lo, hi]; q = lo is closed (rest), q = hi fully open
    pub range: [f64; 2],
    /// body origin in the station frame (hinge point for doors, front-centre for drawers)
    pub pos_in_station: [f64; 3],
    /// handle (or button / knob) centre in the moving body's frame
    pub handle_in_body: [f64; 3],
    /// size of the moving panel: drawer (depth, width, height), door (thickness, width, height),
    /// button / knob (depth, radius or half width, half height)
    pub size_m: [f64; 3],
    /// door hinge side: +1 hinge at the station's +y edge, -1 at its -y edge; 0 otherwise
    pub hinge_side: f64,
    /// region that moves with this part (drawer interior) or that it closes (door)
    pub region: Option<String>,
}

impl Articulation {
    /// 0 at the closed / rest limit, 1 at the open limit (not clamped).
    pub fn normalised(&self, q: f64) -> f64 {
        (q - self.range[0]) / (self.range[1] - self.range[0])
    }

    /// Doors: a point given in the door body's frame, in the station frame with the hinge at
    /// joint value `q` (the hinge axis is +z for `hinge_side` > 0, −z otherwise, as in the MJCF).
    pub fn door_point_in_station(&self, q: f64, p_body: [f64; 3]) -> [f64; 3] {
        let axis = if self.hinge_side > 0.0 { 1.0 } else { -1.0 };
        let (s, c) = (axis * q).sin_cos();
        [
            self.pos_in_station[0] + c * p_body[0] - s * p_body[1],
            self.pos_in_station[1] + s * p_body[0] + c * p_body[1],
            self.pos_in_station[2] + p_body[2],
        ]
    }
}

/// Kind-specific dimensions of a station, in its frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StationGeometry {
    Counter,
    Dining,
    Sink {
        /// basin opening: along the front (y) and front-to-back (x)
        basin_width_m: f64,
        basin_length_m: f64,
        basin_depth_m: f64,
        /// basin centre x in the station frame (negative: behind the front edge)
        basin_center_x_m: f64,
    },
    DrawerStack {
        /// height of the solid plinth below the lowest drawer
        plinth_height_m: f64,
        /// drawer travel when fully open
        travel_m: f64,
    },
    Cabinet {
        /// the upper cabinet: top surface of its bottom panel, outer height and depth
        bottom_z_m: f64,
        height_m: f64,
        depth_m: f64,
        /// top surface of the interior shelf
        shelf_z_m: f64,
    },
    Microwave {
        /// outer box: width (y), depth (x), height (z); front set back from the counter front
        box_width_m: f64,
        box_depth_m: f64,
        box_height_m: f64,
        setback_m: f64,
        /// lateral offset of the box centre (y)
        offset_y_m: f64,
        /// width of the control panel on the +y side (holds the button)
        panel_width_m: f64,
    },
    Stove {
        burner_radius_m: f64,
    },
}

/// A station against a wall. Station frame: origin on the floor below the centre of the
/// front edge; +x out of the front into the room; +y to the station's left (to the right of
/// someone facing it); +z up. The footprint is x in [-depth, 0], y in [-width/2, width/2].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Station {
    /// also the MuJoCo body name of its static parts
    pub name: String,
    pub kind: StationKind,
    pub wall: Wall,
    pub world_from_station: Pose2,
    pub width_m: f64,
    pub depth_m: f64,
    /// top surface height of the counter part
    pub height_m: f64,
    /// a base pose in front of the station centre, facing it (robot base frame in world)
    pub nav_pose_in_world: Pose2,
    pub geometry: StationGeometry,
    pub regions: Vec<Region>,
    pub articulations: Vec<Articulation>,
    pub carcass_rgba: [f32; 4],
    pub top_rgba: [f32; 4],
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectCategory {
    Fruit,
    Cup,
    Bowl,
    Bread,
    Bottle,
    Can,
    Plate,
    Straw,
    Box,
}

impl ObjectCategory {
    pub const ALL: [ObjectCategory; 9] = [
        ObjectCategory::Fruit,
        ObjectCategory::Cup,
        ObjectCategory::Bowl,
        ObjectCategory::Bread,
        ObjectCategory::Bottle,
        ObjectCategory::Can,
        ObjectCategory::Plate,
        ObjectCategory::Straw,
        ObjectCategory::Box,
    ];
    pub fn as_str(self) -> &'static str {
        match self {
            ObjectCategory::Fruit => "fruit",
            ObjectCategory::Cup => "cup",
            ObjectCategory::Bowl => "bowl",
            ObjectCategory::Bread => "bread",
            ObjectCategory::Bottle => "bottle",
            ObjectCategory::Can => "can",
            ObjectCategory::Plate => "plate",
            ObjectCategory::Straw => "straw",
            ObjectCategory::Box => "box",
        }
    }
}

/// Collision shape of an object, in its body frame (body origin at the shape centre).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    Sphere {
        radius_m: f64,
    },
    /// upright cylinder (axis body z); three invisible support feet make it rest flat
    Cylinder {
        radius_m: f64,
        half_height_m: f64,
    },
    /// capsule lying along body x
    Capsule {
        radius_m: f64,
        half_length_m: f64,
    },
    Box {
        half_size_m: [f64; 3],
    },
}

impl Shape {
    /// Half height of the resting shape above its support.
    pub fn half_height_m(&self) -> f64 {
        match *self {
            Shape::Sphere { radius_m } => radius_m,
            Shape::Cylinder { half_height_m, .. } => half_height_m + FOOT_DROP_M,
            Shape::Capsule { radius_m, .. } => radius_m,
            Shape::Box { half_size_m } => half_size_m[2],
        }
    }
    /// Radius of a circle in the support plane that covers the footprint at any yaw.
    pub fn footprint_radius_m(&self) -> f64 {
        match *self {
            Shape::Sphere { radius_m } => radius_m,
            Shape::Cylinder { radius_m, .. } => radius_m,
            Shape::Capsule {
                radius_m,
                half_length_m,
            } => half_length_m + radius_m,
            Shape::Box { half_size_m } => half_size_m[0].hypot(half_size_m[1]),
        }
    }
}

/// A free object. MuJoCo names: body `name`, free joint `joint`, main geom `geom`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectSpec {
    pub name: String,
    pub joint: String,
    pub geom: String,
    pub category: ObjectCategory,
    pub shape: Shape,
    pub mass_kg: f64,
    pub rgba: [f32; 4],
    /// sliding friction coefficient (MuJoCo takes the max of the two geoms in contact)
    pub friction: f64,
    /// initial body origin and heading in the world
    pub p_in_world: [f64; 3],
    pub yaw_rad: f64,
    /// the station it starts on and the region that holds it
    pub station: String,
    pub region: String,
}

/// The room: floor rectangle and walls.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Room {
    pub size_x_m: f64,
    pub size_y_m: f64,
    pub wall_height_m: f64,
    /// floor area in front of all stations, [x_min, y_min, x_max, y_max] (world); the robot
    /// base centre stays inside it, shrunk by the base radius
    pub free_area_in_world: [f64; 4],
}

/// Everything that a kitchen seed fixes. Later code refers to MuJoCo entities through this
/// spec (station, articulation, region, object and robot names), never through literals.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KitchenSpec {
    pub version: u32,
    pub seed: u64,
    pub split: Split,
    pub room: Room,
    pub stations: Vec<Station>,
    pub objects: Vec<ObjectSpec>,
    pub robot: RobotSpec,
}

impl KitchenSpec {
    pub fn station(&self, name: &str) -> Option<&Station> {
        self.stations.iter().find(|s| s.name == name)
    }
    /// The first station of a kind (every kitchen has one of each kind; counters may repeat).
    pub fn station_of_kind(&self, kind: StationKind) -> Option<&Station> {
        self.stations.iter().find(|s| s.kind == kind)
    }
    pub fn articulations(&self) -> impl Iterator<Item = &Articulation> {
        self.stations.iter().flat_map(|s| s.articulations.iter())
    }
    pub fn articulation(&self, name: &str) -> Option<&Articulation> {
        self.articulations().find(|a| a.name == name)
    }
    pub fn regions(&self) -> impl Iterator<Item = &Region> {
        self.stations.iter().flat_map(|s| s.regions.iter())
    }
    pub fn region(&self, name: &str) -> Option<&Region> {
        self.regions().find(|r| r.name == name)
    }
    /// The station that holds region `name`.
    pub fn station_of_region(&self, name: &str) -> Option<&Station> {
        self.stations
            .iter()
            .find(|s| s.regions.iter().any(|r| r.name == name))
    }
    pub fn object(&self, name: &str) -> Option<&ObjectSpec> {
        self.objects.iter().find(|o| o.name == name)
    }
}

/// Round to 0.1 mm so the spec and the printed MJCF hold the same numbers.
pub(crate) fn q4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    q4(rng.gen_range(lo..=hi))
}

/// Thickness of carcass panels (sides, backs, shelves, microwave walls).
pub const PANEL_M: f64 = 0.02;
/// Thickness of counter-top slabs.
pub const SLAB_M: f64 = 0.03;
/// Thickness of door panels; a door occupies x in [0, DOOR_M] of its body frame, hinge axis
/// through the body origin.
pub const DOOR_M: f64 = 0.02;
/// Door handle bars stand this far out of the door's hinge plane (bar axis; the panel's
/// front face is at DOOR_M), so finger pads fit between bar and panel (version 2; was 0.04).
pub const DOOR_HANDLE_STANDOFF_M: f64 = 0.065;
/// How far the microwave button travels in when pressed.
pub const BUTTON_TRAVEL_M: f64 = 0.008;
/// Cylinders rest on three invisible sphere feet that reach this far below their bottom face
/// (MuJoCo 2.2.2 gives cylinder-box contacts a single point; flat cylinders sink and rock).
pub const FOOT_DROP_M: f64 = 0.001;
/// Radius of those feet.
pub const FOOT_RADIUS_M: f64 = 0.004;

/// Counter-top clearance above the surface counted as "on" the counter.
const TOP_REGION_HEIGHT_M: f64 = 0.25;
/// Distance from a station front to the robot base centre at its navigation pose.
const NAV_STANDOFF_M: f64 = 0.40;
/// Drawers open toward the robot, so their navigation pose stands further back.
const NAV_STANDOFF_DRAWERS_M: f64 = 0.58;
/// Gap kept between a wall's last station and the stations of the adjacent wall.
const CORNER_GAP_M: f64 = 0.15;
/// Objects are placed this far (at least) behind the counter front, and at most this deep.
const OBJECT_MIN_SETBACK_M: f64 = 0.08;
const OBJECT_MAX_SETBACK_M: f64 = 0.36;
/// Clear gap between object footprints at placement.
const OBJECT_GAP_M: f64 = 0.03;

const PALETTE_CARCASS: [[f32; 4]; 5] = [
    [0.93, 0.92, 0.88, 1.0],
    [0.35, 0.42, 0.50, 1.0],
    [0.55, 0.40, 0.27, 1.0],
    [0.30, 0.45, 0.35, 1.0],
    [0.80, 0.80, 0.82, 1.0],
];
const PALETTE_TOP: [[f32; 4]; 4] = [
    [0.25, 0.25, 0.27, 1.0],
    [0.85, 0.84, 0.80, 1.0],
    [0.60, 0.50, 0.38, 1.0],
    [0.45, 0.47, 0.50, 1.0],
];

/// Draw the kitchen for `seed`. Same seed, same spec (bit for bit), on every platform.
pub fn generate_spec(seed: u64) -> KitchenSpec {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let counter_height_m = uniform(&mut rng, 0.86, 0.94);
    let counter_depth_m = uniform(&mut rng, 0.55, 0.64);
    let carcass_rgba = *PALETTE_CARCASS.choose(&mut rng).unwrap();
    let top_rgba = *PALETTE_TOP.choose(&mut rng).unwrap();

    // Station kinds and widths, in wall order (shuffled).
    let n_counters = rng.gen_range(1..=2);
    let mut kinds = vec![
        StationKind::Sink,
        StationKind::DrawerStack,
        StationKind::Cabinet,
        StationKind::Microwave,
        StationKind::Stove,
        StationKind::Dining,
    ];
    kinds.extend(std::iter::repeat_n(StationKind::Counter, n_counters));
    kinds.shuffle(&mut rng);
    let widths: Vec<f64> = kinds
        .iter()
        .map(|k| match k {
            StationKind::Counter => uniform(&mut rng, 0.8, 1.2),
            StationKind::Sink => uniform(&mut rng, 0.8, 1.0),
            StationKind::DrawerStack => uniform(&mut rng, 0.55, 0.75),
            StationKind::Cabinet => uniform(&mut rng, 0.6, 0.8),
            StationKind::Microwave => uniform(&mut rng, 0.75, 0.9),
            StationKind::Stove => uniform(&mut rng, 0.7, 0.85),
            StationKind::Dining => uniform(&mut rng, 1.0, 1.3),
        })
        .collect();
    let gaps: Vec<f64> = kinds
        .iter()
        .map(|_| uniform(&mut rng, 0.05, 0.25))
        .collect();

    // Room: pick a size, grow x until the stations fit on the west, north and east walls.
    let size_y_m = uniform(&mut rng, 3.8, 4.6);
    let mut size_x_m = uniform(&mut rng, 4.4, 5.6);
    let side_len = size_y_m - counter_depth_m - CORNER_GAP_M - 0.1;
    let placements = loop {
        if let Some(p) = place_on_walls(&widths, &gaps, size_x_m, counter_depth_m, side_len) {
            break p;
        }
        size_x_m = q4(size_x_m + 0.25);
    };

    let mut counter_index = 0;
    let mut stations = Vec::with_capacity(kinds.len());
    for (i, (&kind, &(wall, along_m))) in kinds.iter().zip(placements.iter()).enumerate() {
        let name = match kind {
            StationKind::Counter => {
                counter_index += 1;
                format!("counter_{}", counter_index - 1)
            }
            StationKind::Sink => "sink".to_string(),
            StationKind::DrawerStack => "drawers".to_string(),
            StationKind::Cabinet => "cabinet".to_string(),
            StationKind::Microwave => "microwave".to_string(),
            StationKind::Stove => "stove".to_string(),
            StationKind::Dining => "dining".to_string(),
        };
        let height_m = match kind {
            StationKind::Dining => uniform(&mut rng, 0.92, 1.0),
            _ => counter_height_m,
        };
        let world_from_station = match wall {
            Wall::West => Pose2 {
                x_m: counter_depth_m,
                y_m: along_m,
                yaw_rad: wall.facing_yaw_rad(),
            },
            Wall::North => Pose2 {
                x_m: along_m,
                y_m: q4(size_y_m - counter_depth_m),
                yaw_rad: wall.facing_yaw_rad(),
            },
            Wall::East => Pose2 {
                x_m: q4(size_x_m - counter_depth_m),
                y_m: along_m,
                yaw_rad: wall.facing_yaw_rad(),
            },
        };
        let standoff = if kind == StationKind::DrawerStack {
            NAV_STANDOFF_DRAWERS_M
        } else {
            NAV_STANDOFF_M
        };
        let nav_xy = world_from_station.apply([standoff, 0.0, 0.0]);
        let nav_pose_in_world = Pose2 {
            x_m: nav_xy[0],
            y_m: nav_xy[1],
            yaw_rad: wrap_angle(world_from_station.yaw_rad + std::f64::consts::PI),
        };
        let mut station = Station {
            name,
            kind,
            wall,
            world_from_station,
            width_m: widths[i],
            depth_m: counter_depth_m,
            height_m,
            nav_pose_in_world,
            geometry: StationGeometry::Counter,
            regions: Vec::new(),
            articulations: Vec::new(),
            carcass_rgba,
            top_rgba: if kind == StationKind::Dining {
                [0.62, 0.45, 0.30, 1.0]
            } else {
                top_rgba
            },
        };
        fill_station_parts(&mut station, &mut rng);
        stations.push(station);
    }

    let free_area_in_world = [
        counter_depth_m,
        0.0,
        q4(size_x_m - counter_depth_m),
        q4(size_y_m - counter_depth_m),
    ];
    let room = Room {
        size_x_m,
        size_y_m,
        wall_height_m: 2.4,
        free_area_in_world,
    };

    for st in &mut stations {
        limit_door_swings(st, &room);
    }

    let objects = place_objects(&stations, &mut rng);

    // Robot starts in the middle of the free area, facing a random direction.
    let margin = 0.9;
    let base_pose = Pose2 {
        x_m: uniform(
            &mut rng,
            free_area_in_world[0] + margin,
            free_area_in_world[2] - margin,
        ),
        y_m: uniform(
            &mut rng,
            free_area_in_world[1] + margin,
            free_area_in_world[3] - margin,
        ),
        yaw_rad: uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI),
    };
    let robot = robot::robot_spec(base_pose);

    KitchenSpec {
        version: LAYOUT_VERSION,
        seed,
        split: split_of(seed),
        room,
        stations,
        objects,
        robot,
    }
}

/// Clearance that a door's panel and handle keep from the room walls at full opening: room
/// for a hand to reach round the free edge of a door hinged beside a wall.
pub const DOOR_WALL_CLEARANCE_M: f64 = 0.08;

/// Shrink the opening range of doors that would swing into a room wall (a door hinged next to
/// the south wall, at the end of a side wall): the open limit becomes the widest angle, in
/// 5 mrad steps, at which every corner of the panel and of the handle keeps
/// [`DOOR_WALL_CLEARANCE_M`] from the walls. Consumes no randomness.
fn limit_door_swings(st: &mut Station, room: &Room) {
    let pose = st.world_from_station;
    for a in &mut st.articulations {
        if a.kind != ArticulationKind::Door {
            continue;
        }
        let s = -a.hinge_side; // the door extends from the hinge toward s * y (body)
        let w = a.size_m[1];
        let hy = a.handle_in_body[1];
        let hx = DOOR_HANDLE_STANDOFF_M + 0.01; // handle capsule radius 1 cm
        let corners = [
            [0.0, 0.0],
            [DOOR_M, 0.0],
            [0.0, s * w],
            [DOOR_M, s * w],
            [hx, hy - 0.01],
            [hx, hy + 0.01],
        ];
        let clear = |q: f64| {
            corners.iter().all(|b| {
                let p = pose.apply(a.door_point_in_station(q, [b[0], b[1], 0.0]));
                let m = DOOR_WALL_CLEARANCE_M;
                p[0] >= m && p[0] <= room.size_x_m - m && p[1] >= m && p[1] <= room.size_y_m - m
            })
        };
        let hi = a.range[1];
        let mut q = 0.0;
        while q + 0.005 <= hi && clear(q + 0.005) {
            q += 0.005;
        }
        if q < hi {
            a.range[1] = q4(q);
        }
    }
}

fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    q4((a + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI)
}

/// Assign each station (in order) a wall and the coordinate of its centre along that wall:
/// west wall south→north, north wall west→east, east wall north→south.
fn place_on_walls(
    widths: &[f64],
    gaps: &[f64],
    size_x_m: f64,
    depth_m: f64,
    side_len_m: f64,
) -> Option<Vec<(Wall, f64)>> {
    let walls = [
        (Wall::West, side_len_m),
        (Wall::North, size_x_m - 2.0 * (depth_m + CORNER_GAP_M)),
        (Wall::East, side_len_m),
    ];
    let mut out = Vec::with_capacity(widths.len());
    let mut wall_i = 0;
    let mut used = 0.0;
    for (w, g) in widths.iter().zip(gaps) {
        loop {
            let (wall, len) = *walls.get(wall_i)?;
            let start = if used == 0.0 { 0.0 } else { used + g };
            if start + w <= len {
                let centre = start + w / 2.0;
                let along = match wall {
                    Wall::West => 0.1 + centre,
                    Wall::North => depth_m + CORNER_GAP_M + centre,
                    Wall::East => 0.1 + side_len_m - centre,
                };
                out.push((wall, q4(along)));
                used = start + w;
                break;
            }
            wall_i += 1;
            used = 0.0;
        }
    }
    Some(out)
}

fn top_region(station: &Station, kind: RegionKind, name: String) -> Region {
    Region {
        name,
        kind,
        body: station.name.clone(),
        center_in_body: [
            q4(-station.depth_m / 2.0),
            0.0,
            q4(station.height_m + TOP_REGION_HEIGHT_M / 2.0),
        ],
        half_size_m: [
            q4(station.depth_m / 2.0),
            q4(station.width_m / 2.0),
            TOP_REGION_HEIGHT_M / 2.0,
        ],
    }
}

/// Kind-specific geometry, regions and articulations of one station.
fn fill_station_parts(st: &mut Station, rng: &mut ChaCha8Rng) {
    let n = st.name.clone();
    let h = st.height_m;
    let d = st.depth_m;
    let w = st.width_m;
    match st.kind {
        StationKind::Counter => {
            st.regions
                .push(top_region(st, RegionKind::CounterTop, format!("{n}_top")));
        }
        StationKind::Dining => {
            st.geometry = StationGeometry::Dining;
            st.regions
                .push(top_region(st, RegionKind::DiningTop, format!("{n}_top")));
        }
        StationKind::Sink => {
            let basin_width_m = uniform(rng, 0.45, (w - 0.25).min(0.6));
            let basin_length_m = uniform(rng, 0.34, 0.40);
            let basin_depth_m = uniform(rng, 0.15, 0.20);
            let basin_center_x_m = q4(-0.08 - basin_length_m / 2.0);
            st.geometry = StationGeometry::Sink {
                basin_width_m,
                basin_length_m,
                basin_depth_m,
                basin_center_x_m,
            };
            st.regions.push(Region {
                name: format!("{n}_basin"),
                kind: RegionKind::SinkBasin,
                body: n.clone(),
                center_in_body: [basin_center_x_m, 0.0, q4(h - basin_depth_m / 2.0 + 0.05)],
                half_size_m: [
                    q4(basin_length_m / 2.0),
                    q4(basin_width_m / 2.0),
                    q4(basin_depth_m / 2.0 + 0.05),
                ],
            });
        }
        StationKind::DrawerStack => {
            let plinth_height_m = uniform(rng, 0.34, 0.40);
            let n_drawers = rng.gen_range(2..=3);
            let travel_m = uniform(rng, 0.26, 0.32);
            st.geometry = StationGeometry::DrawerStack {
                plinth_height_m,
                travel_m,
            };
            st.regions
                .push(top_region(st, RegionKind::CounterTop, format!("{n}_top")));
            // Drawers fill [plinth, h - top slab] top to bottom, index 0 at the top.
            let slot_h = (h - SLAB_M - plinth_height_m) / n_drawers as f64;
            let tray_depth = q4(d - 0.06);
            let tray_width = q4(w - 2.0 * PANEL_M - 0.01);
            for i in 0..n_drawers {
                let z_top = h - SLAB_M - i as f64 * slot_h;
                let z_c = q4(z_top - slot_h / 2.0);
                let front_h = q4(slot_h - 0.006);
                let name = format!("{n}_drawer_{i}");
                st.articulations.push(Articulation {
                    name: name.clone(),
                    kind: ArticulationKind::Drawer,
                    station: n.clone(),
                    body: name.clone(),
                    joint: format!("{name}_slide"),
                    handle_geom: format!("{name}_handle"),
                    handle_site: format!("{name}_handle_site"),
                    range: [0.0, travel_m],
                    pos_in_station: [0.0, 0.0, z_c],
                    handle_in_body: [0.035, 0.0, 0.0],
                    size_m: [tray_depth, tray_width, front_h],
                    hinge_side: 0.0,
                    region: Some(format!("{name}_interior")),
                });
                // interior: above the tray bottom, inside its walls (drawer body frame)
                let inner_h = q4(front_h - 0.03);
                st.regions.push(Region {
                    name: format!("{name}_interior"),
                    kind: RegionKind::DrawerInterior,
                    body: name.clone(),
                    center_in_body: [
                        q4(-0.02 - tray_depth / 2.0),
                        0.0,
                        q4(-front_h / 2.0 + 0.012 + inner_h / 2.0),
                    ],
                    half_size_m: [
                        q4(tray_depth / 2.0 - 0.015),
                        q4(tray_width / 2.0 - 0.012),
                        q4(inner_h / 2.0),
                    ],
                });
            }
        }
        StationKind::Cabinet => {
            let bottom_z_m = uniform(rng, 1.36, 1.46);
            let height_m = uniform(rng, 0.62, 0.72);
            let depth_m = uniform(rng, 0.32, 0.36);
            let shelf_z_m = q4(bottom_z_m + uniform(rng, 0.32, 0.38));
            st.geometry = StationGeometry::Cabinet {
                bottom_z_m,
                height_m,
                depth_m,
                shelf_z_m,
            };
            st.regions
                .push(top_region(st, RegionKind::CounterTop, format!("{n}_top")));
            let front_x = q4(-d + depth_m);
            let inner_w = w - 2.0 * PANEL_M;
            // the lower compartment, between the bottom panel and the shelf
            st.regions.push(Region {
                name: format!("{n}_interior"),
                kind: RegionKind::CabinetInterior,
                body: n.clone(),
                center_in_body: [
                    q4(-d + PANEL_M + (depth_m - PANEL_M) / 2.0),
                    0.0,
                    q4((bottom_z_m + shelf_z_m - PANEL_M) / 2.0),
                ],
                half_size_m: [
                    q4((depth_m - PANEL_M) / 2.0),
                    q4(inner_w / 2.0),
                    q4((shelf_z_m - PANEL_M - bottom_z_m) / 2.0),
                ],
            });
            let hinge_side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            let door_w = q4(w - 0.006);
            let door_h = q4(height_m - 0.006);
            let z_c = q4(bottom_z_m - PANEL_M + height_m / 2.0);
            let name = format!("{n}_door");
            st.articulations.push(Articulation {
                name: name.clone(),
                kind: ArticulationKind::Door,
                station: n.clone(),
                body: name.clone(),
                joint: format!("{name}_hinge"),
                handle_geom: format!("{name}_handle"),
                handle_site: format!("{name}_handle_site"),
                range: [0.0, 1.75],
                pos_in_station: [front_x, q4(hinge_side * w / 2.0), z_c],
                handle_in_body: [
                    DOOR_HANDLE_STANDOFF_M,
                    q4(-hinge_side * (door_w - 0.06)),
                    q4(-door_h / 2.0 + 0.12),
                ],
                size_m: [DOOR_M, door_w, door_h],
                hinge_side,
                region: Some(format!("{n}_interior")),
            });
        }
        StationKind::Microwave => {
            let box_width_m = uniform(rng, 0.48, (w - 0.12).min(0.56));
            let box_depth_m = uniform(rng, 0.36, 0.40);
            let box_height_m = uniform(rng, 0.28, 0.32);
            let setback_m = uniform(rng, 0.04, 0.08);
            let slack = (w - box_width_m) / 2.0 - 0.03;
            let offset_y_m = uniform(rng, -slack, slack);
            let panel_width_m = uniform(rng, 0.11, 0.13);
            st.geometry = StationGeometry::Microwave {
                box_width_m,
                box_depth_m,
                box_height_m,
                setback_m,
                offset_y_m,
                panel_width_m,
            };
            let front_x = -setback_m;
            let wall = PANEL_M;
            // cavity: left of the control panel (toward -y), inside the walls
            let cav_w = box_width_m - panel_width_m - wall;
            let cav_y0 = offset_y_m - box_width_m / 2.0 + wall;
            let cav_d = box_depth_m - wall;
            let cav_h = box_height_m - 2.0 * wall;
            st.regions.push(Region {
                name: format!("{n}_interior"),
                kind: RegionKind::MicrowaveInterior,
                body: n.clone(),
                center_in_body: [
                    q4(front_x - cav_d / 2.0),
                    q4(cav_y0 + cav_w / 2.0),
                    q4(h + wall + cav_h / 2.0),
                ],
                half_size_m: [q4(cav_d / 2.0), q4(cav_w / 2.0), q4(cav_h / 2.0)],
            });
            // door hinged on the -y edge (viewer's left), covering the cavity
            let door_w = q4(box_width_m - panel_width_m - 0.004);
            let door_h = q4(box_height_m - 0.006);
            let name = format!("{n}_door");
            st.articulations.push(Articulation {
                name: name.clone(),
                kind: ArticulationKind::Door,
                station: n.clone(),
                body: name.clone(),
                joint: format!("{name}_hinge"),
                handle_geom: format!("{name}_handle"),
                handle_site: format!("{name}_handle_site"),
                range: [0.0, 1.9],
                pos_in_station: [
                    q4(front_x),
                    q4(offset_y_m - box_width_m / 2.0),
                    q4(h + box_height_m / 2.0),
                ],
                handle_in_body: [DOOR_HANDLE_STANDOFF_M, q4(door_w - 0.045), 0.0],
                size_m: [DOOR_M, door_w, door_h],
                hinge_side: -1.0,
                region: Some(format!("{n}_interior")),
            });
            let panel_y = q4(offset_y_m + box_width_m / 2.0 - panel_width_m / 2.0);
            let name = format!("{n}_button");
            st.articulations.push(Articulation {
                name: name.clone(),
                kind: ArticulationKind::Button,
                station: n.clone(),
                body: name.clone(),
                joint: format!("{name}_slide"),
                handle_geom: format!("{name}_cap"),
                handle_site: format!("{name}_site"),
                range: [0.0, BUTTON_TRAVEL_M],
                pos_in_station: [q4(front_x), panel_y, q4(h + box_height_m * 0.35)],
                handle_in_body: [0.008, 0.0, 0.0],
                size_m: [0.008, 0.022, 0.016],
                hinge_side: 0.0,
                region: None,
            });
        }
        StationKind::Stove => {
            let burner_radius_m = uniform(rng, 0.08, 0.1);
            st.geometry = StationGeometry::Stove { burner_radius_m };
            st.regions
                .push(top_region(st, RegionKind::StoveTop, format!("{n}_top")));
            let n_knobs = rng.gen_range(2..=4);
            let knob_r = uniform(rng, 0.02, 0.024);
            let z = q4(h - 0.07);
            let span = w - 0.2;
            for i in 0..n_knobs {
                let y = q4(span / 2.0 - span * (i as f64 + 0.5) / n_knobs as f64);
                let name = format!("{n}_knob_{i}");
                st.articulations.push(Articulation {
                    name: name.clone(),
                    kind: ArticulationKind::Knob,
                    station: n.clone(),
                    body: name.clone(),
                    joint: format!("{name}_hinge"),
                    handle_geom: format!("{name}_grip"),
                    handle_site: format!("{name}_site"),
                    range: [0.0, 1.6],
                    pos_in_station: [0.0, y, z],
                    handle_in_body: [0.02, 0.0, 0.0],
                    size_m: [0.03, knob_r, knob_r],
                    hinge_side: 0.0,
                    region: None,
                });
            }
        }
    }
}

/// Category-typical shape, mass, colour and friction.
fn draw_object(cat: ObjectCategory, rng: &mut ChaCha8Rng) -> (Shape, f64, [f32; 4], f64) {
    let pick = |rng: &mut ChaCha8Rng, p: &[[f32; 4]]| *p.choose(rng).unwrap();
    match cat {
        ObjectCategory::Fruit => (
            Shape::Sphere {
                radius_m: uniform(rng, 0.032, 0.042),
            },
            uniform(rng, 0.12, 0.2),
            pick(
                rng,
                &[
                    [0.8, 0.1, 0.1, 1.0],
                    [0.95, 0.55, 0.1, 1.0],
                    [0.5, 0.8, 0.2, 1.0],
                    [0.95, 0.9, 0.2, 1.0],
                ],
            ),
            0.8,
        ),
        ObjectCategory::Cup => (
            Shape::Cylinder {
                radius_m: uniform(rng, 0.035, 0.042),
                half_height_m: uniform(rng, 0.045, 0.055),
            },
            uniform(rng, 0.1, 0.2),
            pick(
                rng,
                &[
                    [0.95, 0.95, 0.95, 1.0],
                    [0.2, 0.4, 0.8, 1.0],
                    [0.8, 0.2, 0.2, 1.0],
                ],
            ),
            0.7,
        ),
        ObjectCategory::Bowl => (
            Shape::Cylinder {
                radius_m: uniform(rng, 0.045, 0.05),
                half_height_m: uniform(rng, 0.025, 0.035),
            },
            uniform(rng, 0.15, 0.25),
            pick(
                rng,
                &[
                    [0.96, 0.94, 0.88, 1.0],
                    [0.6, 0.75, 0.6, 1.0],
                    [0.9, 0.8, 0.5, 1.0],
                ],
            ),
            0.7,
        ),
        ObjectCategory::Bread => (
            Shape::Box {
                half_size_m: [
                    uniform(rng, 0.06, 0.08),
                    uniform(rng, 0.035, 0.042),
                    uniform(rng, 0.03, 0.04),
                ],
            },
            uniform(rng, 0.1, 0.2),
            pick(rng, &[[0.72, 0.5, 0.25, 1.0], [0.6, 0.38, 0.18, 1.0]]),
            0.9,
        ),
        ObjectCategory::Bottle => (
            Shape::Cylinder {
                radius_m: uniform(rng, 0.028, 0.034),
                half_height_m: uniform(rng, 0.09, 0.12),
            },
            uniform(rng, 0.3, 0.45),
            pick(
                rng,
                &[
                    [0.1, 0.5, 0.2, 1.0],
                    [0.4, 0.6, 0.85, 1.0],
                    [0.45, 0.25, 0.1, 1.0],
                ],
            ),
            0.7,
        ),
        ObjectCategory::Can => (
            Shape::Cylinder {
                radius_m: uniform(rng, 0.031, 0.034),
                half_height_m: uniform(rng, 0.055, 0.062),
            },
            uniform(rng, 0.2, 0.35),
            pick(
                rng,
                &[
                    [0.85, 0.1, 0.1, 1.0],
                    [0.75, 0.75, 0.78, 1.0],
                    [0.1, 0.3, 0.75, 1.0],
                ],
            ),
            0.6,
        ),
        ObjectCategory::Plate => (
            Shape::Cylinder {
                radius_m: uniform(rng, 0.045, 0.05),
                half_height_m: uniform(rng, 0.01, 0.013),
            },
            uniform(rng, 0.1, 0.18),
            pick(rng, &[[0.97, 0.97, 0.97, 1.0], [0.85, 0.9, 0.95, 1.0]]),
            0.6,
        ),
        ObjectCategory::Straw => (
            Shape::Capsule {
                radius_m: uniform(rng, 0.004, 0.006),
                half_length_m: uniform(rng, 0.08, 0.1),
            },
            uniform(rng, 0.005, 0.01),
            pick(
                rng,
                &[
                    [0.95, 0.3, 0.6, 1.0],
                    [0.2, 0.8, 0.9, 1.0],
                    [0.95, 0.95, 0.3, 1.0],
                ],
            ),
            0.8,
        ),
        ObjectCategory::Box => (
            Shape::Box {
                half_size_m: [
                    uniform(rng, 0.03, 0.045),
                    uniform(rng, 0.025, 0.04),
                    uniform(rng, 0.035, 0.06),
                ],
            },
            uniform(rng, 0.1, 0.25),
            pick(
                rng,
                &[
                    [0.7, 0.55, 0.35, 1.0],
                    [0.9, 0.3, 0.2, 1.0],
                    [0.2, 0.6, 0.3, 1.0],
                    [0.95, 0.8, 0.2, 1.0],
                ],
            ),
            0.8,
        ),
    }
}

/// 3-6 objects on free counter tops (counters, dining, drawer-stack and cabinet tops), inside
/// the reachable band behind the front edge, footprints apart by at least `OBJECT_GAP_M`.
fn place_objects(stations: &[Station], rng: &mut ChaCha8Rng) -> Vec<ObjectSpec> {
    let supports: Vec<&Station> = stations
        .iter()
        .filter(|s| {
            matches!(
                s.kind,
                StationKind::Counter
                    | StationKind::Dining
                    | StationKind::DrawerStack
                    | StationKind::Cabinet
            )
        })
        .collect();
    let n_objects = rng.gen_range(3..=6);
    let mut cats = ObjectCategory::ALL.to_vec();
    cats.shuffle(rng);
    let mut placed: Vec<ObjectSpec> = Vec::with_capacity(n_objects);
    // (station index in `supports`, x, y, footprint radius) of placed objects
    let mut footprints: Vec<(usize, f64, f64, f64)> = Vec::new();
    for (k, &cat) in cats.iter().take(n_objects).enumerate() {
        let (shape, mass_kg, rgba, friction) = draw_object(cat, rng);
        let r = shape.footprint_radius_m();
        let mut spot = None;
        for _ in 0..200 {
            let si = rng.gen_range(0..supports.len());
            let st = supports[si];
            let x_lo = -OBJECT_MAX_SETBACK_M.min(st.depth_m - 0.05) + r;
            let x_hi = -OBJECT_MIN_SETBACK_M - r;
            let y_half = st.width_m / 2.0 - 0.06 - r;
            if x_lo >= x_hi || y_half <= 0.0 {
                continue;
            }
            let x = uniform(rng, x_lo, x_hi);
            let y = uniform(rng, -y_half, y_half);
            let free = footprints
                .iter()
                .filter(|f| f.0 == si)
                .all(|f| (f.1 - x).hypot(f.2 - y) >= f.3 + r + OBJECT_GAP_M);
            if free {
                spot = Some((si, x, y));
                break;
            }
        }
        let Some((si, x, y)) = spot else { continue };
        footprints.push((si, x, y, r));
        let st = supports[si];
        let z = q4(st.height_m + shape.half_height_m() + 0.0005);
        let p_in_world = st.world_from_station.apply([x, y, z]);
        let yaw_rad = wrap_angle(
            st.world_from_station.yaw_rad
                + rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI),
        );
        let name = format!("{}_{k}", cat.as_str());
        let region = st
            .regions
            .iter()
            .find(|r| matches!(r.kind, RegionKind::CounterTop | RegionKind::DiningTop))
            .map(|r| r.name.clone())
            .unwrap_or_default();
        placed.push(ObjectSpec {
            joint: format!("{name}_free"),
            geom: format!("{name}_geom"),
            name,
            category: cat,
            shape,
            mass_kg,
            rgba,
            friction,
            p_in_world: [q4(p_in_world[0]), q4(p_in_world[1]), z],
            yaw_rad,
            station: st.name.clone(),
            region,
        });
    }
    placed
}
