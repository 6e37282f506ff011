//! Risk-head supervision labels from a recorded `Trajectory`: the episode class (for the
//! 2 : 1 : 1 training mix), whether it is a positive, its onset τ_on and its failure tick.
//! The same rule serves training and metrics. It reads labels; it does not detect events.
//!
//! # The onset rule
//! * An episode is a **positive** iff it failed (`success == false`). Nominal successes and
//!   perturbed episodes that still succeeded (benign deviations, by outcome) are negatives
//!   throughout, whatever their `benign` flag says.
//! * `Perturbed { onset_tick, .. }` that failed: τ_on = the annotated physics-level onset.
//! * `NaturalFailure { onset_tick: Some(t) }`: τ_on = t. The recorder fills it from task events
//!   (the first of: grasp lost, a satisfied subgoal regressed, an object leaving its region)
//!   preceding the failure.
//! * Fallback, `NaturalFailure { onset_tick: None }` or any other failed episode without an
//!   onset: τ_on = failure_tick − `natural_failure_lead_ticks` (saturating at 0), where a
//!   missing failure_tick means the episode's last tick.
//! * τ_on is clipped below the failure tick; supervision stops at the failure tick (steps
//!   τ ≥ failure are masked), and the positive window is [τ_on, min(τ_on + Δ, failure − 1)].

use checkvla_obs::{Trajectory, TrajectoryLabel};
use serde::{Deserialize, Serialize};

/// Training pools of the risk-head mix (nominal : natural : perturbed = 2 : 1 : 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeClass {
    /// `TrajectoryLabel::Nominal` (successes and any unperturbed failures so labelled).
    Nominal,
    /// `TrajectoryLabel::NaturalFailure`.
    NaturalFailure,
    /// `TrajectoryLabel::Perturbed`, benign or not.
    Perturbed,
}

/// Parameters of the onset rule (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnsetRule {
    /// Lead of the fallback onset before the failure tick, in ticks (ours: 20 = Δ).
    pub natural_failure_lead_ticks: u64,
    /// Δ: length of the positive window after τ_on, in ticks (paper: 20).
    pub window_ticks: u64,
}

impl Default for OnsetRule {
    fn default() -> Self {
        OnsetRule {
            natural_failure_lead_ticks: 20,
            window_ticks: 20,
        }
    }
}

/// What the risk head is told about one episode. Steps are indices into the trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SupervisionLabel {
    pub class: EpisodeClass,
    pub positive: bool,
    /// τ_on for positives.
    pub onset: Option<usize>,
    /// First masked step (the failure tick, or the episode length).
    pub supervised_until: usize,
}

impl SupervisionLabel {
    /// The positive window [τ_on, min(τ_on + Δ, failure − 1)] as a step range, if any.
    pub fn positive_window(&self, rule: &OnsetRule) -> Option<std::ops::Range<usize>> {
        let on = self.onset?;
        let end = (on + rule.window_ticks as usize + 1).min(self.supervised_until);
        (self.positive && end > on).then_some(on..end)
    }

    /// Steps supervised as negatives: before τ_on for positives, all supervised steps otherwise.
    pub fn negative_steps(&self) -> std::ops::Range<usize> {
        match (self.positive, self.onset) {
            (true, Some(on)) => 0..on,
            _ => 0..self.supervised_until,
        }
    }
}

impl OnsetRule {
    /// Applies the rule to a trajectory of `observations.len()` steps.
    pub fn label(&self, traj: &Trajectory) -> SupervisionLabel {
        let len = traj.observations.len();
        let class = match traj.label {
            TrajectoryLabel::Nominal => EpisodeClass::Nominal,
            TrajectoryLabel::NaturalFailure { .. } => EpisodeClass::NaturalFailure,
            TrajectoryLabel::Perturbed { .. } => EpisodeClass::Perturbed,
        };
        if traj.success {
            return SupervisionLabel {
                class,
                positive: false,
                onset: None,
                supervised_until: len,
            };
        }
        let fail = traj
            .failure_tick
            .map_or(len, |f| (f as usize).min(len))
            .max(1);
        let annotated = match traj.label {
            TrajectoryLabel::Perturbed { onset_tick, .. } => Some(onset_tick),
            TrajectoryLabel::NaturalFailure { onset_tick } => onset_tick,
            TrajectoryLabel::Nominal => None,
        };
        let onset = annotated
            .map(|t| t as usize)
            .unwrap_or_else(|| fail.saturating_sub(self.natural_failure_lead_ticks as usize))
            .min(fail - 1);
        SupervisionLabel {
            class,
            positive: true,
            onset: Some(onset),
            supervised_until: fail,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use checkvla_obs::Observation;

    fn traj(
        label: TrajectoryLabel,
        success: bool,
        failure_tick: Option<u64>,
        len: usize,
    ) -> Trajectory {
        let o = Observation::default();
        Trajectory {
            task: "t".into(),
            kitchen_seed: 0,
            episode_seed: 0,
            observations: vec![o; len],
            actions: vec![vec![0.0; 10]; len],
            chunk_starts: vec![0],
            success,
            label,
            failure_tick,
            off_label_ticks: Vec::new(),
            success_tick: None,
        }
    }

    fn perturbed(onset_tick: u64, benign: bool) -> TrajectoryLabel {
        TrajectoryLabel::Perturbed {
            family: "impulse".into(),
            severity: "high".into(),
            onset_tick,
            benign,
        }
    }

    #[test]
    fn successes_and_benign_deviations_are_negatives_throughout() {
        let r = OnsetRule::default();
        for t in [
            traj(TrajectoryLabel::Nominal, true, None, 50),
            traj(perturbed(10, true), true, None, 50),
            traj(perturbed(10, false), true, None, 50),
        ] {
            let l = r.label(&t);
            assert!(!l.positive);
            assert_eq!(l.positive_window(&r), None);
            assert_eq!(l.negative_steps(), 0..50);
        }
    }

    #[test]
    fn failed_perturbations_use_the_annotated_onset_and_stop_at_the_failure() {
        let r = OnsetRule::default();
        let l = r.label(&traj(perturbed(30, false), false, Some(40), 100));
        assert!(l.positive);
        assert_eq!(l.onset, Some(30));
        assert_eq!(l.positive_window(&r), Some(30..40));
        assert_eq!(l.negative_steps(), 0..30);
        let l = r.label(&traj(perturbed(10, false), false, Some(90), 100));
        assert_eq!(l.positive_window(&r), Some(10..31));
    }

    #[test]
    fn natural_failures_use_the_recorded_event_or_fall_back_to_a_fixed_lead() {
        let r = OnsetRule::default();
        let l = r.label(&traj(
            TrajectoryLabel::NaturalFailure {
                onset_tick: Some(12),
            },
            false,
            Some(60),
            80,
        ));
        assert_eq!(l.onset, Some(12));
        let l = r.label(&traj(
            TrajectoryLabel::NaturalFailure { onset_tick: None },
            false,
            Some(60),
            80,
        ));
        assert_eq!(l.onset, Some(40));
        assert_eq!(l.supervised_until, 60);
        // no failure tick: the episode end; a lead longer than the episode saturates at 0
        let l = r.label(&traj(
            TrajectoryLabel::NaturalFailure { onset_tick: None },
            false,
            None,
            15,
        ));
        assert_eq!((l.onset, l.supervised_until), (Some(0), 15));
        // an onset at or after the failure is clipped below it
        let l = r.label(&traj(
            TrajectoryLabel::NaturalFailure {
                onset_tick: Some(70),
            },
            false,
            Some(60),
            80,
        ));
        assert_eq!(l.onset, Some(59));
    }
}
