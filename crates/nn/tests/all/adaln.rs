use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{AdaLn, AdaLnActs, ParamStore};

const C: usize = 4;
const DC: usize = 3;

struct AdaCase {
    store: ParamStore<f64>,
    ada: AdaLn,
    acts: AdaLnActs<f64>,
    n: usize,
    nc: usize,
    x: Vec<f64>,    // (C, N)
    cond: Vec<f64>, // (DC, N_c)
    w: Vec<f64>,    // (C, N)
    wg: Vec<f64>,   // (C, N_c) loss weight on the gate
}

impl AdaCase {
    fn new(gated: bool, n: usize, nc: usize, seed: u64) -> Self {
        let mut r = rng(seed);
        let mut store = ParamStore::new();
        let ada = AdaLn::new(&mut store, "ada", C, DC, gated);
        store.init(&mut r);
        randomize(&mut store, &mut r, 0.7);
        Self {
            acts: ada.acts(n, nc),
            x: randv(&mut r, C * n, 2.0),
            cond: randv(&mut r, DC * nc, 1.0),
            w: randv(&mut r, C * n, 1.0),
            wg: randv(&mut r, C * nc, 1.0),
            store,
            ada,
            n,
            nc,
        }
    }
    fn out(&mut self) -> Vec<f64> {
        let mut out = vec![0.0; C * self.n];
        self.ada.forward(
            &self.store.params(),
            &mut self.acts,
            view_mut(&mut out, C, self.n),
            view(&self.x, C, self.n),
            view(&self.cond, DC, self.nc),
        );
        out
    }
}

impl Case for AdaCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        let out = self.out();
        let mut l = dot(&out, &self.w);
        if self.ada.gated {
            let g = self.ada.gate(&self.acts, self.nc);
            for j in 0..self.nc {
                for i in 0..C {
                    l += g[(i, j)] * self.wg[j * C + i];
                }
            }
        }
        l
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        self.out();
        let (n, nc) = (self.n, self.nc);
        let mut dx = vec![0.0; C * n];
        let mut dcond = vec![0.0; DC * nc];
        let (p, mut g) = self.store.split();
        let dgate = self.ada.gated.then(|| view(&self.wg, C, nc));
        self.ada.backward(
            &p,
            &mut g,
            &mut self.acts,
            view_mut(&mut dx, C, n),
            Some(view_mut(&mut dcond, DC, nc)),
            view(&self.w, C, n),
            dgate,
            view(&self.x, C, n),
            view(&self.cond, DC, nc),
        );
        vec![("x".into(), dx), ("cond".into(), dcond)]
    }
    fn input(&mut self, k: usize) -> &mut [f64] {
        if k == 0 {
            &mut self.x
        } else {
            &mut self.cond
        }
    }
}

#[test]
fn adaln_backward_matches_finite_differences_including_the_gate() {
    check_case(&mut AdaCase::new(true, 6, 2, 30), Tolerance::default());
}

#[test]
fn adaln_backward_matches_finite_differences_with_per_token_and_shared_conditioning() {
    check_case(&mut AdaCase::new(false, 6, 6, 31), Tolerance::default());
    check_case(&mut AdaCase::new(true, 5, 1, 32), Tolerance::default());
}

#[test]
fn adaln_starts_as_a_plain_layernorm_with_a_closed_gate() {
    let mut c = AdaCase::new(true, 4, 2, 33);
    c.store.init(&mut rng(0));
    let out = c.out();
    for col in out.chunks(C) {
        let m: f64 = col.iter().sum::<f64>() / C as f64;
        assert!(m.abs() < 1e-12);
    }
    let g = c.ada.gate(&c.acts, 2);
    assert!((0..2).all(|j| (0..C).all(|i| g[(i, j)] == 0.0)));
}
