//! Shared helpers of the test suite: seeded random data and a finite-difference
//! harness that checks every parameter tensor and every input of a layer.

use checkvla_nn::gradcheck::{check_gradient, Tolerance};
use checkvla_nn::ParamStore;
use faer::{MatMut, MatRef};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn randv(rng: &mut impl Rng, n: usize, scale: f64) -> Vec<f64> {
    (0..n).map(|_| rng.gen_range(-scale..scale)).collect()
}

pub fn view(v: &[f64], r: usize, c: usize) -> MatRef<'_, f64> {
    MatRef::from_column_major_slice(&v[..r * c], r, c)
}

pub fn view_mut(v: &mut [f64], r: usize, c: usize) -> MatMut<'_, f64> {
    MatMut::from_column_major_slice_mut(&mut v[..r * c], r, c)
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Replaces every parameter with Uniform(-scale, scale) so that no gradient is
/// trivially zero (AdaLN starts at zero, for instance).
pub fn randomize(store: &mut ParamStore<f64>, rng: &mut impl Rng, scale: f64) {
    for v in store.values_mut() {
        *v = rng.gen_range(-scale..scale);
    }
}

/// A layer under a finite-difference check, with the scalar loss `Σ w ⊙ outputs`.
pub trait Case {
    fn store(&mut self) -> &mut ParamStore<f64>;
    /// Runs forward and returns the loss.
    fn loss(&mut self) -> f64;
    /// Runs forward and backward with `dout = w`, accumulating into the store's
    /// gradients, and returns the gradients of the inputs (name, values).
    fn backward(&mut self) -> Vec<(String, Vec<f64>)>;
    /// The values of input `k`, in the order `backward` returns them.
    fn input(&mut self, k: usize) -> &mut [f64];
}

/// Checks every parameter tensor and every input of `case` against central
/// differences, and that a second backward doubles the parameter gradients.
pub fn check_case(case: &mut impl Case, tol: Tolerance) {
    case.store().zero_grad();
    let inputs = case.backward();
    let grads = case.store().grads().to_vec();
    let _ = case.backward();
    for (a, b) in case.store().grads().iter().zip(&grads) {
        assert!(
            (a - 2.0 * b).abs() <= 1e-12 * (1.0 + b.abs()),
            "backward must accumulate into gradients: {a} vs 2 x {b}"
        );
    }
    let infos = case.store().infos().to_vec();
    for info in &infos {
        let r = info.offset..info.offset + info.len;
        let r2 = r.clone();
        check_gradient(
            &info.name,
            case,
            move |c| &mut c.store().values_mut()[r2.clone()],
            &grads[r],
            |c| c.loss(),
            tol,
        )
        .unwrap_or_else(|m| panic!("{m}"));
    }
    for (k, (name, g)) in inputs.iter().enumerate() {
        check_gradient(name, case, move |c| c.input(k), g, |c| c.loss(), tol)
            .unwrap_or_else(|m| panic!("{m}"));
    }
}
