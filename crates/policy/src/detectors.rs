//! Policy-side detector scores computed at commit time from Q extra samples of the same call
//! (baselines for the verifier). Not the feature probe (a trained classifier: see `probe`).
//! All take chunks in normalized action units, `(H, M)` each.

use crate::sampler::FlowPath;

/// Monte Carlo action entropy under a diagonal Gaussian fitted to Q samples: the mean over
/// entries (h, m) of ½ log(2πe σ²_{h,m}), σ² floored at `var_floor`. Higher = less certain.
pub fn mc_action_entropy(samples: &[Vec<f32>], var_floor: f32) -> f32 {
    let var = per_entry_variance(samples);
    if var.is_empty() {
        return f32::NAN;
    }
    let c = 0.5 * (2.0 * std::f32::consts::PI * std::f32::consts::E).ln();
    var.iter()
        .map(|v| c + 0.5 * v.max(var_floor).ln())
        .sum::<f32>()
        / var.len() as f32
}

/// Sampling disagreement: the mean pairwise RMS distance between the Q sampled chunks.
pub fn sampling_disagreement(samples: &[Vec<f32>]) -> f32 {
    let q = samples.len();
    if q < 2 {
        return f32::NAN;
    }
    let mut total = 0.0f64;
    let mut pairs = 0usize;
    for i in 0..q {
        for j in i + 1..q {
            let d: f64 = samples[i]
                .iter()
                .zip(&samples[j])
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum();
            total += (d / samples[i].len().max(1) as f64).sqrt();
            pairs += 1;
        }
    }
    (total / pairs as f64) as f32
}

/// Flow-path variance: the variance of the velocity over integration steps, averaged over
/// entries and over the given paths. A straight (confident) flow has constant velocity and
/// scores 0; a curving path, where the field changes its mind, scores high.
pub fn flow_path_variance(paths: &[FlowPath]) -> f32 {
    let mut total = 0.0f64;
    let mut count = 0usize;
    for p in paths {
        let steps = p.velocities.len();
        if steps < 2 {
            continue;
        }
        let n = p.velocities[0].len();
        for i in 0..n {
            let mean: f64 = p.velocities.iter().map(|v| v[i] as f64).sum::<f64>() / steps as f64;
            let var: f64 = p
                .velocities
                .iter()
                .map(|v| (v[i] as f64 - mean).powi(2))
                .sum::<f64>()
                / steps as f64;
            total += var;
            count += 1;
        }
    }
    if count == 0 {
        f32::NAN
    } else {
        (total / count as f64) as f32
    }
}

fn per_entry_variance(samples: &[Vec<f32>]) -> Vec<f32> {
    let q = samples.len();
    if q < 2 {
        return Vec::new();
    }
    let n = samples[0].len();
    (0..n)
        .map(|i| {
            let mean = samples.iter().map(|s| s[i]).sum::<f32>() / q as f32;
            samples.iter().map(|s| (s[i] - mean).powi(2)).sum::<f32>() / (q - 1) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_grow_with_the_spread_of_the_samples() {
        let tight: Vec<Vec<f32>> = (0..8).map(|q| vec![0.01 * q as f32; 20]).collect();
        let wide: Vec<Vec<f32>> = (0..8).map(|q| vec![0.5 * q as f32; 20]).collect();
        assert!(mc_action_entropy(&wide, 1e-6) > mc_action_entropy(&tight, 1e-6));
        assert!(sampling_disagreement(&wide) > sampling_disagreement(&tight));
        assert!(sampling_disagreement(&tight[..1]).is_nan());
    }

    #[test]
    fn a_straight_flow_has_zero_path_variance() {
        let straight = FlowPath {
            velocities: vec![vec![1.0; 4]; 10],
        };
        let curved = FlowPath {
            velocities: (0..10).map(|k| vec![k as f32; 4]).collect(),
        };
        assert_eq!(flow_path_variance(&[straight]), 0.0);
        assert!(flow_path_variance(&[curved]) > 1.0);
    }
}
