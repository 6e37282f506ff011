//! Stage one of the write filter: delay-confirmed local minima of the mean joint-space
//! displacement. Non-learned and stateful over one episode; it knows nothing about features.
//!
//! Definitions (one call of [`PauseDetector::push`] per received observation, at tick t):
//! * per-step displacement `d_t = ||q_t − q_{t−1}||₂`, defined from the second observation on;
//! * mean displacement `Δq̄_t = (1/w_s) Σ_{j=t−w_s+1..t} d_j`, defined once `w_s`
//!   displacements exist (from the `(w_s+1)`-th observation on);
//! * tick `c` is a pause candidate iff `Δq̄_{c−1}` and `Δq̄_c` are defined,
//!   `Δq̄_c < Δq̄_{c−1}` (strict descent into c) and `Δq̄_{c+i} ≥ Δq̄_c` for `i = 1..=D`
//!   (D = confirm delay). It is reported at tick `c + D`, when the last of these is observed.
//!   On a plateau (robot at rest) only the plateau's first tick qualifies.
//!
//! There is no absolute pause threshold (none in the paper): sensor noise during motion also
//! yields minima, and stage two (gap, similarity) is what thins them out.

use std::collections::VecDeque;

use crate::MemoryError;

/// `‖q − prev‖₂`, the per-step joint displacement d_t.
fn displacement(q: &[f32], prev: &[f32]) -> f32 {
    q.iter()
        .zip(prev)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f32>()
        .sqrt()
}

/// Streaming pause-candidate detector over joint positions.
#[derive(Clone, Debug)]
pub struct PauseDetector {
    pause_window_ticks: usize,
    confirm_delay_ticks: usize,
    joint_dim: Option<usize>,
    prev_q: Vec<f32>,
    /// Last `w_s` per-step displacements.
    displacements: VecDeque<f32>,
    /// `(tick, Δq̄)` for the last `D + 2` observations (`None` while undefined).
    history: VecDeque<(u64, Option<f32>)>,
}

impl PauseDetector {
    pub fn new(pause_window_ticks: usize, confirm_delay_ticks: usize) -> Self {
        Self {
            pause_window_ticks: pause_window_ticks.max(1),
            confirm_delay_ticks: confirm_delay_ticks.max(1),
            joint_dim: None,
            prev_q: Vec::new(),
            displacements: VecDeque::new(),
            history: VecDeque::new(),
        }
    }

    /// Forgets the episode (joint dimension included).
    pub fn reset(&mut self) {
        self.joint_dim = None;
        self.prev_q.clear();
        self.displacements.clear();
        self.history.clear();
    }

    /// Latest mean displacement Δq̄_t, if defined.
    pub fn mean_displacement(&self) -> Option<f32> {
        self.history.back().and_then(|&(_, v)| v)
    }

    /// Whether the observation `q` about to be pushed could ever be reported as a candidate:
    /// its Δq̄ must be defined and strictly below the previous one (the descent into `c` is
    /// known at `c`; only the confirmation needs the next D ticks). Computed with the same
    /// arithmetic as [`PauseDetector::push`], so a later candidate is always among the ticks
    /// for which this said yes. Does not change the state.
    pub fn may_become_candidate(&self, q: &[f32]) -> bool {
        if self.joint_dim != Some(q.len()) {
            return false;
        }
        let Some(prev) = self.mean_displacement() else {
            return false;
        };
        let w = self.pause_window_ticks;
        if self.displacements.len() + 1 < w {
            return false;
        }
        let d = displacement(q, &self.prev_q);
        let skip = (self.displacements.len() + 1).saturating_sub(w);
        let mean = self
            .displacements
            .iter()
            .skip(skip)
            .copied()
            .chain(std::iter::once(d))
            .sum::<f32>()
            / w as f32;
        mean < prev
    }

    /// Feeds `q_t`; returns the tick of a pause candidate confirmed by this observation.
    pub fn push(&mut self, tick: u64, q: &[f32]) -> Result<Option<u64>, MemoryError> {
        match self.joint_dim {
            Some(n) if n != q.len() => {
                return Err(MemoryError::JointDim {
                    expected: n,
                    got: q.len(),
                })
            }
            _ => {}
        }
        if q.iter().any(|x| !x.is_finite()) {
            return Err(MemoryError::NonFinite {
                what: "joint positions",
                tick,
            });
        }
        if self.joint_dim.is_some() {
            let d = displacement(q, &self.prev_q);
            self.displacements.push_back(d);
            if self.displacements.len() > self.pause_window_ticks {
                self.displacements.pop_front();
            }
        }
        self.joint_dim = Some(q.len());
        self.prev_q.clear();
        self.prev_q.extend_from_slice(q);

        let mean = (self.displacements.len() == self.pause_window_ticks)
            .then(|| self.displacements.iter().sum::<f32>() / self.pause_window_ticks as f32);
        self.history.push_back((tick, mean));
        if self.history.len() > self.confirm_delay_ticks + 2 {
            self.history.pop_front();
        }
        if self.history.len() < self.confirm_delay_ticks + 2 {
            return Ok(None);
        }
        let (Some(before), (c_tick, Some(at_c))) = (self.history[0].1, self.history[1]) else {
            return Ok(None);
        };
        let confirmed = at_c < before
            && self
                .history
                .iter()
                .skip(2)
                .all(|&(_, v)| v.is_some_and(|v| v >= at_c));
        Ok(confirmed.then_some(c_tick))
    }
}
