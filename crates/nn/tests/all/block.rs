use crate::common::*;
use checkvla_nn::gradcheck::Tolerance;
use checkvla_nn::{BlockActs, BlockConfig, Mask, ParamStore, TransformerBlock};

const C: usize = 4;
const DC: usize = 3;

struct BlockCase {
    store: ParamStore<f64>,
    block: TransformerBlock,
    acts: BlockActs<f64>,
    mask: Mask,
    b: usize,
    t: usize,
    nc: usize,
    x: Vec<f64>,    // (C, B*T)
    cond: Vec<f64>, // (DC, N_c)
    w: Vec<f64>,    // (C, B*T)
}

impl BlockCase {
    fn new(ada: bool, mask: Mask, seed: u64) -> Self {
        let mut r = rng(seed);
        let mut store = ParamStore::new();
        let cfg = BlockConfig {
            d_model: C,
            n_heads: 2,
            d_ff: 8,
            cond_dim: ada.then_some(DC),
        };
        let block = TransformerBlock::new(&mut store, "blk", cfg);
        store.init(&mut r);
        randomize(&mut store, &mut r, 0.6);
        let (b, t) = (2, 3);
        let nc = b;
        Self {
            acts: block.acts(b, t, nc),
            x: randv(&mut r, C * b * t, 1.5),
            cond: randv(&mut r, DC * nc, 1.0),
            w: randv(&mut r, C * b * t, 1.0),
            store,
            block,
            mask,
            b,
            t,
            nc,
        }
    }
    fn cond(&self) -> Option<faer::MatRef<'_, f64>> {
        self.block
            .cfg
            .cond_dim
            .map(|_| view(&self.cond, DC, self.nc))
    }
    fn out(&mut self) -> Vec<f64> {
        let n = self.b * self.t;
        let mut out = vec![0.0; C * n];
        let cond = self
            .block
            .cfg
            .cond_dim
            .map(|_| view(&self.cond, DC, self.nc));
        self.block.forward(
            &self.store.params(),
            &mut self.acts,
            view_mut(&mut out, C, n),
            view(&self.x, C, n),
            cond,
            &self.mask,
            self.b,
        );
        out
    }
}

impl Case for BlockCase {
    fn store(&mut self) -> &mut ParamStore<f64> {
        &mut self.store
    }
    fn loss(&mut self) -> f64 {
        dot(&self.out(), &self.w)
    }
    fn backward(&mut self) -> Vec<(String, Vec<f64>)> {
        self.out();
        let (n, nc) = (self.b * self.t, self.nc);
        let mut dx = vec![0.0; C * n];
        let mut dcond = vec![0.0; DC * nc];
        let ada = self.block.cfg.cond_dim.is_some();
        let (p, mut g) = self.store.split();
        let cond = ada.then(|| view(&self.cond, DC, nc));
        self.block.backward(
            &p,
            &mut g,
            &mut self.acts,
            view_mut(&mut dx, C, n),
            ada.then(|| view_mut(&mut dcond, DC, nc)),
            view(&self.w, C, n),
            view(&self.x, C, n),
            cond,
        );
        let mut v = vec![("x".into(), dx)];
        if ada {
            v.push(("cond".into(), dcond));
        }
        v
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
fn transformer_block_with_adaln_and_causal_mask_matches_finite_differences() {
    let mut c = BlockCase::new(true, Mask::Causal, 70);
    assert!(c.cond().is_some());
    check_case(&mut c, Tolerance::default());
}

#[test]
fn transformer_block_with_layernorm_and_block_causal_mask_matches_finite_differences() {
    check_case(
        &mut BlockCase::new(false, Mask::block_causal(vec![0, 1, 1]), 71),
        Tolerance::default(),
    );
}

#[test]
fn adaln_zero_block_starts_as_the_identity() {
    let mut c = BlockCase::new(true, Mask::None, 72);
    c.store.init(&mut rng(1));
    let out = c.out();
    assert_eq!(out, c.x);
}

#[test]
fn causal_block_output_for_a_token_does_not_change_when_later_tokens_change() {
    let mut c = BlockCase::new(true, Mask::Causal, 73);
    let before = c.out();
    for i in 0..C {
        c.x[2 * C + i] -= 0.7; // last token of sequence 0
    }
    let after = c.out();
    let moved = |cols: std::ops::Range<usize>| {
        cols.flat_map(|j| (0..C).map(move |i| j * C + i))
            .map(|k| (before[k] - after[k]).abs())
            .fold(0.0, f64::max)
    };
    assert!(moved(0..2) < 1e-12, "earlier tokens moved");
    assert!(moved(2..3) > 1e-6, "the changed token did not move");
    assert!(moved(3..6) < 1e-12, "the other sequence moved");
}
