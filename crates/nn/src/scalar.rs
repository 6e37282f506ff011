//! The scalar type every layer is generic over: `f32` for deployment, `f64`
//! for finite-difference gradient checks. Not a numeric tower: only what the
//! layers need on top of faer's `RealField`.

use core::fmt::Debug;
use faer::traits::RealField;

/// A real scalar usable by every layer (implemented for `f32` and `f64`).
///
/// Arithmetic comes from faer's `RealField` (which includes `num_traits::NumAssign`);
/// the transcendental functions and conversions below are the rest. For `f32`,
/// `exp` and `tanh` are this crate's branch-free [`exp_f32`] / [`tanh_f32`]
/// (they vectorise and avoid libm); for `f64` they are libm's.
pub trait Scalar: RealField + Copy + Default + Debug + Send + Sync + 'static {
    /// safetensors dtype name of this type (`"F32"` / `"F64"`).
    const DTYPE: &'static str;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn tanh(self) -> Self;
    fn sqrt(self) -> Self;
    fn sin(self) -> Self;
    fn cos(self) -> Self;
    fn abs(self) -> Self;
    fn max(self, other: Self) -> Self;
    fn min(self, other: Self) -> Self;
    fn neg_infinity() -> Self;
    const ZERO: Self;
    const ONE: Self;
}

macro_rules! impl_scalar {
    ($t:ty, $dtype:literal, $exp:path, $tanh:path) => {
        impl Scalar for $t {
            const DTYPE: &'static str = $dtype;
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            #[inline(always)]
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn exp(self) -> Self {
                $exp(self)
            }
            #[inline(always)]
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            #[inline(always)]
            fn tanh(self) -> Self {
                $tanh(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn sin(self) -> Self {
                <$t>::sin(self)
            }
            #[inline(always)]
            fn cos(self) -> Self {
                <$t>::cos(self)
            }
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
            #[inline(always)]
            fn max(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline(always)]
            fn min(self, other: Self) -> Self {
                <$t>::min(self, other)
            }
            #[inline(always)]
            fn neg_infinity() -> Self {
                <$t>::NEG_INFINITY
            }
        }
    };
}

impl_scalar!(f32, "F32", exp_f32, tanh_f32);
impl_scalar!(f64, "F64", f64::exp, f64::tanh);

/// `e^x` in f32 without a libm call (branch-free, so loops over it vectorise):
/// Cody-Waite reduction `x = n ln2 + r`, degree-7 Taylor polynomial on
/// |r| ≤ ln2/2 (truncation < 1e-8 relative), scaled by 2^n. Within a few ulp of
/// libm; 0 below -87.3 (no subnormals), +inf above 88, NaN stays NaN. f64 keeps
/// libm's `exp` so that gradient checks run against the exact function.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let xc = x.clamp(-87.3, 88.0);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // The low mantissa bits of t hold n; integer ops only (vectorises).
    // NaN: p is NaN, so the product stays NaN whatever pow2 is.
    let n_int = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let pow2 = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    let y = p * pow2;
    let y = if x < -87.3 { 0.0 } else { y };
    if x > 88.0 {
        f32::INFINITY
    } else {
        y
    }
}

/// `tanh x` in f32 from [`exp_f32`]: `(1 - e^{-2|x|}) / (1 + e^{-2|x|})` with the
/// sign restored, and an odd Taylor series for |x| < 0.04 to avoid cancellation
/// (both computed, one selected: branch-free).
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let a = x.abs();
    let e = exp_f32(-2.0 * a);
    let series = {
        let x2 = x * x;
        x * (1.0 + x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0))))
    };
    let t = ((1.0 - e) / (1.0 + e)).copysign(x);
    if a < 0.04 {
        series
    } else {
        t
    }
}
