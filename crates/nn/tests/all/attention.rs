use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{Mask, MhaActs, MultiHeadAttention, ParamStore};

const C: usize = 4;
const H: usize = 2;

struct MhaCase {
    store: ParamStore<f64>,
    mha: MultiHeadAttention,
    acts: MhaActs<f64>,
    mask: Mask,
    cross: bool,
    b: usize,
    tq: usize,
    tk: usize,
    x: Vec<f64>, // (C, B*Tq)
    y: Vec<f64>, // (d_kv, B*Tk), unused for self-attention
    w: Vec<f64>, // (C, B*Tq)
}

impl MhaCase {
    fn new(cross: bool, mask: Mask, tq: usize, tk: usize, seed: u64) -> Self {
        let mut r = rng(seed);
        let mut store = ParamStore::new();
        let d_kv = if cross { 3 } else { C };
        let mha = MultiHeadAttention::new(&mut store, "attn", C, d_kv, H);
        store.init(&mut r);
        randomize(&mut store, &mut r, 0.8);
        let b = 2;
        Self {
            acts: mha.acts(b, tq, tk),
            x: randv(&mut r, C * b * tq, 1.5),
            y: randv(&mut r, d_kv * b * tk, 1.5),
            w: randv(&mut r, C * b * tq, 1.0),
            store,
            mha,
            mask,
            cross,
            b,
            tq,
            tk,
        }
    }
    fn out(&mut self) -> Vec<f64> {
        let nq = self.b * self.tq;
        let mut out = vec![0.0; C * nq];
        let p = self.store.params();
        if self.cross {
            self.mha.forward_cross(
                &p,
                &mut self.acts,
                view_mut(&mut out, C, nq),
                view(&self.x, C, nq),
                view(&self.y, self.mha.d_kv, self.b * self.tk),
                &self.mask,
                self.b,
            );
        } else {
            self.mha.forward_self(
                &p,
                &mut self.acts,
                view_mut(&mut out, C, nq),
                view(&self.x, C, nq),
                &self.mask,
                self.b,
            );
        }
        out
    }
}

impl Case for MhaCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        dot(&self.out(), &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        self.out();
        let (nq, nk, dkv) = (self.b * self.tq, self.b * self.tk, self.mha.d_kv);
        let mut dx = vec![0.0; C * nq];
        let mut dy = vec![0.0; dkv * nk];
        let (p, mut g) = self.store.split();
        if self.cross {
            self.mha.backward_cross(
                &p,
                &mut g,
                &mut self.acts,
                Some(view_mut(&mut dx, C, nq)),
                Some(view_mut(&mut dy, dkv, nk)),
                view(&self.w, C, nq),
                view(&self.x, C, nq),
                view(&self.y, dkv, nk),
            );
            vec![("x".into(), dx), ("y".into(), dy)]
        } else {
            self.mha.backward_self(
                &p,
                &mut g,
                &mut self.acts,
                view_mut(&mut dx, C, nq),
                view(&self.w, C, nq),
                view(&self.x, C, nq),
            );
            vec![("x".into(), dx)]
        }
    }
    fn input(&mut self, k: usize) -> &mut [f64] {
        if k == 0 {
            &mut self.x
        } else {
            &mut self.y
        }
    }
}

fn masks(t: usize) -> Vec<Mask> {
    vec![
        Mask::None,
        Mask::Causal,
        Mask::block_causal(vec![0, 0, 1, 2]),
        // Query 1 sees nothing: its output must be zero and its gradient finite.
        Mask::from_fn(t, t, |i, j| i != 1 && (i + j) % 3 != 0),
    ]
}

#[test]
fn self_attention_backward_matches_finite_differences_under_every_mask() {
    for (k, mask) in masks(4).into_iter().enumerate() {
        check_case(
            &mut MhaCase::new(false, mask, 4, 4, 40 + k as u64),
            Tolerance::default(),
        );
    }
}

#[test]
fn cross_attention_backward_matches_finite_differences() {
    check_case(
        &mut MhaCase::new(true, Mask::None, 3, 5, 45),
        Tolerance::default(),
    );
    let mask = Mask::from_fn(3, 5, |i, j| j <= i + 1);
    check_case(
        &mut MhaCase::new(true, mask, 3, 5, 46),
        Tolerance::default(),
    );
}

/// Max |a - b| over columns `cols` of two (C, N) outputs.
fn diff_cols(a: &[f64], b: &[f64], cols: impl Iterator<Item = usize>) -> f64 {
    cols.flat_map(|j| (0..C).map(move |i| j * C + i))
        .map(|k| (a[k] - b[k]).abs())
        .fold(0.0, f64::max)
}

#[test]
fn causal_mask_output_for_a_token_does_not_change_when_later_tokens_change() {
    let t = 5;
    let mut c = MhaCase::new(false, Mask::Causal, t, t, 47);
    let before = c.out();
    // Change token 3 of sequence 0 (columns 3.. of sequence 0 may change).
    for i in 0..C {
        c.x[3 * C + i] += 1.0;
    }
    let after = c.out();
    assert!(
        diff_cols(&before, &after, 0..3) < 1e-12,
        "earlier tokens moved"
    );
    assert!(
        diff_cols(&before, &after, 3..4) > 1e-6,
        "the changed token did not move"
    );
    assert!(
        diff_cols(&before, &after, t..2 * t) < 1e-12,
        "another sequence moved"
    );
}

#[test]
fn block_causal_mask_sees_its_own_block_and_earlier_blocks_only() {
    let t = 6;
    let mask = Mask::block_causal_uniform(t, 2); // blocks [0 0 1 1 2 2]
    let mut c = MhaCase::new(false, mask, t, t, 48);
    let before = c.out();
    for i in 0..C {
        c.x[3 * C + i] += 1.0; // second token of block 1
    }
    let after = c.out();
    assert!(
        diff_cols(&before, &after, 0..2) < 1e-12,
        "block 0 saw block 1"
    );
    assert!(
        diff_cols(&before, &after, 2..3) > 1e-6,
        "token 2 must see its block-mate 3"
    );
    assert!(
        diff_cols(&before, &after, 4..6) > 1e-6,
        "block 2 must see block 1"
    );
}

#[test]
fn fully_masked_query_gets_a_zero_attention_output() {
    let mask = Mask::from_fn(4, 4, |i, _| i != 1);
    let mut c = MhaCase::new(false, mask, 4, 4, 49);
    c.out();
    let att = c.acts.att.mat(C, 8);
    assert!((0..C).all(|i| att[(i, 1)] == 0.0));
    assert!((0..C).any(|i| att[(i, 0)] != 0.0));
}
