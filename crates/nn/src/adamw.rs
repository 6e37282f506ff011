//! AdamW: Adam with bias correction and decoupled weight decay, applied to a
//! whole [`ParamStore`]; tensors whose `decay` flag is false (biases, norms,
//! embeddings, gate biases) are not decayed. Learning-rate schedules are the caller's.

use crate::{ParamStore, Scalar};
use serde::{Deserialize, Serialize};

/// AdamW hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    /// Learning rate (paper: 3e-4 for the world model, 1e-4 for the risk head).
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay: `θ ← θ - lr · wd · θ` for decayed tensors.
    pub weight_decay: f64,
    /// Global gradient-norm clip applied by [`AdamW::step`]; `None` disables it.
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: Some(1.0),
        }
    }
}

/// Optimiser state: first and second moments for every parameter of one store.
#[derive(Clone, Debug)]
pub struct AdamW<T> {
    pub cfg: AdamWConfig,
    /// Number of steps taken.
    pub t: u64,
    m: Vec<T>, // (n_params)
    v: Vec<T>, // (n_params)
}

/// What one [`AdamW::step`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Whether the gradients were scaled down.
    pub clipped: bool,
}

impl<T: Scalar> AdamW<T> {
    /// Zeroed moments for `store` (allocates; `step` does not).
    pub fn new(cfg: AdamWConfig, store: &ParamStore<T>) -> Self {
        Self {
            cfg,
            t: 0,
            m: vec![T::ZERO; store.n_params()],
            v: vec![T::ZERO; store.n_params()],
        }
    }

    /// The first and second moments (one per parameter, in store order), for saving a
    /// training run that can be resumed.
    pub fn moments(&self) -> (&[T], &[T]) {
        (&self.m, &self.v)
    }

    /// Restores the step count and moments saved by [`AdamW::moments`]; refuses moments of
    /// another length than this optimiser's store.
    pub fn restore(&mut self, t: u64, m: &[T], v: &[T]) -> Result<(), String> {
        if m.len() != self.m.len() || v.len() != self.v.len() {
            return Err(format!(
                "optimiser moments of {} and {} values, the store has {} parameters",
                m.len(),
                v.len(),
                self.m.len()
            ));
        }
        self.t = t;
        self.m.copy_from_slice(m);
        self.v.copy_from_slice(v);
        Ok(())
    }

    /// Clips the gradients (if configured) and updates every parameter.
    /// Gradients are left in place; call [`ParamStore::zero_grad`] before the next backward.
    pub fn step(&mut self, store: &mut ParamStore<T>) -> StepStats {
        assert_eq!(
            self.m.len(),
            store.n_params(),
            "optimiser built for another store"
        );
        let (grad_norm, clipped) = match self.cfg.max_grad_norm {
            Some(max) => {
                let norm = store.clip_grad_norm(max);
                (norm, norm > max)
            }
            None => (store.grad_norm(), false),
        };
        self.t += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - c.beta2.powi(self.t.min(i32::MAX as u64) as i32);
        let (b1, b2) = (T::from_f64(c.beta1), T::from_f64(c.beta2));
        let (one_b1, one_b2) = (T::from_f64(1.0 - c.beta1), T::from_f64(1.0 - c.beta2));
        let step = T::from_f64(c.lr / bc1);
        let inv_sqrt_bc2 = T::from_f64(1.0 / bc2.sqrt());
        let eps = T::from_f64(c.eps);
        let decay = T::from_f64(1.0 - c.lr * c.weight_decay);
        let (infos, value, grad) = store.parts_mut();
        for info in infos {
            let r = info.offset..info.offset + info.len;
            let (w, g) = (&mut value[r.clone()], &grad[r.clone()]);
            let (m, v) = (&mut self.m[r.clone()], &mut self.v[r]);
            for i in 0..w.len() {
                m[i] = b1 * m[i] + one_b1 * g[i];
                v[i] = b2 * v[i] + one_b2 * g[i] * g[i];
                if info.decay {
                    w[i] *= decay;
                }
                w[i] -= step * m[i] / (v[i].sqrt() * inv_sqrt_bc2 + eps);
            }
        }
        StepStats { grad_norm, clipped }
    }
}
