use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{LayerNorm, LnCache, ParamStore};

struct LnCase {
    store: ParamStore<f64>,
    ln: LayerNorm,
    cache: LnCache<f64>,
    n: usize,
    x: Vec<f64>, // (C, N)
    w: Vec<f64>, // (C, N)
}

const C: usize = 5;

impl LnCase {
    fn new(affine: bool, seed: u64) -> Self {
        let mut r = rng(seed);
        let mut store = ParamStore::new();
        let ln = if affine {
            LayerNorm::new(&mut store, "ln", C)
        } else {
            LayerNorm::affine_free(C)
        };
        store.init(&mut r);
        randomize(&mut store, &mut r, 1.0);
        let n = 4;
        Self {
            x: randv(&mut r, C * n, 2.0),
            w: randv(&mut r, C * n, 1.0),
            cache: LnCache::new(n),
            store,
            ln,
            n,
        }
    }
    fn out(&mut self) -> Vec<f64> {
        let mut out = vec![0.0; C * self.n];
        self.ln.forward(
            &self.store.params(),
            &mut self.cache,
            view_mut(&mut out, C, self.n),
            view(&self.x, C, self.n),
        );
        out
    }
}

impl Case for LnCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        dot(&self.out(), &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        self.out();
        let n = self.n;
        let mut dx = vec![0.0; C * n];
        let (p, mut g) = self.store.split();
        self.ln.backward(
            &p,
            &mut g,
            &self.cache,
            view_mut(&mut dx, C, n),
            view(&self.w, C, n),
            view(&self.x, C, n),
        );
        vec![("x".into(), dx)]
    }
    fn input(&mut self, _k: usize) -> &mut [f64] {
        &mut self.x
    }
}

#[test]
fn layernorm_backward_matches_finite_differences_affine_and_affine_free() {
    check_case(&mut LnCase::new(true, 10), Tolerance::default());
    check_case(&mut LnCase::new(false, 11), Tolerance::default());
}

#[test]
fn layernorm_without_affine_gives_zero_mean_unit_variance_columns() {
    let mut c = LnCase::new(false, 12);
    let out = c.out();
    for col in out.chunks(C) {
        let m: f64 = col.iter().sum::<f64>() / C as f64;
        let v: f64 = col.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / C as f64;
        assert!(
            m.abs() < 1e-12 && (v - 1.0).abs() < 1e-4,
            "mean {m}, var {v}"
        );
    }
}

#[test]
fn layernorm_initialises_gain_to_ones_and_bias_to_zeros() {
    let mut store = ParamStore::<f64>::new();
    let ln = LayerNorm::new(&mut store, "ln", 3);
    store.init(&mut rng(0));
    assert_eq!(store.value(ln.gamma.unwrap()), &[1.0, 1.0, 1.0]);
    assert_eq!(store.value(ln.beta.unwrap()), &[0.0, 0.0, 0.0]);
    assert!(!store.info(ln.gamma.unwrap()).decay && !store.info(ln.beta.unwrap()).decay);
}
