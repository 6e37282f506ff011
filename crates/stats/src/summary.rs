//! Order statistics of a sample: type-7 quantiles (linear interpolation, R's default)
//! and a compact [`Summary`] (mean, median, quartiles, extremes).
//! Descriptive only; intervals live in `binomial` and `bootstrap`.

use serde::{Deserialize, Serialize};

/// The type-7 quantile of an ascending sorted, non-empty, NaN-free slice:
/// h = (n − 1) q, x[⌊h⌋] + (h − ⌊h⌋)(x[⌊h⌋+1] − x[⌊h⌋]). Returns NaN for an empty
/// slice or q outside [0, 1].
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() || !(0.0..=1.0).contains(&q) {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Location and spread of a sample; quartiles are type-7.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub median: f64,
    /// First quartile (25 %).
    pub q1: f64,
    /// Third quartile (75 %).
    pub q3: f64,
    /// q3 − q1.
    pub iqr: f64,
    /// 95th percentile.
    pub p95: f64,
    pub min: f64,
    pub max: f64,
}

impl Summary {
    /// Summarises the finite values of `values` (NaN and ±∞ are skipped);
    /// `None` when no finite value remains.
    pub fn of(values: &[f64]) -> Option<Summary> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let q1 = quantile_sorted(&v, 0.25);
        let q3 = quantile_sorted(&v, 0.75);
        Some(Summary {
            n,
            mean: v.iter().sum::<f64>() / n as f64,
            median: quantile_sorted(&v, 0.5),
            q1,
            q3,
            iqr: q3 - q1,
            p95: quantile_sorted(&v, 0.95),
            min: v[0],
            max: v[n - 1],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn type_seven_quantiles_interpolate_linearly() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile_sorted(&v, 0.5), 2.5);
        assert_eq!(quantile_sorted(&v, 0.25), 1.75);
        assert_eq!(quantile_sorted(&v, 1.0), 4.0);
        assert!(quantile_sorted(&[], 0.5).is_nan());
        assert!(quantile_sorted(&v, 1.1).is_nan());
    }

    #[test]
    fn summary_of_an_empty_or_non_finite_sample_is_none() {
        assert!(Summary::of(&[]).is_none());
        assert!(Summary::of(&[f64::NAN]).is_none());
        let s = Summary::of(&[5.0, 1.0, f64::NAN, 3.0]).unwrap();
        assert_eq!((s.n, s.median, s.min, s.max), (3, 3.0, 1.0, 5.0));
        assert_eq!(s.iqr, 2.0);
    }
}
