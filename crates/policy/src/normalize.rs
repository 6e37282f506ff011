//! Per-channel action normalisation fitted on demonstrations: the policy models standardized
//! actions (a − mean) / std; the environment sees actions in its own [−1, 1] units.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionNormalizer {
    pub mean: Vec<f32>, // (M)
    pub std: Vec<f32>,  // (M)
}

impl ActionNormalizer {
    /// Fit on rows of `actions` `(N, M)`; std is floored at `min_std` so constant channels stay finite.
    pub fn fit(actions: &[f32], action_dim: usize, min_std: f32) -> ActionNormalizer {
        let n = actions.len() / action_dim.max(1);
        let mut mean = vec![0.0f64; action_dim];
        let mut sq = vec![0.0f64; action_dim];
        for row in actions.chunks_exact(action_dim) {
            for (c, &a) in row.iter().enumerate() {
                mean[c] += a as f64;
                sq[c] += (a as f64) * (a as f64);
            }
        }
        let nn = n.max(1) as f64;
        let mean_f: Vec<f32> = mean.iter().map(|m| (m / nn) as f32).collect();
        let std: Vec<f32> = (0..action_dim)
            .map(|c| {
                let m = mean[c] / nn;
                ((sq[c] / nn - m * m).max(0.0).sqrt() as f32).max(min_std)
            })
            .collect();
        ActionNormalizer { mean: mean_f, std }
    }

    pub fn identity(action_dim: usize) -> ActionNormalizer {
        ActionNormalizer {
            mean: vec![0.0; action_dim],
            std: vec![1.0; action_dim],
        }
    }

    pub fn action_dim(&self) -> usize {
        self.mean.len()
    }

    /// In place, rows of `(·, M)`.
    pub fn normalize(&self, actions: &mut [f32]) {
        let m = self.mean.len();
        for (i, a) in actions.iter_mut().enumerate() {
            let c = i % m;
            *a = (*a - self.mean[c]) / self.std[c];
        }
    }

    /// In place, rows of `(·, M)`.
    pub fn denormalize(&self, actions: &mut [f32]) {
        let m = self.mean.len();
        for (i, a) in actions.iter_mut().enumerate() {
            let c = i % m;
            *a = *a * self.std[c] + self.mean[c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalize_then_denormalize_round_trips_and_standardizes() {
        let a: Vec<f32> = (0..300)
            .map(|i| ((i * 13) % 17) as f32 * 0.1 - (i % 3) as f32)
            .collect();
        let n = ActionNormalizer::fit(&a, 3, 1e-3);
        let mut b = a.clone();
        n.normalize(&mut b);
        let mean0: f32 = b.iter().step_by(3).sum::<f32>() / 100.0;
        assert!(mean0.abs() < 1e-4);
        n.denormalize(&mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5);
        }
        let constant = ActionNormalizer::fit(&[0.5; 10], 1, 1e-3);
        assert_eq!(constant.std[0], 1e-3);
    }
}
