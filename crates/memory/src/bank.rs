//! The keyframe bank B_t = {(F_j, t_j)}: stage two of the write filter (gap and diversity
//! against the latest entry), the budget with its eviction rule, the read API for the policy
//! and the summary m(ρ) for the risk head. It does not compute features; callers pass F_t.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::config::{CapacityPolicy, MemoryConfig};
use crate::filter::PauseDetector;
use crate::MemoryError;

/// One stored keyframe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// Tick at which the stored observation was made (the candidate tick, not the confirm tick).
    pub tick: u64,
    /// Pooled policy tokens, `(tokens_per_keyframe, token_dim)` row-major.
    pub tokens: Vec<f32>,
    /// Token mean F̄, `(token_dim)`; used for similarity and the summary.
    pub pooled: Vec<f32>,
}

/// A keyframe as the policy reads it: `position` is rebuilt from bank order (0 = oldest).
#[derive(Clone, Copy, Debug)]
pub struct BankEntry<'a> {
    pub position: usize,
    pub tick: u64,
    /// `(tokens_per_keyframe, token_dim)` row-major.
    pub tokens: &'a [f32],
}

/// What one observation did to the bank.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum WriteOutcome {
    /// No candidate was confirmed at this tick.
    NoCandidate,
    /// A candidate (observed at `tick`) was stored; `evicted` is the tick of a dropped entry.
    Written { tick: u64, evicted: Option<u64> },
    /// Candidate rejected: fewer than `min_write_gap_ticks` after the latest entry.
    RejectedTooClose { tick: u64, latest_tick: u64 },
    /// Candidate rejected: pooled cosine with the latest entry ≥ the similarity threshold.
    RejectedTooSimilar { tick: u64, cosine: f32 },
}

/// Compact memory summary m(ρ_t) = (t − t_last, m_t, F̄_last) for the risk head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MemorySummary {
    /// t − t_last in ticks; when the bank is empty, t + 1 (as if a virtual entry sat at tick −1).
    pub ticks_since_last: u64,
    /// m_t, number of stored keyframes.
    pub count: usize,
    /// F̄_last, token mean of the latest entry; zeros when empty. `(token_dim)`
    pub pooled_last: Vec<f32>,
}

impl MemorySummary {
    /// Number of leading scalar slots before F̄_last in [`MemorySummary::write_vec`].
    pub const HEADER_LEN: usize = 3;

    /// Fixed-length layout, length `3 + token_dim`:
    /// `[0]` (t − t_last) / gap_scale, `[1]` m_t / K, `[2]` 1.0 if the bank is empty else 0.0,
    /// `[3..]` F̄_last (zeros when empty).
    pub fn write_vec(&self, gap_scale_ticks: f32, budget: usize, out: &mut Vec<f32>) {
        out.clear();
        out.push(self.ticks_since_last as f32 / gap_scale_ticks);
        out.push(self.count as f32 / budget.max(1) as f32);
        out.push(if self.count == 0 { 1.0 } else { 0.0 });
        out.extend_from_slice(&self.pooled_last);
    }
}

/// Event-driven keyframe bank for one episode; cleared only by [`KeyframeBank::reset`].
#[derive(Clone, Debug)]
pub struct KeyframeBank {
    cfg: MemoryConfig,
    /// Width of one pooled token.
    token_dim: usize,
    /// Stored entries in bank (chronological) order.
    entries: Vec<Keyframe>,
    detector: PauseDetector,
    /// Last `D + 1` `(tick, feature)` pairs, so a delay-confirmed write stores the candidate
    /// frame (None where the caller skipped a feature the bank could never store).
    recent: VecDeque<(u64, Option<Vec<f32>>)>,
    last_tick: Option<u64>,
    /// Current stride of the `UniformSpaced` policy.
    uniform_stride_ticks: u64,
}

impl KeyframeBank {
    pub fn new(cfg: MemoryConfig, token_dim: usize) -> Result<Self, MemoryError> {
        cfg.validate()?;
        if token_dim == 0 {
            return Err(MemoryError::InvalidConfig {
                field: "token_dim",
                why: "must be at least 1",
            });
        }
        let detector = PauseDetector::new(cfg.pause_window_ticks, cfg.confirm_delay_ticks);
        let uniform_stride_ticks = cfg.min_write_gap_ticks.max(1);
        Ok(Self {
            cfg,
            token_dim,
            entries: Vec::new(),
            detector,
            recent: VecDeque::new(),
            last_tick: None,
            uniform_stride_ticks,
        })
    }

    pub fn config(&self) -> &MemoryConfig {
        &self.cfg
    }

    pub fn token_dim(&self) -> usize {
        self.token_dim
    }

    /// Length of the feature F_t expected by [`KeyframeBank::observe`]: tokens × token_dim.
    pub fn feature_len(&self) -> usize {
        self.cfg.tokens_per_keyframe * self.token_dim
    }

    /// Length of the summary vector: `3 + token_dim`.
    pub fn summary_len(&self) -> usize {
        MemorySummary::HEADER_LEN + self.token_dim
    }

    /// Clears the bank and the filter state (episode end).
    pub fn reset(&mut self) {
        self.entries.clear();
        self.detector.reset();
        self.recent.clear();
        self.last_tick = None;
        self.uniform_stride_ticks = self.cfg.min_write_gap_ticks.max(1);
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Stored entries in bank order (oldest first).
    pub fn entries(&self) -> &[Keyframe] {
        &self.entries
    }

    /// Read API for the policy: all entries in bank order with rebuilt positional indices.
    pub fn read(&self) -> impl ExactSizeIterator<Item = BankEntry<'_>> + '_ {
        self.entries
            .iter()
            .enumerate()
            .map(|(position, e)| BankEntry {
                position,
                tick: e.tick,
                tokens: &e.tokens,
            })
    }

    /// The most recently written entry.
    pub fn latest(&self) -> Option<&Keyframe> {
        self.entries.last()
    }

    /// Latest mean joint displacement Δq̄_t, if defined.
    pub fn mean_displacement(&self) -> Option<f32> {
        self.detector.mean_displacement()
    }

    /// Feeds one observation: joint positions `q_t` and policy feature `F_t`
    /// `(tokens_per_keyframe, token_dim)`. Ticks must strictly increase within an episode.
    pub fn observe(
        &mut self,
        tick: u64,
        joint_positions: &[f32],
        feature: &[f32],
    ) -> Result<WriteOutcome, MemoryError> {
        self.observe_maybe(tick, joint_positions, Some(feature))
    }

    /// Whether [`KeyframeBank::observe_maybe`] at `tick` with `joint_positions` needs the
    /// feature: the bank can store this frame later (a possible pause candidate, or a tick
    /// of the uniform stride). Features are the costly part of an observation; a loop that
    /// computes them only when this says yes builds the same bank.
    pub fn wants_feature(&self, tick: u64, joint_positions: &[f32]) -> bool {
        match self.cfg.capacity_policy {
            CapacityPolicy::UniformSpaced => tick % self.uniform_stride_ticks == 0,
            _ => self.detector.may_become_candidate(joint_positions),
        }
    }

    /// [`KeyframeBank::observe`] with the feature optional: pass None only where
    /// [`KeyframeBank::wants_feature`] said no (otherwise `MissingFeature`).
    pub fn observe_maybe(
        &mut self,
        tick: u64,
        joint_positions: &[f32],
        feature: Option<&[f32]>,
    ) -> Result<WriteOutcome, MemoryError> {
        if let Some(last) = self.last_tick {
            if tick <= last {
                return Err(MemoryError::TickOrder { last, got: tick });
            }
        }
        if let Some(feature) = feature {
            if feature.len() != self.feature_len() {
                return Err(MemoryError::FeatureLen {
                    expected: self.feature_len(),
                    got: feature.len(),
                });
            }
            if feature.iter().any(|x| !x.is_finite()) {
                return Err(MemoryError::NonFinite {
                    what: "feature",
                    tick,
                });
            }
        } else if self.wants_feature(tick, joint_positions) {
            return Err(MemoryError::MissingFeature { tick });
        }
        let candidate = self.detector.push(tick, joint_positions)?;
        self.last_tick = Some(tick);
        self.recent.push_back((tick, feature.map(<[f32]>::to_vec)));
        if self.recent.len() > self.cfg.confirm_delay_ticks + 1 {
            self.recent.pop_front();
        }

        if self.cfg.capacity_policy == CapacityPolicy::UniformSpaced {
            return Ok(match feature {
                Some(f) => self.observe_uniform(tick, f),
                None => WriteOutcome::NoCandidate,
            });
        }
        let Some(c_tick) = candidate else {
            return Ok(WriteOutcome::NoCandidate);
        };
        let Some(found) = self.recent.iter().find(|(t, _)| *t == c_tick) else {
            // Unreachable for consecutive ticks; with dropped observations the ring may not
            // hold the candidate frame, and storing a different frame would be wrong.
            return Ok(WriteOutcome::NoCandidate);
        };
        let Some(c_feature) = found.1.clone() else {
            return Err(MemoryError::MissingFeature { tick: c_tick });
        };
        let pooled = pool_tokens(&c_feature, self.token_dim);
        if let Some(latest) = self.entries.last() {
            let gap = c_tick.saturating_sub(latest.tick);
            if gap < self.cfg.min_write_gap_ticks {
                return Ok(WriteOutcome::RejectedTooClose {
                    tick: c_tick,
                    latest_tick: latest.tick,
                });
            }
            let cosine = cosine_similarity(&pooled, &latest.pooled);
            if cosine >= self.cfg.similarity_threshold {
                return Ok(WriteOutcome::RejectedTooSimilar {
                    tick: c_tick,
                    cosine,
                });
            }
        }
        self.entries.push(Keyframe {
            tick: c_tick,
            tokens: c_feature,
            pooled,
        });
        let evicted = if self.entries.len() > self.cfg.budget {
            let i = match self.cfg.capacity_policy {
                CapacityPolicy::RecentFifo => 0,
                _ => coverage_eviction_index(&self.entries),
            };
            Some(self.entries.remove(i).tick)
        } else {
            None
        };
        Ok(WriteOutcome::Written {
            tick: c_tick,
            evicted,
        })
    }

    fn observe_uniform(&mut self, tick: u64, feature: &[f32]) -> WriteOutcome {
        if tick % self.uniform_stride_ticks != 0 {
            return WriteOutcome::NoCandidate;
        }
        self.entries.push(Keyframe {
            tick,
            tokens: feature.to_vec(),
            pooled: pool_tokens(feature, self.token_dim),
        });
        let mut evicted = None;
        while self.entries.len() > self.cfg.budget {
            self.uniform_stride_ticks = self.uniform_stride_ticks.saturating_mul(2);
            let stride = self.uniform_stride_ticks;
            if let Some(e) = self.entries.iter().find(|e| e.tick % stride != 0) {
                evicted = Some(e.tick);
            }
            self.entries.retain(|e| e.tick % stride == 0);
        }
        if self.entries.last().map(|e| e.tick) != Some(tick) {
            return WriteOutcome::NoCandidate;
        }
        WriteOutcome::Written { tick, evicted }
    }

    /// Summary m(ρ_t) at tick `tick`.
    pub fn summary(&self, tick: u64) -> MemorySummary {
        match self.entries.last() {
            Some(last) => MemorySummary {
                ticks_since_last: tick.saturating_sub(last.tick),
                count: self.entries.len(),
                pooled_last: last.pooled.clone(),
            },
            None => MemorySummary {
                ticks_since_last: tick.saturating_add(1),
                count: 0,
                pooled_last: vec![0.0; self.token_dim],
            },
        }
    }

    /// Summary as the fixed-length vector of [`MemorySummary::write_vec`].
    pub fn summary_vec(&self, tick: u64, out: &mut Vec<f32>) {
        self.summary(tick)
            .write_vec(self.cfg.summary_gap_scale_ticks, self.cfg.budget, out);
    }
}

/// Token mean of a `(tokens, token_dim)` feature.
pub fn pool_tokens(feature: &[f32], token_dim: usize) -> Vec<f32> {
    let mut pooled = vec![0.0f32; token_dim];
    let tokens = feature.len() / token_dim.max(1);
    for row in feature.chunks_exact(token_dim) {
        for (p, x) in pooled.iter_mut().zip(row) {
            *p += x;
        }
    }
    if tokens > 0 {
        pooled.iter_mut().for_each(|p| *p /= tokens as f32);
    }
    pooled
}

/// Cosine similarity; 1.0 when both vectors are (numerically) zero, 0.0 when only one is.
pub fn cosine_similarity(a: &[f32], b: &[f32]) -> f32 {
    let (mut dot, mut na, mut nb) = (0.0f64, 0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        dot += f64::from(*x) * f64::from(*y);
        na += f64::from(*x) * f64::from(*x);
        nb += f64::from(*y) * f64::from(*y);
    }
    const TINY: f64 = 1e-24;
    match (na < TINY, nb < TINY) {
        (true, true) => 1.0,
        (true, false) | (false, true) => 0.0,
        _ => (dot / (na.sqrt() * nb.sqrt())) as f32,
    }
}

/// Coverage-preserving eviction on an over-full bank (`len = K + 1`, newest last).
///
/// Candidates are the interior entries `1..len−1`: the oldest entry (earliest evidence of
/// progress) and the newest are never evicted. Removing entry i merges its two neighbouring
/// gaps into `t_{i+1} − t_{i−1}`; the entry whose removal leaves the smallest merged gap goes.
/// Ties go to the entry most similar (pooled cosine) to a neighbour, then to the earlier one.
/// With fewer than three entries there is no interior and the oldest is dropped.
fn coverage_eviction_index(entries: &[Keyframe]) -> usize {
    if entries.len() < 3 {
        return 0;
    }
    let mut best = 1;
    let mut best_key = (u64::MAX, f32::NEG_INFINITY);
    for i in 1..entries.len() - 1 {
        let merged_gap = entries[i + 1].tick - entries[i - 1].tick;
        let sim = cosine_similarity(&entries[i].pooled, &entries[i - 1].pooled).max(
            cosine_similarity(&entries[i].pooled, &entries[i + 1].pooled),
        );
        if merged_gap < best_key.0 || (merged_gap == best_key.0 && sim > best_key.1) {
            best = i;
            best_key = (merged_gap, sim);
        }
    }
    best
}
