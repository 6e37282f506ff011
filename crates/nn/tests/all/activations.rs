use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{gelu_backward, gelu_forward, silu_backward, silu_forward, ParamStore};

type Fwd = fn(faer::MatMut<'_, f64>, faer::MatRef<'_, f64>);
type Bwd = fn(faer::MatMut<'_, f64>, faer::MatRef<'_, f64>, faer::MatRef<'_, f64>);

struct ActCase {
    store: ParamStore<f64>,
    fwd: Fwd,
    bwd: Bwd,
    x: Vec<f64>, // (3, 4)
    w: Vec<f64>, // (3, 4)
}

impl ActCase {
    fn new(fwd: Fwd, bwd: Bwd, seed: u64) -> Self {
        let mut r = rng(seed);
        Self {
            store: ParamStore::new(),
            fwd,
            bwd,
            x: randv(&mut r, 12, 3.0),
            w: randv(&mut r, 12, 1.0),
        }
    }
}

impl Case for ActCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        let mut out = vec![0.0; 12];
        (self.fwd)(view_mut(&mut out, 3, 4), view(&self.x, 3, 4));
        dot(&out, &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        let mut dx = vec![0.0; 12];
        (self.bwd)(
            view_mut(&mut dx, 3, 4),
            view(&self.w, 3, 4),
            view(&self.x, 3, 4),
        );
        vec![("x".into(), dx)]
    }
    fn input(&mut self, _k: usize) -> &mut [f64] {
        &mut self.x
    }
}

#[test]
fn gelu_backward_matches_finite_differences() {
    check_case(
        &mut ActCase::new(gelu_forward, gelu_backward, 20),
        Tolerance::default(),
    );
}

#[test]
fn silu_backward_matches_finite_differences() {
    check_case(
        &mut ActCase::new(silu_forward, silu_backward, 21),
        Tolerance::default(),
    );
}

#[test]
fn gelu_and_silu_take_known_values() {
    let x = [-1.0, 0.0, 1.0, 2.0];
    let mut g = [0.0; 4];
    let mut s = [0.0; 4];
    gelu_forward(view_mut(&mut g, 4, 1), view(&x, 4, 1));
    silu_forward(view_mut(&mut s, 4, 1), view(&x, 4, 1));
    // GELU(tanh) reference values from the closed form; SiLU(x) = x / (1 + e^{-x}).
    let g_ref = [-0.158_808, 0.0, 0.841_192, 1.954_598];
    for i in 0..4 {
        assert!((g[i] - g_ref[i]).abs() < 1e-5, "gelu({}) = {}", x[i], g[i]);
        let s_ref = x[i] / (1.0 + (-x[i]).exp());
        assert!((s[i] - s_ref).abs() < 1e-12);
    }
}
