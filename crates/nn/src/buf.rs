//! Preallocated activation buffers and small view helpers shared by the layers.
//! This is where layer scratch memory lives; it is not a tensor library (no
//! broadcasting, no autograd): a `Buf` is a flat `Vec` viewed as a column-major
//! matrix of any shape that fits its capacity.

use crate::Scalar;
use faer::linalg::matmul::matmul;
use faer::prelude::ReborrowMut;
use faer::{Accum, MatMut, MatRef, Par};

/// A flat, preallocated buffer viewed as column-major `(rows, cols)` matrices.
///
/// Allocation happens only in [`Buf::new`]; views of any shape with
/// `rows * cols <= capacity` use a prefix of the storage, so one buffer sized
/// for the largest batch serves smaller ones without reallocating.
#[derive(Clone, Debug)]
pub struct Buf<T> {
    data: Vec<T>,
}

impl<T: Scalar> Buf<T> {
    /// Allocates `capacity` zeros.
    pub fn new(capacity: usize) -> Self {
        Self {
            data: vec![T::ZERO; capacity],
        }
    }
    pub fn capacity(&self) -> usize {
        self.data.len()
    }
    /// Column-major view of the first `rows * cols` elements.
    #[track_caller]
    pub fn mat(&self, rows: usize, cols: usize) -> MatRef<'_, T> {
        assert!(
            rows * cols <= self.data.len(),
            "buffer of capacity {} is too small for ({rows}, {cols})",
            self.data.len()
        );
        MatRef::from_column_major_slice(&self.data[..rows * cols], rows, cols)
    }
    /// Mutable column-major view of the first `rows * cols` elements.
    #[track_caller]
    pub fn mat_mut(&mut self, rows: usize, cols: usize) -> MatMut<'_, T> {
        assert!(
            rows * cols <= self.data.len(),
            "buffer of capacity {} is too small for ({rows}, {cols})",
            self.data.len()
        );
        MatMut::from_column_major_slice_mut(&mut self.data[..rows * cols], rows, cols)
    }
    /// The first `len` elements.
    pub fn slice(&self, len: usize) -> &[T] {
        &self.data[..len]
    }
    /// The first `len` elements, mutable.
    pub fn slice_mut(&mut self, len: usize) -> &mut [T] {
        &mut self.data[..len]
    }
}

/// Column `j` of a view whose row stride is 1, as a slice.
#[inline]
#[track_caller]
pub(crate) fn col<T>(m: MatRef<'_, T>, j: usize) -> &[T] {
    m.col(j)
        .try_as_col_major()
        .expect("activation views must have row stride 1")
        .as_slice()
}

/// Column `j` of a mutable view whose row stride is 1, as a slice.
#[inline]
#[track_caller]
pub(crate) fn col_mut<'a, T>(m: &'a mut MatMut<'_, T>, j: usize) -> &'a mut [T] {
    m.rb_mut()
        .col_mut(j)
        .try_as_col_major_mut()
        .expect("activation views must have row stride 1")
        .as_slice_mut()
}

/// `dst (+)= alpha * lhs * rhs` with faer, always `Par::Seq` (parallelism is the caller's).
///
/// Use this rather than calling faer's `matmul` directly: faer's AVX-512 kernels
/// can return with the upper vector state dirty, after which SSE-encoded code
/// (libm's `expf`/`exp`, measured here) runs 20-45x slower until the next
/// `vzeroupper`. This function issues one after every product.
#[inline]
#[track_caller]
pub fn gemm<T: Scalar>(
    dst: MatMut<'_, T>,
    accum: Accum,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    alpha: T,
) {
    matmul(dst, accum, lhs, rhs, alpha, Par::Seq);
    clear_upper_simd_state();
}

/// Clears the upper halves of the AVX registers (`vzeroupper`) where AVX exists;
/// a no-op elsewhere. Call after any faer routine if SSE-encoded math follows.
#[inline]
pub fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: AVX support was just checked; vzeroupper only clears the
            // upper register halves, which hold no live values between statements.
            unsafe { zeroupper() }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn zeroupper() {
    std::arch::x86_64::_mm256_zeroupper();
}

/// `dst += src`, elementwise.
#[inline]
#[track_caller]
pub(crate) fn add_assign<T: Scalar>(mut dst: MatMut<'_, T>, src: MatRef<'_, T>) {
    assert_eq!(dst.shape(), src.shape());
    for j in 0..src.ncols() {
        let s = col(src, j);
        let d = col_mut(&mut dst, j);
        for (d, s) in d.iter_mut().zip(s) {
            *d += *s;
        }
    }
}

/// `dst = src`, elementwise.
#[inline]
#[track_caller]
pub(crate) fn copy<T: Scalar>(mut dst: MatMut<'_, T>, src: MatRef<'_, T>) {
    assert_eq!(dst.shape(), src.shape());
    for j in 0..src.ncols() {
        col_mut(&mut dst, j).copy_from_slice(col(src, j));
    }
}

/// Sets every element to zero.
#[inline]
pub(crate) fn fill_zero<T: Scalar>(mut dst: MatMut<'_, T>) {
    for j in 0..dst.ncols() {
        col_mut(&mut dst, j).fill(T::ZERO);
    }
}

/// Logistic sigmoid.
#[inline(always)]
pub(crate) fn sigmoid<T: Scalar>(x: T) -> T {
    T::ONE / (T::ONE + (-x).exp())
}
