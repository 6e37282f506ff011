//! Special functions behind the exact intervals: log-gamma, the regularised
//! incomplete beta and gamma functions, their inverses and the normal quantile.
//! Self-contained f64 math (no allocation, no IO); not a general numerics library.

use std::f64::consts::PI;

/// Relative tolerance of the continued fractions and series.
const EPS: f64 = 1e-15;
/// Smallest magnitude kept in the modified Lentz algorithm.
const FPMIN: f64 = 1e-300;
/// Iteration cap of the continued fractions and series.
const MAX_ITER: usize = 100_000;

/// Natural log of the gamma function, ln Γ(x), for x > 0 (Lanczos, g = 7, n = 9;
/// relative error ~1e-15). Uses the reflection formula for x < 0.5.
/// Returns +∞ at the poles (x = 0, -1, -2, ...) and NaN for NaN.
pub fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x.is_nan() {
        return f64::NAN;
    }
    if x <= 0.0 && x == x.floor() {
        return f64::INFINITY;
    }
    if x < 0.5 {
        // Γ(x) Γ(1-x) = π / sin(πx)
        return (PI / (PI * x).sin()).abs().ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// ln B(a, b) = ln Γ(a) + ln Γ(b) − ln Γ(a + b).
pub fn ln_beta(a: f64, b: f64) -> f64 {
    ln_gamma(a) + ln_gamma(b) - ln_gamma(a + b)
}

/// Continued fraction of the incomplete beta (modified Lentz; Numerical Recipes `betacf`).
fn beta_cf(a: f64, b: f64, x: f64) -> f64 {
    let qab = a + b;
    let qap = a + 1.0;
    let qam = a - 1.0;
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < FPMIN {
        d = FPMIN;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..MAX_ITER {
        let m = m as f64;
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        if d.abs() < FPMIN {
            d = FPMIN;
        }
        c = 1.0 + aa / c;
        if c.abs() < FPMIN {
            c = FPMIN;
        }
        d = 1.0 / d;
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        if d.abs() < FPMIN {
            d = FPMIN;
        }
        c = 1.0 + aa / c;
        if c.abs() < FPMIN {
            c = FPMIN;
        }
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < EPS {
            break;
        }
    }
    h
}

/// Regularised incomplete beta function I_x(a, b) = B(x; a, b) / B(a, b),
/// for a > 0, b > 0, x in [0, 1]. Returns NaN outside that domain.
pub fn inc_beta(a: f64, b: f64, x: f64) -> f64 {
    if !(a > 0.0 && b > 0.0 && (0.0..=1.0).contains(&x)) || a.is_infinite() || b.is_infinite() {
        return f64::NAN;
    }
    if x == 0.0 {
        return 0.0;
    }
    if x == 1.0 {
        return 1.0;
    }
    let ln_front = a * x.ln() + b * (1.0 - x).ln() - ln_beta(a, b);
    let front = ln_front.exp();
    // The continued fraction converges fast for x < (a+1)/(a+b+2); use symmetry otherwise.
    if x < (a + 1.0) / (a + b + 2.0) {
        (front * beta_cf(a, b, x) / a).clamp(0.0, 1.0)
    } else {
        (1.0 - front * beta_cf(b, a, 1.0 - x) / b).clamp(0.0, 1.0)
    }
}

/// Inverse of the regularised incomplete beta in x: the x with I_x(a, b) = p.
/// Bisection (I_x is monotone in x, so it cannot diverge) on the half of [0, 1]
/// holding the root, via I_x(a, b) = 1 − I_{1−x}(b, a), to 4e-16 relative width. Returns NaN for bad arguments.
pub fn inv_inc_beta(p: f64, a: f64, b: f64) -> f64 {
    if !(a > 0.0 && b > 0.0 && (0.0..=1.0).contains(&p)) || a.is_infinite() || b.is_infinite() {
        return f64::NAN;
    }
    if p == 0.0 {
        return 0.0;
    }
    if p == 1.0 {
        return 1.0;
    }
    // Solve on the side of 1/2 where the root lies, so small tails keep relative precision.
    if p > inc_beta(a, b, 0.5) {
        return 1.0 - bisect_inc_beta(1.0 - p, b, a);
    }
    bisect_inc_beta(p, a, b)
}

/// Bisection for I_x(a, b) = p with x in [0, 1/2] (the caller ensures the root is there).
fn bisect_inc_beta(p: f64, a: f64, b: f64) -> f64 {
    let (mut lo, mut hi) = (0.0_f64, 0.5_f64);
    for _ in 0..2_000 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if inc_beta(a, b, mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 4e-16 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Lower regularised incomplete gamma P(a, x) = γ(a, x) / Γ(a), for a > 0, x ≥ 0.
/// Series for x < a + 1, continued fraction otherwise (Numerical Recipes `gser`/`gcf`).
pub fn inc_gamma_p(a: f64, x: f64) -> f64 {
    if !(a > 0.0 && x >= 0.0) {
        return f64::NAN;
    }
    if x == 0.0 {
        return 0.0;
    }
    if x < a + 1.0 {
        gamma_series(a, x)
    } else {
        1.0 - gamma_cf(a, x)
    }
}

/// Upper regularised incomplete gamma Q(a, x) = 1 − P(a, x), computed without cancellation.
pub fn inc_gamma_q(a: f64, x: f64) -> f64 {
    if !(a > 0.0 && x >= 0.0) {
        return f64::NAN;
    }
    if x == 0.0 {
        return 1.0;
    }
    if x < a + 1.0 {
        1.0 - gamma_series(a, x)
    } else {
        gamma_cf(a, x)
    }
}

fn gamma_series(a: f64, x: f64) -> f64 {
    let mut ap = a;
    let mut del = 1.0 / a;
    let mut sum = del;
    for _ in 0..MAX_ITER {
        ap += 1.0;
        del *= x / ap;
        sum += del;
        if del.abs() < sum.abs() * EPS {
            break;
        }
    }
    (sum.ln() - x + a * x.ln() - ln_gamma(a)).exp()
}

fn gamma_cf(a: f64, x: f64) -> f64 {
    let mut b = x + 1.0 - a;
    let mut c = 1.0 / FPMIN;
    let mut d = 1.0 / b;
    let mut h = d;
    for i in 1..MAX_ITER {
        let an = -(i as f64) * (i as f64 - a);
        b += 2.0;
        d = an * d + b;
        if d.abs() < FPMIN {
            d = FPMIN;
        }
        c = b + an / c;
        if c.abs() < FPMIN {
            c = FPMIN;
        }
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < EPS {
            break;
        }
    }
    (-x + a * x.ln() - ln_gamma(a)).exp() * h
}

/// Complementary error function erfc(x) = Q(1/2, x²) for x ≥ 0, 2 − erfc(−x) otherwise.
pub fn erfc(x: f64) -> f64 {
    if x.is_nan() {
        return f64::NAN;
    }
    if x >= 0.0 {
        inc_gamma_q(0.5, x * x)
    } else {
        2.0 - inc_gamma_q(0.5, x * x)
    }
}

/// Standard normal CDF Φ(x) = erfc(−x/√2)/2.
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// Standard normal quantile Φ⁻¹(p) for p in (0, 1): Acklam's rational approximation
/// (relative error 1.2e-9) polished by two Newton steps on [`normal_cdf`].
/// Returns −∞ at 0, +∞ at 1 and NaN outside [0, 1].
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    if p.is_nan() || !(0.0..=1.0).contains(&p) {
        return f64::NAN;
    }
    if p == 0.0 {
        return f64::NEG_INFINITY;
    }
    if p == 1.0 {
        return f64::INFINITY;
    }
    let p_low = 0.02425;
    let mut x = if p < p_low {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - p_low {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        let q = (-2.0 * (1.0 - p).ln()).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    for _ in 0..2 {
        let pdf = (-0.5 * x * x).exp() / (2.0 * PI).sqrt();
        if pdf <= 0.0 {
            break;
        }
        let step = (normal_cdf(x) - p) / pdf;
        if !step.is_finite() {
            break;
        }
        x -= step;
    }
    x
}

/// ln C(n, k), the log binomial coefficient (exact enough for n up to ~1e12).
pub fn ln_choose(n: u64, k: u64) -> f64 {
    if k > n {
        return f64::NEG_INFINITY;
    }
    ln_gamma(n as f64 + 1.0) - ln_gamma(k as f64 + 1.0) - ln_gamma((n - k) as f64 + 1.0)
}

/// Binomial lower tail P(X ≤ k) for X ~ Bin(n, p), via I_{1−p}(n − k, k + 1).
pub fn binomial_cdf(k: u64, n: u64, p: f64) -> f64 {
    if !(0.0..=1.0).contains(&p) {
        return f64::NAN;
    }
    if k >= n {
        return 1.0;
    }
    inc_beta((n - k) as f64, k as f64 + 1.0, 1.0 - p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + b.abs())
    }

    #[test]
    fn ln_gamma_matches_factorials_and_half_integers() {
        let mut fact = 1.0_f64;
        for n in 1..30u32 {
            assert!(close(ln_gamma(n as f64), fact.ln(), 1e-13), "n = {n}");
            fact *= n as f64;
        }
        assert!(close(ln_gamma(0.5), PI.sqrt().ln(), 1e-14));
        assert!(close(ln_gamma(1.5), (PI.sqrt() / 2.0).ln(), 1e-14));
        assert!(ln_gamma(0.0).is_infinite());
    }

    #[test]
    fn incomplete_beta_matches_closed_forms() {
        // I_x(1, 1) = x, I_x(a, 1) = x^a, I_x(1, b) = 1 - (1-x)^b, I_x(2,2) = 3x^2 - 2x^3.
        for &x in &[1e-6, 0.01, 0.2, 0.5, 0.77, 0.999] {
            assert!(close(inc_beta(1.0, 1.0, x), x, 1e-13));
            assert!(close(inc_beta(3.5, 1.0, x), x.powf(3.5), 1e-12));
            assert!(close(inc_beta(1.0, 7.0, x), 1.0 - (1.0 - x).powi(7), 1e-12));
            assert!(close(
                inc_beta(2.0, 2.0, x),
                3.0 * x * x - 2.0 * x * x * x,
                1e-12
            ));
        }
        assert!(inc_beta(-1.0, 1.0, 0.5).is_nan());
        assert!(inc_beta(1.0, 1.0, 1.5).is_nan());
    }

    #[test]
    fn incomplete_beta_inverse_round_trips_over_a_grid() {
        for &(a, b) in &[
            (0.5, 0.5),
            (1.0, 20.0),
            (3.0, 48.0),
            (50.0, 1.0),
            (400.0, 1200.0),
        ] {
            for &p in &[1e-9, 0.025, 0.3, 0.5, 0.975, 1.0 - 1e-6] {
                let x = inv_inc_beta(p, a, b);
                let back = inc_beta(a, b, x);
                assert!(
                    (back - p).abs() < 1e-10,
                    "a={a} b={b} p={p} x={x} back={back}"
                );
            }
        }
    }

    #[test]
    fn normal_quantile_hits_textbook_values() {
        assert!(close(normal_quantile(0.975), 1.959_963_984_540_054, 1e-12));
        assert!(close(normal_quantile(0.5), 0.0, 1e-14));
        assert!(close(
            normal_quantile(0.001),
            -3.090_232_306_167_813_5,
            1e-11
        ));
        assert!(close(normal_cdf(1.0), 0.841_344_746_068_542_9, 1e-13));
        assert!(normal_quantile(1.5).is_nan());
    }

    #[test]
    fn binomial_cdf_equals_the_direct_sum() {
        let (n, p) = (37u64, 0.3_f64);
        let mut acc = 0.0;
        for k in 0..n {
            acc += (ln_choose(n, k) + k as f64 * p.ln() + (n - k) as f64 * (1.0 - p).ln()).exp();
            assert!((binomial_cdf(k, n, p) - acc).abs() < 1e-12, "k = {k}");
        }
    }
}
