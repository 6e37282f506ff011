use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{GatedCrossAttention, GatedCrossAttnActs, Mask, ParamStore, GATE_BIAS_INIT};

const C: usize = 4;
const CM: usize = 3;

struct GcaCase {
    store: ParamStore<f64>,
    gca: GatedCrossAttention,
    acts: GatedCrossAttnActs<f64>,
    b: usize,
    t: usize,
    s: usize,
    x: Vec<f64>,   // (C, B*T)
    mem: Vec<f64>, // (CM, B*S)
    w: Vec<f64>,   // (C, B*T)
}

impl GcaCase {
    fn new(s: usize, seed: u64, random_params: bool) -> Self {
        let mut r = rng(seed);
        let mut store = ParamStore::new();
        let gca = GatedCrossAttention::new(&mut store, "fuse", C, CM, 2);
        store.init(&mut r);
        if random_params {
            randomize(&mut store, &mut r, 0.8);
        }
        let (b, t) = (2, 3);
        Self {
            acts: gca.acts(b, t, s.max(1)),
            x: randv(&mut r, C * b * t, 1.5),
            mem: randv(&mut r, CM * b * s, 1.5),
            w: randv(&mut r, C * b * t, 1.0),
            store,
            gca,
            b,
            t,
            s,
        }
    }
    fn out(&mut self) -> Vec<f64> {
        let n = self.b * self.t;
        let mut out = vec![0.0; C * n];
        self.gca.forward(
            &self.store.params(),
            &mut self.acts,
            view_mut(&mut out, C, n),
            view(&self.x, C, n),
            view(&self.mem, CM, self.b * self.s),
            &Mask::None,
            self.b,
        );
        out
    }
}

impl Case for GcaCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        dot(&self.out(), &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        self.out();
        let (n, m) = (self.b * self.t, self.b * self.s);
        let mut dx = vec![0.0; C * n];
        let mut dmem = vec![0.0; CM * m];
        let (p, mut g) = self.store.split();
        self.gca.backward(
            &p,
            &mut g,
            &mut self.acts,
            view_mut(&mut dx, C, n),
            Some(view_mut(&mut dmem, CM, m)),
            view(&self.w, C, n),
            view(&self.x, C, n),
            view(&self.mem, CM, m),
        );
        vec![("x".into(), dx), ("mem".into(), dmem)]
    }
    fn input(&mut self, k: usize) -> &mut [f64] {
        if k == 0 {
            &mut self.x
        } else {
            &mut self.mem
        }
    }
}

#[test]
fn gated_cross_attention_backward_matches_finite_differences_including_the_gate() {
    check_case(&mut GcaCase::new(2, 50, true), Tolerance::default());
    // At the real initialisation (gate bias -4) as well.
    check_case(&mut GcaCase::new(3, 51, false), Tolerance::default());
}

#[test]
fn gate_bias_starts_at_minus_four_so_the_fusion_starts_nearly_closed() {
    let mut c = GcaCase::new(2, 52, false);
    let bias = c.store.value(c.gca.gate.bias.unwrap());
    assert!(bias.iter().all(|&b| b == GATE_BIAS_INIT));
    assert!(!c.store.info(c.gca.gate.bias.unwrap()).decay);
    let out = c.out();
    let sig = c.acts.sig.mat(C, 6);
    // σ(-4) ≈ 0.018; the weights move it a little.
    assert!((0..6).all(|j| (0..C).all(|i| sig[(i, j)] > 0.0 && sig[(i, j)] < 0.1)));
    assert!(out.iter().zip(&c.x).any(|(o, x)| o != x));
}

#[test]
fn empty_memory_bank_leaves_tokens_unchanged_and_passes_gradients_straight_through() {
    let mut c = GcaCase::new(0, 53, true);
    let out = c.out();
    assert_eq!(out, c.x);
    c.store.zero_grad();
    let grads = c.backward();
    assert_eq!(grads[0].1, c.w, "dx must equal dout");
    assert!(grads[1].1.is_empty());
    assert!(c.store.grads().iter().all(|&g| g == 0.0));
}
