//! Scaled dot-product attention core `softmax(Kᵀ Q / √d_h) V` over heads and
//! sequences, with a [`Mask`]; no projections (see `mha` for the full layer).
//! Exposed so that models with separate per-expert projections can share one
//! joint attention.

use crate::buf::{col, col_mut, fill_zero, gemm};
use crate::{Mask, Scalar};
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{Accum, MatMut, MatRef};

/// Sizes of one attention call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttnDims {
    /// H: number of heads; the head dimension is `rows / H`.
    pub n_heads: usize,
    /// B: number of sequences; sequence b owns columns `[b*T, (b+1)*T)`.
    pub n_seq: usize,
    /// Tq: queries per sequence.
    pub tq: usize,
    /// Tk: keys per sequence.
    pub tk: usize,
}

impl AttnDims {
    /// Elements of the saved attention probabilities: `H * B * Tk * Tq`.
    pub fn probs_len(&self) -> usize {
        self.n_heads * self.n_seq * self.tk * self.tq
    }
}

/// `out_h = V_h softmax_masked(K_hᵀ Q_h / √d_h)` for every head h and sequence b.
///
/// out: (C, B*Tq), probs: (B, H, Tk, Tq) flat, column per query,
/// q: (C, B*Tq), k: (C, B*Tk), v: (C, B*Tk)
#[track_caller]
pub fn attention_forward<T: Scalar>(
    mut out: MatMut<'_, T>,
    probs: &mut [T],
    q: MatRef<'_, T>,
    k: MatRef<'_, T>,
    v: MatRef<'_, T>,
    mask: &Mask,
    dims: AttnDims,
) {
    let AttnDims {
        n_heads,
        n_seq,
        tq,
        tk,
    } = dims;
    let c = q.nrows();
    assert!(
        c % n_heads == 0,
        "{c} features do not split into {n_heads} heads"
    );
    assert_eq!(q.ncols(), n_seq * tq, "attention query columns");
    assert_eq!(k.ncols(), n_seq * tk, "attention key columns");
    assert_eq!(k.nrows(), c, "attention key rows");
    assert_eq!(v.shape(), (c, n_seq * tk), "attention value shape");
    assert_eq!(out.shape(), q.shape(), "attention output shape");
    assert!(
        probs.len() >= dims.probs_len(),
        "attention probs buffer too small"
    );
    mask.check(tq, tk);
    let dh = c / n_heads;
    let scale = T::from_f64(1.0 / (dh as f64).sqrt());
    if tk == 0 {
        fill_zero(out);
        return;
    }
    for b in 0..n_seq {
        for h in 0..n_heads {
            let off = (b * n_heads + h) * tk * tq;
            let qh = q.submatrix(h * dh, b * tq, dh, tq);
            let kh = k.submatrix(h * dh, b * tk, dh, tk);
            let vh = v.submatrix(h * dh, b * tk, dh, tk);
            let mut p = MatMut::from_column_major_slice_mut(&mut probs[off..off + tk * tq], tk, tq);
            gemm(p.rb_mut(), Accum::Replace, kh.transpose(), qh, scale);
            match mask {
                // one long elementwise loop over the head's (Tk, Tq) scores
                Mask::None => crate::simd::dispatch(
                    #[inline(always)]
                    || softmax_columns(&mut probs[off..off + tk * tq], tk),
                ),
                _ => {
                    for i in 0..tq {
                        masked_softmax(col_mut(&mut p, i), mask, i);
                    }
                }
            }
            let p = MatRef::from_column_major_slice(&probs[off..off + tk * tq], tk, tq);
            let oh = out.rb_mut().submatrix_mut(h * dh, b * tq, dh, tq);
            gemm(oh, Accum::Replace, vh, p, T::ONE);
        }
    }
}

/// Accumulates `dq`, `dk`, `dv` from `dout` and the probabilities saved by forward.
///
/// dq: (C, B*Tq), dk: (C, B*Tk), dv: (C, B*Tk), dout: (C, B*Tq),
/// probs: (B, H, Tk, Tq) flat, dprob: scratch of at least Tk*Tq
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn attention_backward<T: Scalar>(
    mut dq: MatMut<'_, T>,
    mut dk: MatMut<'_, T>,
    mut dv: MatMut<'_, T>,
    dprob: &mut [T],
    dout: MatRef<'_, T>,
    probs: &[T],
    q: MatRef<'_, T>,
    k: MatRef<'_, T>,
    v: MatRef<'_, T>,
    dims: AttnDims,
) {
    let AttnDims {
        n_heads,
        n_seq,
        tq,
        tk,
    } = dims;
    let c = q.nrows();
    assert_eq!(dq.shape(), q.shape(), "attention dq shape");
    assert_eq!(dk.shape(), k.shape(), "attention dk shape");
    assert_eq!(dv.shape(), v.shape(), "attention dv shape");
    assert_eq!(dout.shape(), q.shape(), "attention dout shape");
    assert!(dprob.len() >= tk * tq, "attention dprob scratch too small");
    if tk == 0 {
        return;
    }
    let dh = c / n_heads;
    let scale = T::from_f64(1.0 / (dh as f64).sqrt());
    for b in 0..n_seq {
        for h in 0..n_heads {
            let off = (b * n_heads + h) * tk * tq;
            let p = MatRef::from_column_major_slice(&probs[off..off + tk * tq], tk, tq);
            let qh = q.submatrix(h * dh, b * tq, dh, tq);
            let kh = k.submatrix(h * dh, b * tk, dh, tk);
            let vh = v.submatrix(h * dh, b * tk, dh, tk);
            let doh = dout.submatrix(h * dh, b * tq, dh, tq);
            // dV_h += dO_h Pᵀ
            gemm(
                dv.rb_mut().submatrix_mut(h * dh, b * tk, dh, tk),
                Accum::Add,
                doh,
                p.transpose(),
                T::ONE,
            );
            // dP = V_hᵀ dO_h, then softmax backward in place: dS = P ⊙ (dP - Σ P ⊙ dP)
            let mut ds = MatMut::from_column_major_slice_mut(&mut dprob[..tk * tq], tk, tq);
            gemm(ds.rb_mut(), Accum::Replace, vh.transpose(), doh, T::ONE);
            for i in 0..tq {
                let pi = col(p, i);
                let di = col_mut(&mut ds, i);
                let mut dot = T::ZERO;
                for (a, b) in pi.iter().zip(di.iter()) {
                    dot += *a * *b;
                }
                for (d, a) in di.iter_mut().zip(pi) {
                    *d = *a * (*d - dot);
                }
            }
            // S = scale Kᵀ Q: dQ_h += scale K_h dS, dK_h += scale Q_h dSᵀ
            gemm(
                dq.rb_mut().submatrix_mut(h * dh, b * tq, dh, tq),
                Accum::Add,
                kh,
                ds.rb(),
                scale,
            );
            gemm(
                dk.rb_mut().submatrix_mut(h * dh, b * tk, dh, tk),
                Accum::Add,
                qh,
                ds.rb().transpose(),
                scale,
            );
        }
    }
}

/// Softmax over the allowed entries of one query's score column; disallowed
/// entries (and every entry of a fully masked column) become 0.
fn masked_softmax<T: Scalar>(s: &mut [T], mask: &Mask, i: usize) {
    match mask {
        Mask::None => softmax_in_place(s),
        Mask::Causal => {
            let (head, tail) = s.split_at_mut((i + 1).min(s.len()));
            softmax_in_place(head);
            tail.fill(T::ZERO);
        }
        _ => {
            let mut any = false;
            let mut max = T::neg_infinity();
            for (j, x) in s.iter().enumerate() {
                if mask.allowed(i, j) {
                    any = true;
                    max = max.max(*x);
                }
            }
            if !any {
                s.fill(T::ZERO);
                return;
            }
            for (j, x) in s.iter_mut().enumerate() {
                *x = if mask.allowed(i, j) {
                    (*x - max).exp()
                } else {
                    T::ZERO
                };
            }
            let inv = T::ONE / sum_lanes(s);
            for x in s.iter_mut() {
                *x *= inv;
            }
        }
    }
}

/// [`softmax_in_place`] of every column of a column-major `(rows, len / rows)` score block:
/// column maxima, then the exponentials as one loop over the whole block, then per-column
/// sums. Bit for bit the per-column function (same operations per element, same sums).
#[inline(always)]
pub(crate) fn softmax_columns<T: Scalar>(s: &mut [T], rows: usize) {
    if rows == 0 {
        return;
    }
    let n = s.len() / rows;
    let mut maxes = [T::ZERO; 64];
    for start in (0..n).step_by(maxes.len()) {
        let cols = (n - start).min(maxes.len());
        let block = &mut s[start * rows..(start + cols) * rows];
        for (m, c) in maxes.iter_mut().zip(block.chunks_exact(rows)) {
            *m = max_lanes(c);
        }
        for (c, &m) in block.chunks_exact_mut(rows).zip(&maxes) {
            for x in c.iter_mut() {
                *x -= m;
            }
        }
        for x in block.iter_mut() {
            *x = x.exp();
        }
        for c in block.chunks_exact_mut(rows) {
            let inv = T::ONE / sum_lanes(c);
            for x in c.iter_mut() {
                *x *= inv;
            }
        }
    }
}

/// Plain softmax of a contiguous score slice (no-op on an empty slice).
#[inline]
pub(crate) fn softmax_in_place<T: Scalar>(s: &mut [T]) {
    if s.is_empty() {
        return;
    }
    let max = max_lanes(s);
    for x in s.iter_mut() {
        *x = (*x - max).exp();
    }
    let inv = T::ONE / sum_lanes(s);
    for x in s.iter_mut() {
        *x *= inv;
    }
}

/// Maximum of a non-empty slice, with 8 independent lanes so the loop vectorises.
#[inline(always)]
fn max_lanes<T: Scalar>(s: &[T]) -> T {
    let mut acc = [s[0]; 8];
    let mut chunks = s.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            acc[k] = if c[k] > acc[k] { c[k] } else { acc[k] };
        }
    }
    let mut m = acc[0];
    for &a in &acc[1..] {
        m = if a > m { a } else { m };
    }
    for &x in chunks.remainder() {
        m = if x > m { x } else { m };
    }
    m
}

/// Sum of a slice with 8 independent lanes so the loop vectorises.
#[inline(always)]
fn sum_lanes<T: Scalar>(s: &[T]) -> T {
    let mut acc = [T::ZERO; 8];
    let mut chunks = s.chunks_exact(8);
    for c in &mut chunks {
        for k in 0..8 {
            acc[k] += c[k];
        }
    }
    let mut total = T::ZERO;
    for a in acc {
        total += a;
    }
    for &x in chunks.remainder() {
        total += x;
    }
    total
}
