//! Discrepancies between predicted and observed monitor features: distances
//! (cosine on pooled, L2-normalised features by default), per-span standardisation
//! statistics (main Eq. dist) and the per-step tuple x_τ = (d̃_τ, ℓ/k, h_τ/H, Δ_sw)
//! with its window. No learning here; the risk head that reads x_τ lives elsewhere.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Errors of distances, span statistics and tuples.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DiscrepancyError {
    #[error("feature length mismatch: {left} vs {right}")]
    LengthMismatch { left: usize, right: usize },
    #[error("empty feature vector")]
    Empty,
    #[error("non-finite feature value at index {0}")]
    NonFinite(usize),
    #[error("token buffer of length {len} is not a multiple of dim {dim}")]
    BadTokenShape { len: usize, dim: usize },
    #[error("span {span} outside 1..={k}")]
    SpanOutOfRange { span: usize, k: usize },
    #[error("chunk index {h} outside 0..{chunk_len}")]
    ChunkIndexOutOfRange { h: usize, chunk_len: usize },
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("no span has at least {min_count} held-out discrepancies")]
    NoEstimableSpan { min_count: usize },
    #[error("non-finite discrepancy {value} at sample {index}")]
    NonFiniteSample { index: usize, value: f64 },
}

/// Distance between a predicted feature ẑ and an observed feature z (both pooled
/// vectors of one length).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Distance {
    /// 1 − cos(ẑ, z) = 1 − ⟨ẑ/‖ẑ‖, z/‖z‖⟩, in [0, 2]. A zero vector counts as
    /// orthogonal to any non-zero one (distance 1) and identical to another zero vector (0).
    #[default]
    Cosine,
    /// ‖ẑ − z‖₂ on the raw features.
    L2,
    /// ‖ẑ/‖ẑ‖ − z/‖z‖‖₂ = √(2 · cosine distance), in [0, 2].
    L2Normalized,
}

const ZERO_NORM: f64 = 1e-12;

fn check_pair(a: &[f32], b: &[f32]) -> Result<(), DiscrepancyError> {
    if a.len() != b.len() {
        return Err(DiscrepancyError::LengthMismatch {
            left: a.len(),
            right: b.len(),
        });
    }
    if a.is_empty() {
        return Err(DiscrepancyError::Empty);
    }
    if let Some(i) = a.iter().chain(b).position(|v| !v.is_finite()) {
        return Err(DiscrepancyError::NonFinite(i % a.len()));
    }
    Ok(())
}

impl Distance {
    /// dist(ẑ, z), accumulated in f64.
    pub fn eval(&self, predicted: &[f32], observed: &[f32]) -> Result<f64, DiscrepancyError> {
        check_pair(predicted, observed)?;
        let (mut dot, mut na, mut nb, mut sq) = (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
        for (&a, &b) in predicted.iter().zip(observed) {
            let (a, b) = (a as f64, b as f64);
            dot += a * b;
            na += a * a;
            nb += b * b;
            sq += (a - b) * (a - b);
        }
        let cosine = || {
            let (na, nb) = (na.sqrt(), nb.sqrt());
            match (na < ZERO_NORM, nb < ZERO_NORM) {
                (true, true) => 0.0,
                (true, false) | (false, true) => 1.0,
                (false, false) => (1.0 - dot / (na * nb)).clamp(0.0, 2.0),
            }
        };
        Ok(match self {
            Distance::Cosine => cosine(),
            Distance::L2 => sq.sqrt(),
            Distance::L2Normalized => (2.0 * cosine()).sqrt(),
        })
    }
}

/// Mean over tokens of a row-major (N, D) token buffer: the pooled feature (D,).
pub fn mean_pool(tokens: &[f32], dim: usize) -> Result<Vec<f32>, DiscrepancyError> {
    if dim == 0 || tokens.is_empty() {
        return Err(DiscrepancyError::Empty);
    }
    if tokens.len() % dim != 0 {
        return Err(DiscrepancyError::BadTokenShape {
            len: tokens.len(),
            dim,
        });
    }
    let n = tokens.len() / dim;
    let mut acc = vec![0.0_f64; dim];
    for row in tokens.chunks_exact(dim) {
        for (a, &v) in acc.iter_mut().zip(row) {
            *a += v as f64;
        }
    }
    Ok(acc.into_iter().map(|a| (a / n as f64) as f32).collect())
}

/// Scales `v` to unit L2 norm in place; a (near-)zero vector is left unchanged.
pub fn l2_normalize(v: &mut [f32]) {
    let norm = v
        .iter()
        .map(|&x| (x as f64) * (x as f64))
        .sum::<f64>()
        .sqrt();
    if norm >= ZERO_NORM {
        for x in v.iter_mut() {
            *x = (*x as f64 / norm) as f32;
        }
    }
}

/// One held-out discrepancy d observed at retrieval span ℓ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DiscrepancySample {
    pub span: usize,
    pub d: f64,
}

/// Standardisation statistics of one span ℓ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpanStat {
    /// ℓ.
    pub span: usize,
    /// μ_d^(ℓ).
    pub mu: f64,
    /// max(σ_d^(ℓ), ε), σ the sample (n − 1) standard deviation.
    pub sigma_tilde: f64,
    /// Held-out samples observed at this span.
    pub count: usize,
    /// The span whose samples produced `mu`/`sigma_tilde`: `span` itself when
    /// `count ≥ min_count`, else the borrowed neighbour (see [`SpanStats::fit`]).
    pub source_span: usize,
}

/// Per-span statistics (μ_d^(ℓ), σ̃_d^(ℓ)), ℓ = 1..=k, fitted on held-out successes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpanStats {
    pub k: usize,
    pub epsilon: f64,
    pub min_count: usize,
    /// The distance the discrepancies were computed with.
    pub distance: Distance,
    /// `stats[ℓ − 1]` for ℓ = 1..=k.
    pub stats: Vec<SpanStat>,
}

impl SpanStats {
    /// Fits the statistics. A span with fewer than `min_count` (≥ 2) samples borrows
    /// the statistics of the nearest estimable span, preferring shorter spans on ties
    /// (under nominal timing almost all samples have ℓ = 1, so long spans are sparse).
    /// Samples with ℓ outside 1..=k are ignored. Errors when no span is estimable.
    pub fn fit(
        samples: &[DiscrepancySample],
        k: usize,
        epsilon: f64,
        min_count: usize,
        distance: Distance,
    ) -> Result<Self, DiscrepancyError> {
        if k == 0 {
            return Err(DiscrepancyError::InvalidArgument(
                "k must be at least 1".into(),
            ));
        }
        if !(epsilon > 0.0 && epsilon.is_finite()) {
            return Err(DiscrepancyError::InvalidArgument(format!(
                "epsilon must be positive, got {epsilon}"
            )));
        }
        if min_count < 2 {
            return Err(DiscrepancyError::InvalidArgument(
                "min_count must be at least 2".into(),
            ));
        }
        if let Some((i, s)) = samples.iter().enumerate().find(|(_, s)| !s.d.is_finite()) {
            return Err(DiscrepancyError::NonFiniteSample {
                index: i,
                value: s.d,
            });
        }
        // Welford per span
        let mut acc = vec![(0usize, 0.0_f64, 0.0_f64); k];
        for s in samples.iter().filter(|s| (1..=k).contains(&s.span)) {
            let (n, mean, m2) = &mut acc[s.span - 1];
            *n += 1;
            let delta = s.d - *mean;
            *mean += delta / *n as f64;
            *m2 += delta * (s.d - *mean);
        }
        let own: Vec<Option<(f64, f64)>> = acc
            .iter()
            .map(|&(n, mean, m2)| {
                (n >= min_count).then(|| (mean, (m2 / (n - 1) as f64).sqrt().max(epsilon)))
            })
            .collect();
        if own.iter().all(Option::is_none) {
            return Err(DiscrepancyError::NoEstimableSpan { min_count });
        }
        let stats = (0..k)
            .map(|i| {
                // nearest estimable index, shorter first on ties
                let src = (0..k)
                    .filter(|&j| own[j].is_some())
                    .min_by_key(|&j| (i.abs_diff(j), j > i))
                    .unwrap_or(i);
                let (mu, sigma_tilde) = own[src].unwrap_or((0.0, epsilon));
                SpanStat {
                    span: i + 1,
                    mu,
                    sigma_tilde,
                    count: acc[i].0,
                    source_span: src + 1,
                }
            })
            .collect();
        Ok(SpanStats {
            k,
            epsilon,
            min_count,
            distance,
            stats,
        })
    }

    /// d̃ = (d − μ_d^(ℓ)) / max(σ_d^(ℓ), ε) (main Eq. dist).
    pub fn standardize(&self, d: f64, span: usize) -> Result<f64, DiscrepancyError> {
        let s = span
            .checked_sub(1)
            .and_then(|i| self.stats.get(i))
            .ok_or(DiscrepancyError::SpanOutOfRange { span, k: self.k })?;
        Ok((d - s.mu) / s.sigma_tilde)
    }
}

/// The per-step input of the risk head, x_τ = (d̃_τ, ℓ(τ)/k, h_τ/H, Δ_sw,τ), as the
/// four f32 features it reads.
///
/// Units: d̃ is dimensionless (standardised, unclipped); ℓ/k ∈ (0, 1]; h/H ∈ [0, 1);
/// Δ_sw is counted in control steps since the most recent chunk switch (regular or
/// repair) and, **by our choice**, normalised as min(Δ_sw, H)/H ∈ [0, 1] so all
/// four entries share a bounded scale; the raw count is kept in `steps_since_switch`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MonitorTuple {
    /// d̃_τ.
    pub d_tilde: f32,
    /// ℓ(τ)/k.
    pub span_frac: f32,
    /// h_τ/H.
    pub chunk_frac: f32,
    /// min(Δ_sw, H)/H.
    pub switch_frac: f32,
    /// Raw Δ_sw in control steps (not a feature).
    pub steps_since_switch: u64,
}

impl MonitorTuple {
    /// [d̃, ℓ/k, h/H, min(Δ_sw, H)/H].
    pub fn features(&self) -> [f32; 4] {
        [
            self.d_tilde,
            self.span_frac,
            self.chunk_frac,
            self.switch_frac,
        ]
    }
}

/// Builds [`MonitorTuple`]s for a span bound k and chunk length H.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TupleBuilder {
    /// k.
    pub k: usize,
    /// H, actions per chunk.
    pub chunk_len: usize,
}

impl TupleBuilder {
    pub fn new(k: usize, chunk_len: usize) -> Result<Self, DiscrepancyError> {
        if k == 0 || chunk_len == 0 {
            return Err(DiscrepancyError::InvalidArgument(
                "k and H must be at least 1".into(),
            ));
        }
        Ok(TupleBuilder { k, chunk_len })
    }

    /// x_τ from d̃_τ, span ℓ ∈ 1..=k, in-chunk index h ∈ 0..H and Δ_sw in steps.
    pub fn build(
        &self,
        d_tilde: f64,
        span: usize,
        h: usize,
        steps_since_switch: u64,
    ) -> Result<MonitorTuple, DiscrepancyError> {
        if !(1..=self.k).contains(&span) {
            return Err(DiscrepancyError::SpanOutOfRange { span, k: self.k });
        }
        if h >= self.chunk_len {
            return Err(DiscrepancyError::ChunkIndexOutOfRange {
                h,
                chunk_len: self.chunk_len,
            });
        }
        if !d_tilde.is_finite() {
            return Err(DiscrepancyError::NonFinite(0));
        }
        let h_len = self.chunk_len as f64;
        Ok(MonitorTuple {
            d_tilde: d_tilde as f32,
            span_frac: (span as f64 / self.k as f64) as f32,
            chunk_frac: (h as f64 / h_len) as f32,
            switch_frac: ((steps_since_switch as f64).min(h_len) / h_len) as f32,
            steps_since_switch,
        })
    }
}

/// The causal window x_{t−w+1:t}: the last `w` tuples, oldest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TupleWindow {
    w: usize,
    buf: VecDeque<MonitorTuple>,
}

impl TupleWindow {
    /// An empty window of capacity `w` (≥ 1; 0 is raised to 1).
    pub fn new(w: usize) -> Self {
        let w = w.max(1);
        TupleWindow {
            w,
            buf: VecDeque::with_capacity(w),
        }
    }

    /// Appends x_t, dropping x_{t−w}.
    pub fn push(&mut self, x: MonitorTuple) {
        if self.buf.len() == self.w {
            self.buf.pop_front();
        }
        self.buf.push_back(x);
    }

    pub fn len(&self) -> usize {
        self.buf.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    pub fn capacity(&self) -> usize {
        self.w
    }

    /// Clears the window (episode start).
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// Oldest-first tuples.
    pub fn iter(&self) -> impl Iterator<Item = &MonitorTuple> {
        self.buf.iter()
    }

    /// (w, 4) features, left-padded with zeros, and a (w,) mask that is true on real
    /// tuples, for a risk head that needs a fixed window before the window fills.
    pub fn padded(&self) -> (Vec<[f32; 4]>, Vec<bool>) {
        let pad = self.w - self.buf.len();
        let mut feats = vec![[0.0; 4]; pad];
        let mut mask = vec![false; pad];
        feats.extend(self.buf.iter().map(MonitorTuple::features));
        mask.extend(std::iter::repeat_n(true, self.buf.len()));
        (feats, mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_distance_is_zero_for_parallel_and_one_for_orthogonal_features() {
        let d = Distance::Cosine;
        assert!(d.eval(&[1.0, 2.0], &[2.0, 4.0]).unwrap().abs() < 1e-12);
        assert!((d.eval(&[1.0, 0.0], &[0.0, 3.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((d.eval(&[1.0, 0.0], &[-1.0, 0.0]).unwrap() - 2.0).abs() < 1e-12);
        assert_eq!(d.eval(&[0.0, 0.0], &[0.0, 0.0]).unwrap(), 0.0);
        assert_eq!(d.eval(&[0.0, 0.0], &[1.0, 0.0]).unwrap(), 1.0);
    }

    #[test]
    fn l2_distances_match_their_definitions() {
        assert!((Distance::L2.eval(&[0.0, 3.0], &[4.0, 0.0]).unwrap() - 5.0).abs() < 1e-12);
        let a = [1.0, 0.0];
        let b = [0.0, 7.0];
        let n = Distance::L2Normalized.eval(&a, &b).unwrap();
        assert!((n - 2f64.sqrt()).abs() < 1e-12);
        let c = Distance::Cosine
            .eval(&[0.3, -0.2, 0.9], &[0.1, 0.5, 0.4])
            .unwrap();
        let n = Distance::L2Normalized
            .eval(&[0.3, -0.2, 0.9], &[0.1, 0.5, 0.4])
            .unwrap();
        assert!((n * n - 2.0 * c).abs() < 1e-6);
    }

    #[test]
    fn distances_reject_mismatched_empty_or_non_finite_features() {
        let d = Distance::Cosine;
        assert!(matches!(
            d.eval(&[1.0], &[1.0, 2.0]),
            Err(DiscrepancyError::LengthMismatch { .. })
        ));
        assert!(matches!(d.eval(&[], &[]), Err(DiscrepancyError::Empty)));
        assert!(matches!(
            d.eval(&[1.0, f32::NAN], &[1.0, 2.0]),
            Err(DiscrepancyError::NonFinite(1))
        ));
        assert!(matches!(
            d.eval(&[1.0, 1.0], &[f32::INFINITY, 2.0]),
            Err(DiscrepancyError::NonFinite(0))
        ));
    }

    #[test]
    fn pooling_and_normalisation() {
        let pooled = mean_pool(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3).unwrap();
        assert_eq!(pooled, vec![2.5, 3.5, 4.5]);
        assert!(matches!(
            mean_pool(&[1.0; 5], 3),
            Err(DiscrepancyError::BadTokenShape { .. })
        ));
        let mut v = vec![3.0, 4.0];
        l2_normalize(&mut v);
        assert!((v[0] - 0.6).abs() < 1e-7 && (v[1] - 0.8).abs() < 1e-7);
        let mut z = vec![0.0; 3];
        l2_normalize(&mut z);
        assert_eq!(z, vec![0.0; 3]);
    }

    #[test]
    fn span_statistics_standardise_with_the_epsilon_floor_and_borrow_for_sparse_spans() {
        let mut samples = Vec::new();
        for i in 0..40 {
            samples.push(DiscrepancySample {
                span: 1,
                d: 0.1 + 0.01 * (i % 2) as f64,
            });
        }
        for _ in 0..5 {
            samples.push(DiscrepancySample { span: 3, d: 0.5 }); // constant: σ floored
        }
        samples.push(DiscrepancySample { span: 9, d: 100.0 }); // outside 1..=k: ignored
        let s = SpanStats::fit(&samples, 4, 1e-3, 5, Distance::Cosine).unwrap();
        assert_eq!(s.stats[0].source_span, 1);
        assert!((s.stats[0].mu - 0.105).abs() < 1e-12);
        assert_eq!(
            (
                s.stats[2].mu,
                s.stats[2].sigma_tilde,
                s.stats[2].source_span
            ),
            (0.5, 1e-3, 3)
        );
        assert_eq!(s.stats[1].source_span, 1); // equidistant from 1 and 3: shorter wins
        assert_eq!(s.stats[3].source_span, 3);
        assert!((s.standardize(0.501, 3).unwrap() - 1.0).abs() < 1e-9);
        assert!(matches!(
            s.standardize(0.1, 0),
            Err(DiscrepancyError::SpanOutOfRange { .. })
        ));
        assert!(matches!(
            s.standardize(0.1, 5),
            Err(DiscrepancyError::SpanOutOfRange { .. })
        ));
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<SpanStats>(&json).unwrap(), s);
        assert!(matches!(
            SpanStats::fit(&samples[..3], 4, 1e-3, 5, Distance::Cosine),
            Err(DiscrepancyError::NoEstimableSpan { .. })
        ));
    }

    #[test]
    fn tuples_carry_span_phase_and_normalised_time_since_switch() {
        let b = TupleBuilder::new(8, 50).unwrap();
        let x = b.build(1.5, 2, 10, 25).unwrap();
        assert_eq!(x.features(), [1.5, 0.25, 0.2, 0.5]);
        assert_eq!(b.build(0.0, 1, 0, 500).unwrap().switch_frac, 1.0);
        assert!(b.build(0.0, 9, 0, 0).is_err());
        assert!(b.build(0.0, 1, 50, 0).is_err());
        assert!(b.build(f64::NAN, 1, 0, 0).is_err());
    }

    #[test]
    fn the_window_keeps_the_last_w_tuples_oldest_first() {
        let b = TupleBuilder::new(8, 50).unwrap();
        let mut w = TupleWindow::new(3);
        w.push(b.build(1.0, 1, 0, 0).unwrap());
        let (f, m) = w.padded();
        assert_eq!(m, vec![false, false, true]);
        assert_eq!(f[2][0], 1.0);
        for i in 2..=5 {
            w.push(b.build(i as f64, 1, 0, 0).unwrap());
        }
        let d: Vec<f32> = w.iter().map(|x| x.d_tilde).collect();
        assert_eq!(d, vec![3.0, 4.0, 5.0]);
        assert_eq!(w.padded().1, vec![true; 3]);
    }
}
