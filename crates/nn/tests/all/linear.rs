use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{Linear, ParamStore};

struct LinearCase {
    store: ParamStore<f64>,
    layer: Linear,
    n: usize,
    x: Vec<f64>, // (d_in, N)
    w: Vec<f64>, // (d_out, N)
}

impl LinearCase {
    fn new(bias: bool, seed: u64) -> Self {
        let mut r = rng(seed);
        let mut store = ParamStore::new();
        let layer = Linear::new(&mut store, "lin", 3, 4, bias);
        store.init(&mut r);
        randomize(&mut store, &mut r, 0.8);
        let n = 5;
        Self {
            x: randv(&mut r, 3 * n, 1.0),
            w: randv(&mut r, 4 * n, 1.0),
            store,
            layer,
            n,
        }
    }
    fn out(&self) -> Vec<f64> {
        let mut out = vec![0.0; 4 * self.n];
        self.layer.forward(
            &self.store.params(),
            view_mut(&mut out, 4, self.n),
            view(&self.x, 3, self.n),
        );
        out
    }
}

impl Case for LinearCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        dot(&self.out(), &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        let n = self.n;
        let mut dx = vec![0.0; 3 * n];
        let (p, mut g) = self.store.split();
        self.layer.backward(
            &p,
            &mut g,
            Some(view_mut(&mut dx, 3, n)),
            view(&self.w, 4, n),
            view(&self.x, 3, n),
        );
        vec![("x".into(), dx)]
    }
    fn input(&mut self, _k: usize) -> &mut [f64] {
        &mut self.x
    }
}

#[test]
fn linear_backward_matches_finite_differences_with_and_without_bias() {
    check_case(&mut LinearCase::new(true, 1), Tolerance::default());
    check_case(&mut LinearCase::new(false, 2), Tolerance::default());
}

#[test]
fn linear_forward_is_weight_times_input_plus_bias() {
    let c = LinearCase::new(true, 3);
    let out = c.out();
    let p = c.store.params();
    let (w, b) = (p.mat(c.layer.weight), p.slice(c.layer.bias.unwrap()));
    for j in 0..c.n {
        for i in 0..4 {
            let want: f64 = b[i] + (0..3).map(|k| w[(i, k)] * c.x[j * 3 + k]).sum::<f64>();
            assert!((out[j * 4 + i] - want).abs() < 1e-12);
        }
    }
}
