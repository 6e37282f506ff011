//! The paper's evaluation metrics (supplementary "Metric Definitions") over plain
//! per-episode records. Every function returns `None` when the set its equation
//! divides by is empty; times are 0-based control steps (10 Hz ticks).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::binomial::{clopper_pearson, Interval};
use crate::summary::Summary;

/// Level of the exact intervals attached to every [`Rate`].
pub const RATE_CONFIDENCE: f64 = 0.95;

/// A proportion count/total with its exact (Clopper-Pearson, 95 %) interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub count: u64,
    pub total: u64,
    /// count / total.
    pub rate: f64,
    /// Clopper-Pearson interval at [`RATE_CONFIDENCE`].
    pub interval: Interval,
}

impl Rate {
    /// `None` when `total` is 0 or `count > total`.
    pub fn new(count: u64, total: u64) -> Option<Rate> {
        let interval = clopper_pearson(count, total, RATE_CONFIDENCE).ok()?;
        Some(Rate {
            count,
            total,
            rate: count as f64 / total as f64,
            interval,
        })
    }
}

/// A shadow-mode episode (the monitor runs but never intervenes), for episode FWER.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NominalEpisode {
    #[serde(default)]
    pub id: String,
    /// T_i: number of monitored control steps (valid steps are 0..T_i).
    pub horizon_steps: u64,
    /// Whether the episode succeeds under nominal execution (membership of 𝒩).
    pub nominal_success: bool,
    /// t_i* = first step with r_t > δ_t, `None` when no alarm (t* = ∞).
    pub first_alarm_step: Option<u64>,
}

/// Episode FWER, Eq. (supp_fwer):
/// FWER = |𝒩|⁻¹ Σ_{i∈𝒩} 1[∃ t < T_i : r_{i,t} > δ_{i,t}] = |𝒩|⁻¹ Σ 1(t_i* < T_i),
/// over the episodes with `nominal_success` (others are ignored), with an exact
/// Clopper-Pearson interval. An alarm recorded at or past the horizon is outside the
/// episode and not counted. `None` when 𝒩 is empty.
pub fn episode_fwer(episodes: &[NominalEpisode]) -> Option<Rate> {
    let nominal = episodes.iter().filter(|e| e.nominal_success);
    let (mut alarmed, mut total) = (0u64, 0u64);
    for e in nominal {
        total += 1;
        if e.first_alarm_step.is_some_and(|t| t < e.horizon_steps) {
            alarmed += 1;
        }
    }
    Rate::new(alarmed, total)
}

/// A disrupted reference episode i ∈ 𝓕 (fails without intervention).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DisruptedEpisode {
    #[serde(default)]
    pub id: String,
    /// τ_on,i: annotated onset of the observable deviation.
    pub onset_step: u64,
    /// τ_irrev,i: earliest step after which no tested suffix repair restores success
    /// (operational, from repair outcomes).
    pub irreversible_step: u64,
    /// t_i*: first alarm, `None` for a miss.
    pub first_alarm_step: Option<u64>,
    /// d_lat,i: deployment latency charged to the alarm, in control steps.
    pub d_lat_steps: u64,
}

impl DisruptedEpisode {
    /// Timely iff τ_on ≤ t* and t* + d_lat < τ_irrev (the indicator of Eq. supp_timely_recall).
    pub fn is_timely(&self) -> bool {
        self.first_alarm_step.is_some_and(|t| {
            self.onset_step <= t && t.saturating_add(self.d_lat_steps) < self.irreversible_step
        })
    }

    /// Premature iff t* < τ_on.
    pub fn is_premature(&self) -> bool {
        self.first_alarm_step.is_some_and(|t| t < self.onset_step)
    }

    /// Effective lead ℓ_i = τ_irrev − (t* + d_lat), Eq. (supp_effective_lead), in steps;
    /// defined for any alarm (negative for late ones), `None` for a miss.
    pub fn effective_lead_steps(&self) -> Option<i64> {
        self.first_alarm_step
            .map(|t| self.irreversible_step as i64 - (t as i64 + self.d_lat_steps as i64))
    }
}

/// Timely recall, Eq. (supp_timely_recall):
/// |𝓕|⁻¹ Σ_{i∈𝓕} 1[τ_on,i ≤ t_i*, t_i* + d_lat,i < τ_irrev,i]; premature, late and
/// missed alarms count as failures. `None` when 𝓕 is empty.
pub fn timely_recall(episodes: &[DisruptedEpisode]) -> Option<Rate> {
    let timely = episodes.iter().filter(|e| e.is_timely()).count() as u64;
    Rate::new(timely, episodes.len() as u64)
}

/// Median and IQR (type-7, in [`Summary`]) of the effective lead ℓ_i among timely
/// alarms only. `None` when no alarm is timely.
pub fn effective_lead(episodes: &[DisruptedEpisode]) -> Option<Summary> {
    let leads: Vec<f64> = episodes
        .iter()
        .filter(|e| e.is_timely())
        .filter_map(|e| e.effective_lead_steps())
        .map(|l| l as f64)
        .collect();
    Summary::of(&leads)
}

/// Premature-alarm frequency |𝓕|⁻¹ Σ_i 1(t_i* < τ_on,i). `None` when 𝓕 is empty.
pub fn premature_alarm_frequency(episodes: &[DisruptedEpisode]) -> Option<Rate> {
    let premature = episodes.iter().filter(|e| e.is_premature()).count() as u64;
    Rate::new(premature, episodes.len() as u64)
}

/// How the first alarms of 𝓕 split: the four classes are disjoint and sum to `total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct AlarmBreakdown {
    pub total: u64,
    pub timely: u64,
    /// t* < τ_on.
    pub premature: u64,
    /// τ_on ≤ t* but t* + d_lat ≥ τ_irrev.
    pub late: u64,
    /// No alarm.
    pub missed: u64,
}

/// Classifies every disrupted episode's first alarm (empty input gives all zeros).
pub fn alarm_breakdown(episodes: &[DisruptedEpisode]) -> AlarmBreakdown {
    let mut b = AlarmBreakdown {
        total: episodes.len() as u64,
        ..Default::default()
    };
    for e in episodes {
        if e.first_alarm_step.is_none() {
            b.missed += 1;
        } else if e.is_premature() {
            b.premature += 1;
        } else if e.is_timely() {
            b.timely += 1;
        } else {
            b.late += 1;
        }
    }
    b
}

/// Paired counterfactual outcome from one stored trigger snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedOutcome {
    #[serde(default)]
    pub id: String,
    /// y_i⁰: success under the reference continuation.
    pub reference_success: bool,
    /// y_iᵐ: success under repair method m (one repair, later triggers disabled).
    pub method_success: bool,
}

/// Rescue(m), Eq. (supp_rescue): Σ 1[y⁰ = 0 ∧ yᵐ = 1] / Σ 1[y⁰ = 0].
/// `None` when no reference continuation failed.
pub fn rescue(outcomes: &[PairedOutcome]) -> Option<Rate> {
    let base: Vec<_> = outcomes.iter().filter(|o| !o.reference_success).collect();
    Rate::new(
        base.iter().filter(|o| o.method_success).count() as u64,
        base.len() as u64,
    )
}

/// Harm(m), Eq. (supp_harm): Σ 1[y⁰ = 1 ∧ yᵐ = 0] / Σ 1[y⁰ = 1].
/// `None` when no reference continuation succeeded.
pub fn harm(outcomes: &[PairedOutcome]) -> Option<Rate> {
    let base: Vec<_> = outcomes.iter().filter(|o| o.reference_success).collect();
    Rate::new(
        base.iter().filter(|o| !o.method_success).count() as u64,
        base.len() as u64,
    )
}

/// Switch discontinuity ‖a_new,d_lat − a_old,j+d_lat‖₂ between the first deployed
/// new action and the old action it replaces. `None` on length mismatch, empty
/// vectors or non-finite entries.
pub fn switch_jump(a_new: &[f64], a_old: &[f64]) -> Option<f64> {
    if a_new.len() != a_old.len() || a_new.is_empty() {
        return None;
    }
    let s: f64 = a_new
        .iter()
        .zip(a_old)
        .map(|(n, o)| (n - o) * (n - o))
        .sum();
    s.is_finite().then(|| s.sqrt())
}

/// Distribution of switch jumps (non-finite entries skipped). `None` when empty.
pub fn switch_jump_summary(jumps: &[f64]) -> Option<Summary> {
    Summary::of(jumps)
}

/// A closed-loop episode outcome (full loop, re-intervention enabled).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopEpisode {
    #[serde(default)]
    pub id: String,
    pub task: String,
    /// Whether a physical perturbation was injected.
    pub perturbed: bool,
    pub success: bool,
    /// Policy invocations in the episode (regular chunk calls plus rewrites).
    pub policy_calls: u64,
}

/// Success rate over all given episodes. `None` when empty.
pub fn success_rate(episodes: &[ClosedLoopEpisode]) -> Option<Rate> {
    Rate::new(
        episodes.iter().filter(|e| e.success).count() as u64,
        episodes.len() as u64,
    )
}

/// Perturbed success: success rate over the `perturbed` episodes only. `None` when none.
pub fn perturbed_success(episodes: &[ClosedLoopEpisode]) -> Option<Rate> {
    let p: Vec<ClosedLoopEpisode> = episodes.iter().filter(|e| e.perturbed).cloned().collect();
    success_rate(&p)
}

/// Task-count-weighted success: the mean over tasks of each task's success rate
/// (the paper's "Average" column). `None` when empty.
pub fn task_weighted_success(episodes: &[ClosedLoopEpisode]) -> Option<f64> {
    let mut per_task: BTreeMap<&str, (u64, u64)> = BTreeMap::new();
    for e in episodes {
        let entry = per_task.entry(e.task.as_str()).or_default();
        entry.0 += e.success as u64;
        entry.1 += 1;
    }
    if per_task.is_empty() {
        return None;
    }
    let sum: f64 = per_task.values().map(|(s, n)| *s as f64 / *n as f64).sum();
    Some(sum / per_task.len() as f64)
}

/// Policy invocations per episode (mean, median, quartiles). `None` when empty.
pub fn policy_calls_per_episode(episodes: &[ClosedLoopEpisode]) -> Option<Summary> {
    let calls: Vec<f64> = episodes.iter().map(|e| e.policy_calls as f64).collect();
    Summary::of(&calls)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nominal(h: u64, ok: bool, alarm: Option<u64>) -> NominalEpisode {
        NominalEpisode {
            id: String::new(),
            horizon_steps: h,
            nominal_success: ok,
            first_alarm_step: alarm,
        }
    }

    fn disrupted(on: u64, irrev: u64, alarm: Option<u64>, d: u64) -> DisruptedEpisode {
        DisruptedEpisode {
            id: String::new(),
            onset_step: on,
            irreversible_step: irrev,
            first_alarm_step: alarm,
            d_lat_steps: d,
        }
    }

    #[test]
    fn episode_fwer_counts_first_alarms_on_nominal_successes_only() {
        let eps = [
            nominal(100, true, Some(10)),
            nominal(100, true, None),
            nominal(100, true, None),
            nominal(100, true, Some(150)), // outside the horizon
            nominal(100, false, Some(3)),  // not in 𝒩
        ];
        let f = episode_fwer(&eps).unwrap();
        assert_eq!((f.count, f.total), (1, 4));
        assert!((f.rate - 0.25).abs() < 1e-12);
        assert!(f.interval.lo < 0.25 && f.interval.hi > 0.25);
        assert!(episode_fwer(&[]).is_none());
        assert!(episode_fwer(&[nominal(5, false, None)]).is_none());
    }

    #[test]
    fn timely_recall_and_lead_follow_the_onset_and_irreversibility_window() {
        let eps = [
            disrupted(20, 60, Some(30), 3), // timely, lead 27
            disrupted(20, 60, Some(56), 3), // timely, lead 1
            disrupted(20, 60, Some(57), 3), // late: 57 + 3 = 60 not < 60
            disrupted(20, 60, Some(19), 3), // premature
            disrupted(20, 60, None, 3),     // missed
            disrupted(20, 60, Some(20), 3), // timely at onset, lead 37
        ];
        let r = timely_recall(&eps).unwrap();
        assert_eq!((r.count, r.total), (3, 6));
        let lead = effective_lead(&eps).unwrap();
        assert_eq!(
            (lead.n, lead.median, lead.min, lead.max),
            (3, 27.0, 1.0, 37.0)
        );
        assert_eq!(lead.iqr, 18.0);
        let p = premature_alarm_frequency(&eps).unwrap();
        assert_eq!((p.count, p.total), (1, 6));
        let b = alarm_breakdown(&eps);
        assert_eq!(
            (b.timely, b.premature, b.late, b.missed, b.total),
            (3, 1, 1, 1, 6)
        );
        assert_eq!(eps[2].effective_lead_steps(), Some(0));
        assert!(timely_recall(&[]).is_none() && effective_lead(&[]).is_none());
        assert!(premature_alarm_frequency(&[]).is_none());
        assert!(effective_lead(&eps[3..5]).is_none());
    }

    #[test]
    fn rescue_and_harm_condition_on_the_reference_outcome() {
        let o = |r: bool, m: bool| PairedOutcome {
            id: String::new(),
            reference_success: r,
            method_success: m,
        };
        let outcomes = [
            o(false, true),
            o(false, false),
            o(false, true),
            o(true, true),
            o(true, false),
        ];
        let r = rescue(&outcomes).unwrap();
        assert_eq!((r.count, r.total), (2, 3));
        let h = harm(&outcomes).unwrap();
        assert_eq!((h.count, h.total), (1, 2));
        assert!(rescue(&[o(true, true)]).is_none());
        assert!(harm(&[o(false, true)]).is_none());
    }

    #[test]
    fn switch_jump_is_the_euclidean_norm_of_the_action_change() {
        assert_eq!(switch_jump(&[3.0, 0.0], &[0.0, 4.0]), Some(5.0));
        assert_eq!(switch_jump(&[1.0], &[1.0, 2.0]), None);
        assert_eq!(switch_jump(&[], &[]), None);
        let s = switch_jump_summary(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(s.median, 2.0);
        assert!(switch_jump_summary(&[]).is_none());
    }

    #[test]
    fn closed_loop_metrics_split_perturbed_and_weight_tasks_equally() {
        let e = |task: &str, perturbed: bool, success: bool, calls: u64| ClosedLoopEpisode {
            id: String::new(),
            task: task.into(),
            perturbed,
            success,
            policy_calls: calls,
        };
        let eps = [
            e("a", true, true, 9),
            e("a", true, false, 11),
            e("a", false, true, 8),
            e("b", false, false, 12),
        ];
        let p = perturbed_success(&eps).unwrap();
        assert_eq!((p.count, p.total), (1, 2));
        assert_eq!(success_rate(&eps).unwrap().count, 2);
        // task a: 2/3, task b: 0/1 → (2/3 + 0)/2
        assert!((task_weighted_success(&eps).unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(policy_calls_per_episode(&eps).unwrap().mean, 10.0);
        assert!(perturbed_success(&eps[2..]).is_none());
        assert!(task_weighted_success(&[]).is_none() && policy_calls_per_episode(&[]).is_none());
    }

    #[test]
    fn records_round_trip_through_json() {
        let d = disrupted(1, 2, Some(1), 3);
        let s = serde_json::to_string(&d).unwrap();
        assert_eq!(serde_json::from_str::<DisruptedEpisode>(&s).unwrap(), d);
        let r = Rate::new(3, 50).unwrap();
        let s = serde_json::to_string(&r).unwrap();
        assert_eq!(serde_json::from_str::<Rate>(&s).unwrap(), r);
    }
}
