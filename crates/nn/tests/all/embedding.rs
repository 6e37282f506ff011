use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{Embedding, ParamStore, TimeEmbedding};

struct EmbCase {
    store: ParamStore<f64>,
    emb: Embedding,
    ids: Vec<usize>,
    w: Vec<f64>, // (D, N)
    none: Vec<f64>,
}

impl Case for EmbCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        let n = self.ids.len();
        let mut out = vec![0.0; self.emb.dim * n];
        self.emb.forward(
            &self.store.params(),
            view_mut(&mut out, self.emb.dim, n),
            &self.ids,
        );
        dot(&out, &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        let (_, mut g) = self.store.split();
        self.emb.backward(
            &mut g,
            view(&self.w, self.emb.dim, self.ids.len()),
            &self.ids,
        );
        vec![]
    }
    fn input(&mut self, _k: usize) -> &mut [f64] {
        &mut self.none
    }
}

#[test]
fn token_embedding_backward_matches_finite_differences_with_repeated_ids() {
    let mut r = rng(60);
    let mut store = ParamStore::new();
    let emb = Embedding::new(&mut store, "tok", 5, 3);
    store.init(&mut r);
    let ids = vec![4, 0, 4, 2];
    let w = randv(&mut r, 3 * ids.len(), 1.0);
    check_case(
        &mut EmbCase {
            store,
            emb,
            ids,
            w,
            none: vec![],
        },
        Tolerance::default(),
    );
}

struct TimeCase {
    store: ParamStore<f64>,
    te: TimeEmbedding,
    u: Vec<f64>,
    w: Vec<f64>, // (D, N)
}

impl Case for TimeCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        let n = self.u.len();
        let mut out = vec![0.0; self.te.dim * n];
        self.te.forward(view_mut(&mut out, self.te.dim, n), &self.u);
        dot(&out, &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        let mut du = vec![0.0; self.u.len()];
        self.te
            .backward(&mut du, view(&self.w, self.te.dim, self.u.len()), &self.u);
        vec![("u".into(), du)]
    }
    fn input(&mut self, _k: usize) -> &mut [f64] {
        &mut self.u
    }
}

#[test]
fn time_embedding_backward_matches_finite_differences() {
    let mut r = rng(61);
    // Coarse periods so the FD step resolves every frequency.
    let te = TimeEmbedding::with_periods(6, 0.5, 4.0);
    let u = vec![0.0, 0.3, 0.75, 1.0];
    let w = randv(&mut r, 6 * 4, 1.0);
    check_case(
        &mut TimeCase {
            store: ParamStore::new(),
            te,
            u,
            w,
        },
        Tolerance::default(),
    );
}

#[test]
fn time_embedding_separates_nearby_flow_times_and_is_bounded() {
    let te = TimeEmbedding::new(32);
    let u = [0.0, 0.1, 0.2, 1.0];
    let mut out = vec![0.0; 32 * 4];
    te.forward(view_mut(&mut out, 32, 4), &u);
    assert!(out.iter().all(|v| v.abs() <= 1.0));
    let (a, b) = (&out[32..64], &out[64..96]);
    let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    assert!(d > 0.5, "u = 0.1 and 0.2 embed too close: {d}");
    // u = 0: sines are 0 and cosines are 1.
    assert!(out[..16].iter().all(|&v| v == 0.0) && out[16..32].iter().all(|&v| v == 1.0));
}
