//! The prediction store: world-model predictions ẑ keyed by anchor t' and target
//! t' + ℓ (ℓ = 1..=k), each tagged with the action segment it was conditioned on,
//! plus the committed-action timeline that decides which targets may exist.
//! Bookkeeping only: it never runs the world model and never reads observations.
//!
//! # Semantics
//!
//! * Time is in control steps. The action executed at step τ is `ā_τ`; a prediction
//!   for target τ from anchor t' is conditioned on ā_{t'..τ−1} (main Eq. rollout), so
//!   it needs every action up to τ − 1 committed.
//! * The caller commits action segments with [`PredictionStore::commit_actions`]
//!   (inclusive step range, strictly increasing version). Segments must be contiguous.
//!   A segment that starts at or before the last committed step is a **rewrite**: the
//!   old actions from its start on are superseded, and every prediction for a target
//!   τ > start (i.e. conditioned on some superseded ā_{≥start}) is dropped. Targets
//!   τ ≤ start used only the executed prefix and stay valid.
//! * Every observation re-anchors: [`PredictionStore::insert_rollout`] stores the
//!   rollout from anchor t', **truncated** to targets τ ≤ committed_through + 1 (no
//!   prediction may cross into actions not yet committed, e.g. across a chunk
//!   boundary before the next chunk is committed). [`PredictionStore::allowed_targets`]
//!   tells the caller beforehand how far it may roll out.
//! * When more actions are committed, rollouts that were cut short become extendable:
//!   [`PredictionStore::pending_extensions`] lists them and
//!   [`PredictionStore::extend_rollout`] appends the new targets.
//! * [`PredictionStore::retrieve`] returns the prediction for step t from the latest
//!   anchor t' < t with t − t' ≤ k that holds a valid target t; after dropped
//!   observations the span grows, and beyond k there is no prediction (`None`).
//! * Each target carries the version of the segment holding ā_{τ−1}, the newest
//!   action it depends on (versions increase along the timeline).
//! * Memory is bounded: anchors older than the newest step minus k are dropped (they
//!   cannot serve any target ≥ now), and so are action segments that ended before it.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// A control step index.
pub type Step = u64;

/// Errors of the store (all recoverable; the store is unchanged when one is returned).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StoreError {
    #[error("span bound k must be at least 1")]
    ZeroSpanBound,
    #[error("action segment {start}..={end} is empty or reversed")]
    BadSegment { start: Step, end: Step },
    #[error("action version {version} is not newer than the latest committed version {latest}")]
    StaleVersion { version: u64, latest: u64 },
    #[error("action segment starting at {start} leaves a gap after the last committed step {committed_through}")]
    Gap {
        start: Step,
        committed_through: Step,
    },
    #[error("rollout of {given} predictions exceeds the span bound k = {k}")]
    TooManyPredictions { given: usize, k: usize },
    #[error("prediction has {got} features, the store holds {expected}")]
    FeatureDim { expected: usize, got: usize },
    #[error("prediction {index} has a non-finite feature")]
    NonFinite { index: usize },
    #[error("anchor {anchor} is older than the newest anchor {newest}")]
    AnchorInPast { anchor: Step, newest: Step },
    #[error("no rollout anchored at {0}")]
    UnknownAnchor(Step),
    #[error("extension of anchor {anchor} must start at target {expected}, got {got}")]
    NonContiguousExtension {
        anchor: Step,
        expected: Step,
        got: Step,
    },
}

/// A committed run of actions ā_start..=ā_end from one chunk version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActionSegment {
    pub start: Step,
    /// Inclusive.
    pub end: Step,
    pub version: u64,
}

#[derive(Debug, Clone, PartialEq)]
struct Target {
    z_hat: Vec<f32>,
    action_version: u64,
}

#[derive(Debug, Clone, PartialEq)]
struct Rollout {
    anchor: Step,
    /// `targets[i]` predicts step anchor + 1 + i; contiguous from span 1.
    targets: Vec<Target>,
}

/// A retrieved prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Retrieved<'a> {
    pub anchor: Step,
    pub target: Step,
    /// ℓ = target − anchor, in 1..=k.
    pub span: usize,
    /// Version of the segment holding ā_{target−1}.
    pub action_version: u64,
    /// ẑ_{target | anchor}.
    pub z_hat: &'a [f32],
}

/// What an insert or extension kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct InsertReport {
    /// Targets stored.
    pub accepted: usize,
    /// Targets refused because their conditioning actions are not committed.
    pub truncated: usize,
}

/// What a commit changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CommitReport {
    /// Whether the segment superseded committed actions.
    pub rewrite: bool,
    /// Predictions dropped because they were conditioned on superseded actions.
    pub invalidated: usize,
}

/// A rollout that may now be extended by targets `first_target..=last_target`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Extension {
    pub anchor: Step,
    pub first_target: Step,
    pub last_target: Step,
}

/// Predictions by (anchor, target) and the committed-action timeline (module docs).
#[derive(Debug, Clone)]
pub struct PredictionStore {
    k: usize,
    /// Contiguous, ascending in time and version.
    segments: VecDeque<ActionSegment>,
    /// Ascending anchors.
    rollouts: VecDeque<Rollout>,
    feature_dim: Option<usize>,
    now: Option<Step>,
    latest_version: Option<u64>,
}

impl PredictionStore {
    /// An empty store with span bound k ≥ 1.
    pub fn new(k: usize) -> Result<Self, StoreError> {
        if k == 0 {
            return Err(StoreError::ZeroSpanBound);
        }
        Ok(PredictionStore {
            k,
            segments: VecDeque::new(),
            rollouts: VecDeque::new(),
            feature_dim: None,
            now: None,
            latest_version: None,
        })
    }

    /// k.
    pub fn span_bound(&self) -> usize {
        self.k
    }

    /// Last committed action step, `None` before the first commit.
    pub fn committed_through(&self) -> Option<Step> {
        self.segments.back().map(|s| s.end)
    }

    /// Version of the committed action at `step`, if still held.
    pub fn version_at(&self, step: Step) -> Option<u64> {
        self.segments
            .iter()
            .rev()
            .find(|s| s.start <= step && step <= s.end)
            .map(|s| s.version)
    }

    /// The committed segments still held (bounded), oldest first.
    pub fn segments(&self) -> impl Iterator<Item = &ActionSegment> {
        self.segments.iter()
    }

    /// Commits ā_start..=ā_end under `version` (strictly greater than any earlier one).
    /// Starting at or before the last committed step rewrites: superseded actions and
    /// every prediction for a target > `start` are dropped. A gap is an error.
    pub fn commit_actions(
        &mut self,
        start: Step,
        end: Step,
        version: u64,
    ) -> Result<CommitReport, StoreError> {
        if end < start {
            return Err(StoreError::BadSegment { start, end });
        }
        if let Some(latest) = self.latest_version {
            if version <= latest {
                return Err(StoreError::StaleVersion { version, latest });
            }
        }
        let mut report = CommitReport::default();
        if let Some(ct) = self.committed_through() {
            if start > ct + 1 {
                return Err(StoreError::Gap {
                    start,
                    committed_through: ct,
                });
            }
            if start <= ct {
                report.rewrite = true;
                report.invalidated = self.invalidate_from_time(start);
            }
        }
        self.segments.push_back(ActionSegment {
            start,
            end,
            version,
        });
        self.latest_version = Some(version);
        Ok(report)
    }

    /// Targets an anchor may hold now: `anchor + 1 ..= min(anchor + k, committed_through + 1)`,
    /// or `None` when ā_anchor itself is not committed.
    pub fn allowed_targets(&self, anchor: Step) -> Option<(Step, Step)> {
        let ct = self.committed_through()?;
        let first = self.segments.front()?.start;
        if anchor > ct || anchor < first {
            return None;
        }
        Some((anchor + 1, (anchor + self.k as u64).min(ct + 1)))
    }

    fn check_predictions(&self, predictions: &[Vec<f32>]) -> Result<(), StoreError> {
        if predictions.len() > self.k {
            return Err(StoreError::TooManyPredictions {
                given: predictions.len(),
                k: self.k,
            });
        }
        let mut dim = self.feature_dim;
        for (i, z) in predictions.iter().enumerate() {
            match dim {
                Some(d) if d != z.len() => {
                    return Err(StoreError::FeatureDim {
                        expected: d,
                        got: z.len(),
                    })
                }
                _ => dim = Some(z.len()),
            }
            if z.iter().any(|v| !v.is_finite()) {
                return Err(StoreError::NonFinite { index: i });
            }
        }
        Ok(())
    }

    /// Builds targets `first..` from `predictions`, keeping only allowed ones.
    fn admit(
        &mut self,
        anchor: Step,
        first: Step,
        predictions: Vec<Vec<f32>>,
    ) -> (Vec<Target>, InsertReport) {
        let given = predictions.len();
        let last_allowed = self.allowed_targets(anchor).map(|(_, l)| l);
        let mut kept = Vec::new();
        for (i, z_hat) in predictions.into_iter().enumerate() {
            let target = first + i as u64;
            if last_allowed.is_none_or(|l| target > l) {
                break;
            }
            let Some(action_version) = self.version_at(target - 1) else {
                break;
            };
            if self.feature_dim.is_none() {
                self.feature_dim = Some(z_hat.len());
            }
            kept.push(Target {
                z_hat,
                action_version,
            });
        }
        let accepted = kept.len();
        (
            kept,
            InsertReport {
                accepted,
                truncated: given - accepted,
            },
        )
    }

    /// Re-anchors at `anchor` with predictions for targets anchor+1, anchor+2, …
    /// (at most k), keeping only those whose conditioning actions are committed.
    /// Replaces an existing rollout at the same anchor; anchors must not go back in time.
    /// An anchor whose targets are all refused is still recorded (it can be extended).
    pub fn insert_rollout(
        &mut self,
        anchor: Step,
        predictions: Vec<Vec<f32>>,
    ) -> Result<InsertReport, StoreError> {
        self.check_predictions(&predictions)?;
        if let Some(newest) = self.rollouts.back().map(|r| r.anchor) {
            if anchor < newest {
                return Err(StoreError::AnchorInPast { anchor, newest });
            }
        }
        self.advance_to(anchor);
        let (targets, report) = self.admit(anchor, anchor + 1, predictions);
        if self.rollouts.back().is_some_and(|r| r.anchor == anchor) {
            self.rollouts.pop_back();
        }
        self.rollouts.push_back(Rollout { anchor, targets });
        Ok(report)
    }

    /// Rollouts that the committed actions now allow to grow (ordered by anchor).
    pub fn pending_extensions(&self) -> Vec<Extension> {
        let now = self.now.unwrap_or(0);
        self.rollouts
            .iter()
            .filter_map(|r| {
                let (_, last) = self.allowed_targets(r.anchor)?;
                let next = r.anchor + 1 + r.targets.len() as u64;
                (next <= last && last >= now).then_some(Extension {
                    anchor: r.anchor,
                    first_target: next,
                    last_target: last,
                })
            })
            .collect()
    }

    /// Appends predictions for targets `first_target, first_target + 1, …` to the rollout
    /// at `anchor`; `first_target` must follow its last stored target. Targets beyond
    /// the commit horizon or the span bound are truncated.
    pub fn extend_rollout(
        &mut self,
        anchor: Step,
        first_target: Step,
        predictions: Vec<Vec<f32>>,
    ) -> Result<InsertReport, StoreError> {
        self.check_predictions(&predictions)?;
        let idx = self
            .rollouts
            .iter()
            .position(|r| r.anchor == anchor)
            .ok_or(StoreError::UnknownAnchor(anchor))?;
        let expected = anchor + 1 + self.rollouts[idx].targets.len() as u64;
        if first_target != expected {
            return Err(StoreError::NonContiguousExtension {
                anchor,
                expected,
                got: first_target,
            });
        }
        let (targets, report) = self.admit(anchor, first_target, predictions);
        self.rollouts[idx].targets.extend(targets);
        Ok(report)
    }

    /// The prediction for step `t` from the latest anchor t' < t with t − t' ≤ k that
    /// holds a valid target t, or `None`.
    pub fn retrieve(&self, t: Step) -> Option<Retrieved<'_>> {
        for r in self.rollouts.iter().rev() {
            if r.anchor >= t {
                continue;
            }
            let span = (t - r.anchor) as usize;
            if span > self.k {
                break;
            }
            if let Some(target) = r.targets.get(span - 1) {
                if self.version_at(t - 1) != Some(target.action_version) {
                    continue;
                }
                return Some(Retrieved {
                    anchor: r.anchor,
                    target: t,
                    span,
                    action_version: target.action_version,
                    z_hat: &target.z_hat,
                });
            }
        }
        None
    }

    /// Supersedes every action at steps ≥ `step`: drops predictions for targets > `step`
    /// and uncommits those actions. Returns the number of predictions dropped.
    pub fn invalidate_from_time(&mut self, step: Step) -> usize {
        let mut dropped = 0;
        for r in self.rollouts.iter_mut() {
            let keep = (step.saturating_sub(r.anchor) as usize).min(r.targets.len());
            dropped += r.targets.len() - keep;
            r.targets.truncate(keep);
        }
        while self.segments.back().is_some_and(|s| s.start >= step) {
            self.segments.pop_back();
        }
        if let Some(last) = self.segments.back_mut() {
            if last.end >= step {
                last.end = step - 1; // start < step here, so step ≥ 1
            }
        }
        dropped
    }

    /// Supersedes the actions of `version` and every later version (from the start of
    /// the first such segment held). Returns the number of predictions dropped.
    pub fn invalidate_from_version(&mut self, version: u64) -> usize {
        match self.segments.iter().find(|s| s.version >= version) {
            Some(s) => {
                let start = s.start;
                self.invalidate_from_time(start)
            }
            None => 0,
        }
    }

    /// Advances the store's clock to `now` (monotone) and drops what can no longer
    /// serve a target ≥ now: anchors with anchor + k < now and segments ending before
    /// now − k. Called by `insert_rollout`; call it directly when observations drop.
    pub fn advance_to(&mut self, now: Step) {
        let now = self.now.map_or(now, |n| n.max(now));
        self.now = Some(now);
        let k = self.k as u64;
        while self.rollouts.front().is_some_and(|r| r.anchor + k < now) {
            self.rollouts.pop_front();
        }
        while self.segments.len() > 1 && self.segments.front().is_some_and(|s| s.end + k < now) {
            self.segments.pop_front();
        }
    }

    /// Number of rollouts held (≤ k + 1).
    pub fn len(&self) -> usize {
        self.rollouts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rollouts.is_empty()
    }

    /// Total predictions held.
    pub fn n_predictions(&self) -> usize {
        self.rollouts.iter().map(|r| r.targets.len()).sum()
    }

    /// Forgets everything (episode end).
    pub fn clear(&mut self) {
        let k = self.k;
        *self = PredictionStore {
            k,
            segments: VecDeque::new(),
            rollouts: VecDeque::new(),
            feature_dim: None,
            now: None,
            latest_version: None,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Predictions whose single feature encodes (anchor, target) so retrievals are checkable.
    fn rollout(anchor: Step, n: usize) -> Vec<Vec<f32>> {
        (1..=n as u64)
            .map(|l| vec![anchor as f32, (anchor + l) as f32])
            .collect()
    }

    fn store_with_chunk(k: usize, end: Step) -> PredictionStore {
        let mut s = PredictionStore::new(k).unwrap();
        s.commit_actions(0, end, 1).unwrap();
        s
    }

    #[test]
    fn every_observation_re_anchors_and_retrieval_uses_the_latest_anchor() {
        let mut s = store_with_chunk(8, 49);
        for t in 0..5 {
            let r = s.insert_rollout(t, rollout(t, 8)).unwrap();
            assert_eq!(
                r,
                InsertReport {
                    accepted: 8,
                    truncated: 0
                }
            );
        }
        let got = s.retrieve(5).unwrap();
        assert_eq!((got.anchor, got.span, got.action_version), (4, 1, 1));
        assert_eq!(got.z_hat, &[4.0, 5.0]);
        let got = s.retrieve(9).unwrap();
        assert_eq!((got.anchor, got.span), (4, 5));
        assert!(s.retrieve(4).is_some_and(|g| g.anchor == 3));
        // re-inserting the same anchor replaces it
        s.insert_rollout(4, rollout(40, 2)).unwrap();
        assert_eq!(s.retrieve(5).unwrap().z_hat, &[40.0, 41.0]);
        assert!(s.retrieve(7).is_some_and(|g| g.anchor == 3 && g.span == 4));
    }

    #[test]
    fn the_span_grows_after_dropped_observations_and_ends_at_k() {
        let mut s = store_with_chunk(8, 49);
        for t in 0..=2 {
            s.insert_rollout(t, rollout(t, 8)).unwrap();
        }
        // observations 3 and 4 dropped
        s.advance_to(4);
        let got = s.retrieve(5).unwrap();
        assert_eq!((got.anchor, got.span), (2, 3));
        assert_eq!(s.retrieve(10).unwrap().span, 8);
        assert!(s.retrieve(11).is_none(), "span 9 exceeds k");
        assert!(s.retrieve(0).is_none());
    }

    #[test]
    fn a_rewrite_invalidates_predictions_conditioned_on_superseded_actions() {
        let mut s = store_with_chunk(8, 49);
        for t in 18..=20 {
            s.insert_rollout(t, rollout(t, 8)).unwrap();
        }
        // trigger at 20, d_eff = 3: the new chunk (version 2) replaces actions from step 23
        let rep = s.commit_actions(23, 72, 2).unwrap();
        assert!(rep.rewrite);
        // anchors 18, 19, 20 held targets up to 26, 27, 28; those > 23 are dropped
        assert_eq!(rep.invalidated, 3 + 4 + 5);
        let got = s.retrieve(23).unwrap();
        assert_eq!((got.anchor, got.span, got.action_version), (20, 3, 1));
        assert!(s.retrieve(24).is_none());
        assert_eq!(s.version_at(22), Some(1));
        assert_eq!(s.version_at(23), Some(2));
        // the truncated rollouts can now be extended with predictions under the new actions
        let ext = s.pending_extensions();
        assert_eq!(ext.len(), 3);
        assert_eq!(
            ext[2],
            Extension {
                anchor: 20,
                first_target: 24,
                last_target: 28
            }
        );
        s.extend_rollout(20, 24, rollout(20, 5)).unwrap();
        let got = s.retrieve(24).unwrap();
        assert_eq!((got.anchor, got.span, got.action_version), (20, 4, 2));
        assert!(matches!(
            s.extend_rollout(20, 24, rollout(20, 1)),
            Err(StoreError::NonContiguousExtension { .. })
        ));
    }

    #[test]
    fn invalidation_by_version_drops_that_version_and_later_ones() {
        let mut s = store_with_chunk(8, 9);
        s.commit_actions(10, 19, 2).unwrap();
        s.insert_rollout(7, rollout(7, 8)).unwrap(); // targets 8..=15; 11.. use version 2
        assert_eq!(s.retrieve(12).unwrap().action_version, 2);
        assert_eq!(s.retrieve(10).unwrap().action_version, 1);
        let dropped = s.invalidate_from_version(2);
        assert_eq!(dropped, 5); // targets 11..=15
        assert_eq!(s.committed_through(), Some(9));
        assert!(s.retrieve(11).is_none());
        assert!(s.retrieve(10).is_some());
        assert_eq!(s.invalidate_from_version(7), 0);
        // the next chunk must carry a newer version than anything seen
        assert!(matches!(
            s.commit_actions(10, 19, 2),
            Err(StoreError::StaleVersion { .. })
        ));
        s.commit_actions(10, 19, 3).unwrap();
    }

    #[test]
    fn no_prediction_crosses_a_chunk_boundary_before_the_next_chunk_is_committed() {
        let mut s = store_with_chunk(8, 49); // chunk 1 covers actions 0..=49
        assert_eq!(s.allowed_targets(45), Some((46, 50)));
        let r = s.insert_rollout(45, rollout(45, 8)).unwrap();
        // target 50 uses ā_45..49 only; 51.. would need ā_50 from the next chunk
        assert_eq!(
            r,
            InsertReport {
                accepted: 5,
                truncated: 3
            }
        );
        assert!(s.retrieve(50).is_some());
        assert!(s.retrieve(51).is_none());
        assert!(s.pending_extensions().is_empty());
        s.commit_actions(50, 99, 2).unwrap();
        assert_eq!(
            s.pending_extensions(),
            vec![Extension {
                anchor: 45,
                first_target: 51,
                last_target: 53
            }]
        );
        let r = s.extend_rollout(45, 51, rollout(45, 3)).unwrap();
        assert_eq!(r.accepted, 3);
        let got = s.retrieve(51).unwrap();
        assert_eq!((got.anchor, got.span, got.action_version), (45, 6, 2));
        assert_eq!(s.retrieve(50).unwrap().action_version, 1);
    }

    #[test]
    fn nothing_is_predicted_before_any_action_is_committed() {
        let mut s = PredictionStore::new(8).unwrap();
        let r = s.insert_rollout(0, rollout(0, 8)).unwrap();
        assert_eq!(
            r,
            InsertReport {
                accepted: 0,
                truncated: 8
            }
        );
        assert!(s.retrieve(1).is_none());
        s.commit_actions(0, 49, 1).unwrap();
        assert_eq!(
            s.pending_extensions(),
            vec![Extension {
                anchor: 0,
                first_target: 1,
                last_target: 8
            }]
        );
    }

    #[test]
    fn memory_stays_bounded_over_a_long_episode() {
        let mut s = PredictionStore::new(8).unwrap();
        for c in 0..40u64 {
            s.commit_actions(c * 50, c * 50 + 49, c + 1).unwrap();
            for t in c * 50..(c + 1) * 50 {
                s.insert_rollout(t, rollout(t, 8)).unwrap();
                assert!(s.len() <= 9 && s.n_predictions() <= 9 * 8);
                assert!(s.segments().count() <= 2);
            }
        }
        assert_eq!(s.retrieve(1999).unwrap().span, 1);
        s.clear();
        assert!(s.is_empty() && s.committed_through().is_none());
    }

    #[test]
    fn bad_inputs_are_errors_and_leave_the_store_unchanged() {
        assert!(matches!(
            PredictionStore::new(0),
            Err(StoreError::ZeroSpanBound)
        ));
        let mut s = store_with_chunk(4, 49);
        assert!(matches!(
            s.insert_rollout(0, rollout(0, 5)),
            Err(StoreError::TooManyPredictions { .. })
        ));
        s.insert_rollout(3, rollout(3, 2)).unwrap();
        assert!(matches!(
            s.insert_rollout(4, vec![vec![1.0; 3]]),
            Err(StoreError::FeatureDim {
                expected: 2,
                got: 3
            })
        ));
        assert!(matches!(
            s.insert_rollout(4, vec![vec![f32::NAN, 0.0]]),
            Err(StoreError::NonFinite { index: 0 })
        ));
        assert!(matches!(
            s.insert_rollout(2, rollout(2, 1)),
            Err(StoreError::AnchorInPast { .. })
        ));
        assert!(matches!(
            s.commit_actions(60, 70, 2),
            Err(StoreError::Gap { .. })
        ));
        assert!(matches!(
            s.commit_actions(50, 40, 2),
            Err(StoreError::BadSegment { .. })
        ));
        assert!(matches!(
            s.extend_rollout(9, 10, vec![]),
            Err(StoreError::UnknownAnchor(9))
        ));
        assert_eq!(s.retrieve(4).unwrap().anchor, 3);
        assert_eq!(s.len(), 1);
    }
}
