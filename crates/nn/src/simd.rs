//! Runtime dispatch of elementwise loops to the widest vector extension the CPU has.
//!
//! The crate is built for the baseline x86-64 target (SSE2), so the elementwise loops
//! (GELU, SiLU, softmax exponentials, ...) vectorise four lanes wide. [`dispatch`] runs a
//! closure inside a function compiled with AVX-512F or AVX2 enabled, so that the inlined loop
//! body is vectorised 16 or 8 lanes wide. Only basic IEEE operations are used in those loops
//! (`+ − × ÷`, comparisons, bit casts; no fused multiply-add, which LLVM never forms without
//! a fast-math flag), each lane computes the same operations in the same order, so the results
//! are bit for bit those of the baseline build on every path. Faer's own kernels dispatch
//! themselves and are unaffected.

#[cfg(target_arch = "x86_64")]
use std::sync::OnceLock;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

/// The widest level this CPU supports (detected once). `CHECKVLA_SIMD=baseline` forces the
/// baseline path (for comparisons).
pub fn level() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        static LEVEL: OnceLock<Level> = OnceLock::new();
        *LEVEL.get_or_init(|| {
            if std::env::var("CHECKVLA_SIMD").is_ok_and(|v| v == "baseline") {
                Level::Baseline
            } else if std::arch::is_x86_feature_detected!("avx512f") {
                Level::Avx512
            } else if std::arch::is_x86_feature_detected!("avx2") {
                Level::Avx2
            } else {
                Level::Baseline
            }
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Level::Baseline
    }
}

/// Runs `f` compiled for [`level`]. `f` should be a small closure around an
/// `#[inline(always)]` loop, so that the loop is compiled inside the wider function.
#[inline(always)]
pub fn dispatch<R>(f: impl FnOnce() -> R) -> R {
    dispatch_at(level(), f)
}

/// [`dispatch`] at a given level (at most the CPU's: a wider level falls back to
/// [`level`]).
#[inline(always)]
pub fn dispatch_at<R>(want: Level, f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        let have = level();
        let ok = |l: Level| {
            matches!(
                (l, have),
                (Level::Baseline, _)
                    | (Level::Avx2, Level::Avx2 | Level::Avx512)
                    | (Level::Avx512, Level::Avx512)
            )
        };
        let use_level = if ok(want) { want } else { have };
        match use_level {
            // SAFETY: the CPU supports the enabled features (checked by `level`)
            Level::Avx512 => unsafe { run_avx512(f) },
            // SAFETY: as above
            Level::Avx2 => unsafe { run_avx2(f) },
            Level::Baseline => f(),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = want;
        f()
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,avx")]
unsafe fn run_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx")]
unsafe fn run_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;
    use rand::{Rng, SeedableRng};

    /// Inputs across the functions' ranges, with the clamping and series edges.
    fn inputs(rows: usize, cols: usize, seed: u64) -> Mat<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let special = [
            0.0f32, -0.0, 1e-6, -1e-6, 0.039, 0.041, 9.5, -9.5, 88.5, -88.5, 200.0,
        ];
        Mat::from_fn(rows, cols, |i, j| {
            let k = i * cols + j;
            if k < special.len() {
                special[k]
            } else {
                rng.gen_range(-6.0..6.0)
            }
        })
    }

    fn bits(m: &Mat<f32>) -> Vec<u32> {
        (0..m.ncols())
            .flat_map(|j| (0..m.nrows()).map(move |i| (i, j)))
            .map(|(i, j)| m[(i, j)].to_bits())
            .collect()
    }

    #[test]
    fn wide_paths_give_the_baseline_results_bit_for_bit() {
        let (r, c) = (37, 5);
        let x = inputs(r, c, 1);
        let d = inputs(r, c, 2);
        let run = |lvl: Level| {
            let mut out = [Mat::<f32>::zeros(r, c), Mat::<f32>::zeros(r, c)];
            let mut grads = [Mat::<f32>::zeros(r, c), Mat::<f32>::zeros(r, c)];
            dispatch_at(lvl, || {
                crate::gelu::gelu_forward_body(out[0].as_mut(), x.as_ref());
                crate::silu::silu_forward_body(out[1].as_mut(), x.as_ref());
                crate::gelu::gelu_backward_body(grads[0].as_mut(), d.as_ref(), x.as_ref());
                crate::silu::silu_backward_body(grads[1].as_mut(), d.as_ref(), x.as_ref());
            });
            let mut scores: Vec<f32> = (0..r * c).map(|k| x[(k % r, k / r)]).collect();
            scores[3] = 80.0; // a large logit next to tiny ones
            dispatch_at(lvl, || crate::attention::softmax_columns(&mut scores, r));
            let mut v: Vec<u32> = out.iter().chain(&grads).flat_map(bits).collect();
            v.extend(scores.iter().map(|s| s.to_bits()));
            v
        };
        let base = run(Level::Baseline);
        assert_eq!(base, run(level()), "widest level {:?}", level());
        #[cfg(target_arch = "x86_64")]
        assert_eq!(base, run(Level::Avx2));
    }

    #[test]
    fn column_block_softmax_equals_the_per_column_softmax() {
        let (r, c) = (19, 70); // more columns than one block of maxima
        let x = inputs(r, c, 3);
        let mut a: Vec<f32> = (0..r * c).map(|k| x[(k % r, k / r)]).collect();
        let mut b = a.clone();
        crate::attention::softmax_columns(&mut a, r);
        for col in b.chunks_exact_mut(r) {
            crate::attention::softmax_in_place(col);
        }
        assert_eq!(
            a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn side_by_side_layernorm_statistics_equal_column_by_column_ones() {
        let (r, c) = (64, 47); // blocks of 16, 8 and 4 lanes and a remainder
        let x = inputs(r, c, 4);
        let mut whole = crate::LnCache::<f32>::new(c);
        dispatch(|| crate::layernorm::layernorm_stats_body(&mut whole, x.as_ref(), 1e-5));
        for j in 0..c {
            let mut one = crate::LnCache::<f32>::new(1);
            crate::layernorm::layernorm_stats_body(&mut one, x.as_ref().subcols(j, 1), 1e-5);
            assert_eq!(
                whole.mean.slice(c)[j].to_bits(),
                one.mean.slice(1)[0].to_bits()
            );
            assert_eq!(
                whole.rstd.slice(c)[j].to_bits(),
                one.rstd.slice(1)[0].to_bits()
            );
        }
    }
}
