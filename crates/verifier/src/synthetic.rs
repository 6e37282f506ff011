//! A synthetic point-mass world that produces `Trajectory`s for tests, examples and
//! benchmarks: a mobile base and an end effector driven by chunked open-loop actions, one
//! graspable object and one fixed marker, optional kicks (annotated onset), slips (natural
//! failures without onset) and benign nudges. Not a simulator of the kitchen.

use checkvla_obs::{
    action, Entity, EntityKind, Observation, Proprio, Seen, Trajectory, TrajectoryLabel,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Episode kinds of the synthetic world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SyntheticKind {
    Nominal,
    /// The object is kicked (pushed ~0.25 m over 3 ticks) at the onset; fails 12 ticks later.
    Kick,
    /// The object starts sliding slowly; fails 20 ticks later; no onset annotation.
    Slip,
    /// A 1 cm nudge of the object; the episode still succeeds.
    Benign,
}

/// Sizes of the synthetic episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SyntheticConfig {
    pub horizon_ticks: usize,
    /// H of the open-loop chunks.
    pub chunk_len: usize,
    /// Std of the observation noise on positions, m.
    pub obs_noise_m: f64,
    /// Std of the exploration noise on the arm actions.
    pub action_noise: f64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        SyntheticConfig {
            horizon_ticks: 64,
            chunk_len: 16,
            obs_noise_m: 0.002,
            action_noise: 0.4,
        }
    }
}

struct World {
    base: [f32; 2],
    ee: [f32; 3], // in base frame
    gripper: f32,
    obj: [f32; 3], // world
    marker: [f32; 3],
    grasped: bool,
    push: [f32; 3], // per-tick displacement still to apply
    push_ticks: u32,
}

impl World {
    fn obs(&self, tick: u64, last_a: &[f32], rng: &mut ChaCha8Rng, noise: f64) -> Observation {
        let n = Normal::new(0.0, noise.max(1e-12)).expect("noise std");
        let mut jitter = || n.sample(rng) as f32;
        let rel = |p: [f32; 3], j: &mut dyn FnMut() -> f32| {
            [
                p[0] - self.base[0] + j(),
                p[1] - self.base[1] + j(),
                p[2] + j(),
            ]
        };
        let obj = rel(self.obj, &mut jitter);
        let marker = rel(self.marker, &mut jitter);
        let a = |i: usize| last_a.get(i).copied().unwrap_or(0.0);
        let proprio = Proprio {
            base_vel: [
                a(0) * action::BASE_LIN_MPS,
                a(1) * action::BASE_LIN_MPS,
                0.0,
            ],
            base_odom: [self.base[0], self.base[1], 0.0],
            torso_m: 0.3,
            arm_q: vec![self.ee[0], self.ee[1], self.ee[2]],
            gripper: self.gripper,
            ee_in_base: self.ee,
            hand_pitch: 0.0,
            wrist_roll: 0.0,
            grip_force_n: if self.grasped { 8.0 } else { 0.0 },
        };
        Observation {
            tick,
            proprio,
            entities: vec![
                Entity {
                    kind: EntityKind::Object,
                    category: "apple".into(),
                    seen: Seen::Both,
                    p_in_base: obj,
                    yaw_in_base: 0.0,
                    half_size: [0.03, 0.03, 0.03],
                    state: 0.0,
                    in_gripper: self.grasped,
                },
                Entity {
                    kind: EntityKind::FixturePart,
                    category: "counter region".into(),
                    seen: Seen::Head,
                    p_in_base: marker,
                    yaw_in_base: 0.0,
                    half_size: [0.1, 0.1, 0.01],
                    state: 0.0,
                    in_gripper: false,
                },
            ],
            instruction: "put the apple on the counter".into(),
            subtask: "pick the apple".into(),
            head_depth: None,
            wrist_depth: None,
            range_scan: None,
        }
    }

    fn step(&mut self, a: &[f32]) {
        let a = |i: usize| a.get(i).copied().unwrap_or(0.0).clamp(-1.0, 1.0);
        self.base[0] += a(0) * action::BASE_LIN_MPS * action::DT_S;
        self.base[1] += a(1) * action::BASE_LIN_MPS * action::DT_S;
        for i in 0..3 {
            self.ee[i] += a(3 + i) * action::EE_STEP_M;
        }
        self.gripper = 0.5 * (a(action::GRIPPER) + 1.0);
        let ee_w = [
            self.ee[0] + self.base[0],
            self.ee[1] + self.base[1],
            self.ee[2],
        ];
        if !self.grasped
            && self.gripper < 0.5
            && dist3(ee_w, self.obj) < 0.08
            && self.push_ticks == 0
        {
            self.grasped = true;
        }
        if self.gripper >= 0.5 {
            self.grasped = false;
        }
        if self.push_ticks > 0 {
            self.grasped = false;
            for i in 0..3 {
                self.obj[i] += self.push[i];
            }
            self.obj[2] = self.obj[2].max(0.0);
            self.push_ticks -= 1;
        } else if self.grasped {
            self.obj = ee_w;
        }
    }
}

fn dist3(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Plans one open-loop chunk from the world state as observed (object assumed static).
fn plan_chunk(w: &World, h: usize, noise: f64, rng: &mut ChaCha8Rng) -> Vec<Vec<f32>> {
    let n = Normal::new(0.0, noise.max(1e-12)).expect("noise std");
    let (vx, vy): (f32, f32) = (rng.gen_range(-0.6..0.6), rng.gen_range(-0.6..0.6));
    let mut base = w.base;
    let mut ee = w.ee;
    let mut grasped = w.grasped;
    let mut out = Vec::with_capacity(h);
    let mut smooth = [0.0f32; 3];
    for _ in 0..h {
        let target = if grasped { w.marker } else { w.obj };
        let tb = [target[0] - base[0], target[1] - base[1], target[2]];
        let mut a = vec![0.0f32; action::DIM];
        a[0] = vx;
        a[1] = vy;
        for i in 0..3 {
            smooth[i] = 0.7 * smooth[i] + 0.3 * n.sample(rng) as f32;
            let dv = (tb[i] - ee[i]) / action::EE_STEP_M
                - (if i < 2 { [vx, vy][i] * 1.25 } else { 0.0 });
            a[3 + i] = (0.5 * dv + smooth[i]).clamp(-1.0, 1.0);
        }
        let close = dist3([ee[0] + base[0], ee[1] + base[1], ee[2]], w.obj) < 0.06 || grasped;
        a[action::GRIPPER] = if close { -1.0 } else { 1.0 };
        if close {
            grasped = true;
        }
        base[0] += vx * action::BASE_LIN_MPS * action::DT_S;
        base[1] += vy * action::BASE_LIN_MPS * action::DT_S;
        for i in 0..3 {
            ee[i] += a[3 + i] * action::EE_STEP_M;
        }
        out.push(a);
    }
    out
}

/// One synthetic episode; deterministic in (`kind`, `seed`).
pub fn generate(cfg: &SyntheticConfig, kind: SyntheticKind, seed: u64) -> Trajectory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let t_len = cfg.horizon_ticks.max(2);
    let mut w = World {
        base: [0.0, 0.0],
        ee: [
            rng.gen_range(0.2..0.4),
            rng.gen_range(-0.2..0.2),
            rng.gen_range(0.4..0.6),
        ],
        gripper: 1.0,
        obj: [
            rng.gen_range(0.3..0.7),
            rng.gen_range(-0.4..0.4),
            rng.gen_range(0.3..0.5),
        ],
        marker: [rng.gen_range(0.0..0.6), rng.gen_range(-0.6..0.6), 0.4],
        grasped: false,
        push: [0.0; 3],
        push_ticks: 0,
    };
    let lo = (t_len / 5).max(1);
    let hi = (t_len * 3 / 5).max(lo + 1);
    let event = rng.gen_range(lo..hi) as u64;
    let mut observations = Vec::with_capacity(t_len);
    let mut actions = Vec::with_capacity(t_len);
    let mut chunk_starts = Vec::new();
    let mut chunk: Vec<Vec<f32>> = Vec::new();
    let mut last_a = vec![0.0; action::DIM];
    for t in 0..t_len {
        if t % cfg.chunk_len.max(1) == 0 {
            chunk = plan_chunk(&w, cfg.chunk_len.max(1), cfg.action_noise, &mut rng);
            chunk_starts.push(t as u64);
        }
        observations.push(w.obs(t as u64, &last_a, &mut rng, cfg.obs_noise_m));
        if t as u64 == event {
            match kind {
                SyntheticKind::Kick => {
                    let ang: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
                    w.push = [0.08 * ang.cos(), 0.08 * ang.sin(), 0.0];
                    w.push_ticks = 3;
                }
                SyntheticKind::Slip => {
                    let ang: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
                    w.push = [0.015 * ang.cos(), 0.015 * ang.sin(), -0.01];
                    w.push_ticks = 15;
                }
                SyntheticKind::Benign => {
                    w.obj[0] += 0.01;
                }
                SyntheticKind::Nominal => {}
            }
        }
        let a = chunk[t % cfg.chunk_len.max(1)].clone();
        w.step(&a);
        last_a = a.clone();
        actions.push(a);
    }
    let (label, success, failure_tick) = match kind {
        SyntheticKind::Nominal => (TrajectoryLabel::Nominal, true, None),
        SyntheticKind::Kick => (
            TrajectoryLabel::Perturbed {
                family: "object_impulse".into(),
                severity: "high".into(),
                onset_tick: event,
                benign: false,
            },
            false,
            Some(event + 12),
        ),
        SyntheticKind::Slip => (
            TrajectoryLabel::NaturalFailure { onset_tick: None },
            false,
            Some(event + 20),
        ),
        SyntheticKind::Benign => (
            TrajectoryLabel::Perturbed {
                family: "small_displacement".into(),
                severity: "benign".into(),
                onset_tick: event,
                benign: true,
            },
            true,
            None,
        ),
    };
    Trajectory {
        task: "synthetic_pick".into(),
        kitchen_seed: 0,
        episode_seed: seed,
        observations,
        actions,
        chunk_starts,
        success,
        label,
        failure_tick,
        off_label_ticks: Vec::new(),
        success_tick: None,
    }
}

/// `n` episodes of each listed kind, seeds `seed0 + i`.
pub fn dataset(
    cfg: &SyntheticConfig,
    counts: &[(SyntheticKind, usize)],
    seed0: u64,
) -> Vec<Trajectory> {
    let mut out = Vec::new();
    let mut s = seed0;
    for &(kind, n) in counts {
        for _ in 0..n {
            out.push(generate(cfg, kind, s));
            s += 1;
        }
    }
    out
}
