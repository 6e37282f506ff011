//! Base-command labels for the ticks whose fingers touch a fixture.
//!
//! While the hand holds a door or drawer handle, a knob, or pushes on a door panel, the arm's
//! servos and the fixture hold the base as much as its own servos do: the expert's base
//! commands there (corrections toward a stance the base cannot reach, a turn the arm turns
//! the other way) say little about where the base goes. Measured on the door routines
//! (README, "What holds the base"): summed over eight kitchens the expert commands −47.7
//! rad/s × ticks of yaw while going round a door with the handle still between its fingers,
//! and the base turns +1.5. A flow model that sums the base channels over the chunk (where
//! the base will be, the anchors' paths) then learns a path the base never took.
//! [`held_base_labels`] replaces those ticks' base channels with the base's own motion over
//! the tick, from the odometry of the next observation, in the commands' units.

use checkvla_obs::{action, EntityKind, Observation, Trajectory};

/// Whether the fingers touch something other than a held object at this observation: the
/// touch force exceeds `min_force_n` and no visible object is held.
fn touches_fixture(o: &Observation, min_force_n: f32) -> bool {
    o.proprio.grip_force_n > min_force_n
        && !o
            .entities
            .iter()
            .any(|e| e.kind == EntityKind::Object && e.in_gripper)
}

/// The base's own motion from observation `a` to `b` (one tick), as base commands (channels
/// 0-2 in [−1, 1]): the odometry displacement in `a`'s base frame over the control period.
pub fn odometry_command(a: &Observation, b: &Observation) -> [f32; 3] {
    let (p, q) = (a.proprio.base_odom, b.proprio.base_odom);
    let (s, c) = p[2].sin_cos();
    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
    let fwd = c * dx + s * dy;
    let lat = -s * dx + c * dy;
    let dyaw = crate::encode::wrap_angle(q[2] - p[2]);
    let v = action::BASE_LIN_MPS * action::DT_S;
    [
        (fwd / v).clamp(-1.0, 1.0),
        (lat / v).clamp(-1.0, 1.0),
        (dyaw / (action::BASE_YAW_RADPS * action::DT_S)).clamp(-1.0, 1.0),
    ]
}

/// What [`held_base_labels`] changed in one trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RelabelStats {
    /// ticks with an action and a next observation
    pub ticks: usize,
    /// ticks whose base channels were replaced
    pub relabeled: usize,
    /// summed |new − old| of the replaced ticks, per base channel
    pub abs_change: [f64; 3],
}

impl RelabelStats {
    pub fn add(&mut self, o: &RelabelStats) {
        self.ticks += o.ticks;
        self.relabeled += o.relabeled;
        for k in 0..3 {
            self.abs_change[k] += o.abs_change[k];
        }
    }
}

/// The trajectory's actions with the base channels (0-2) of every on-label tick t whose
/// fingers touch a fixture at t or t + 1 (force above `min_force_n`, no object held)
/// replaced by [`odometry_command`] from t to t + 1. Other channels and ticks, off-label ticks
/// (their executed action was another) and the last action (no next observation) stay as
/// recorded. `min_force_n` must be positive.
pub fn held_base_labels(d: &Trajectory, min_force_n: f32) -> (Vec<Vec<f32>>, RelabelStats) {
    let mut out = d.actions.clone();
    let n = d.actions.len().min(d.observations.len());
    let mut st = RelabelStats {
        ticks: n.saturating_sub(1),
        ..Default::default()
    };
    let pairs = d.observations[..n].windows(2);
    for (t, (row, ab)) in out.iter_mut().zip(pairs).enumerate() {
        let (a, b) = (&ab[0], &ab[1]);
        if d.off_label_ticks.binary_search(&(t as u64)).is_ok()
            || !(touches_fixture(a, min_force_n) || touches_fixture(b, min_force_n))
        {
            continue;
        }
        let cmd = odometry_command(a, b);
        for ((r, c), g) in row.iter_mut().zip(cmd).zip(&mut st.abs_change) {
            *g += (c - *r).abs() as f64;
            *r = c;
        }
        st.relabeled += 1;
    }
    (out, st)
}

#[cfg(test)]
mod tests {
    use super::*;
    use checkvla_obs::{Entity, Proprio};

    fn obs(odom: [f32; 3], force: f32, held: bool) -> Observation {
        let mut e = Entity::head_object("apple", [0.5, 0.0, 1.0], [0.04; 3]);
        e.in_gripper = held;
        Observation {
            proprio: Proprio {
                base_odom: odom,
                grip_force_n: force,
                ..Default::default()
            },
            entities: vec![e],
            ..Default::default()
        }
    }

    #[test]
    fn odometry_commands_are_the_base_frame_motion_in_command_units() {
        // facing +y, 2.5 cm along +y and 1 cm along −x in 0.1 s: half speed forward, a fifth
        // of full speed to the left; 0.05 rad is half the full yaw rate
        let a = obs([1.0, 2.0, std::f32::consts::FRAC_PI_2], 0.0, false);
        let b = obs(
            [0.99, 2.025, std::f32::consts::FRAC_PI_2 + 0.05],
            0.0,
            false,
        );
        let c = odometry_command(&a, &b);
        assert!((c[0] - 0.5).abs() < 1e-4, "{c:?}");
        assert!((c[1] - 0.2).abs() < 1e-4, "{c:?}");
        assert!((c[2] - 0.5).abs() < 1e-4, "{c:?}");
        // a turn across ±π is the short way round
        let a = obs([0.0, 0.0, 3.1], 0.0, false);
        let b = obs([0.0, 0.0, -3.1], 0.0, false);
        let c = odometry_command(&a, &b);
        assert!(
            (c[2] - (std::f32::consts::TAU - 6.2) / 0.1).abs() < 1e-3,
            "{c:?}"
        );
    }

    #[test]
    fn only_ticks_touching_a_fixture_on_label_get_the_bases_own_motion() {
        // the base stands still throughout, the recorded commands turn it at 0.7
        let touch = [false, true, false, false, true, true, false];
        let held = [false, false, false, false, false, true, false];
        let observations: Vec<Observation> = (0..7)
            .map(|t| obs([0.0, 0.0, 0.0], if touch[t] { 2.0 } else { 0.1 }, held[t]))
            .collect();
        let actions = vec![vec![0.1, 0.0, 0.7, 0.3, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0]; 7];
        let mut d = Trajectory::successful("t", 0, 0, observations, actions.clone());
        d.off_label_ticks = vec![3];
        let (new, st) = held_base_labels(&d, 1.0);
        // tick 0 (touch at 1), 1 (touch at 1); 3 is off-label; 4 (touch at 4; 5 holds an
        // object); 5 only holds an object and 6 has no next observation
        let changed: Vec<usize> = (0..7).filter(|&t| new[t] != actions[t]).collect();
        assert_eq!(changed, vec![0, 1, 4]);
        for &t in &changed {
            assert_eq!(&new[t][..3], &[0.0, 0.0, 0.0]);
            assert_eq!(&new[t][3..], &actions[t][3..]);
        }
        assert_eq!(st.ticks, 6);
        assert_eq!(st.relabeled, 3);
        assert!((st.abs_change[2] - 2.1).abs() < 1e-6 && (st.abs_change[0] - 0.3).abs() < 1e-6);
    }
}
