use crate::common::*;
use checkvla_nn::{
    mse_loss, AdamW, AdamWConfig, BlockConfig, Linear, Mask, ParamStore, Scalar, TransformerBlock,
};
use faer::{MatMut, MatRef};

/// Input projection, one causal transformer block, scalar head.
struct TinyModel {
    inp: Linear,
    block: TransformerBlock,
    head: Linear,
}

const D_IN: usize = 4;
const C: usize = 16;

fn mat<T: Scalar>(v: &[T], r: usize, c: usize) -> MatRef<'_, T> {
    MatRef::from_column_major_slice(&v[..r * c], r, c)
}
fn mat_mut<T: Scalar>(v: &mut [T], r: usize, c: usize) -> MatMut<'_, T> {
    MatMut::from_column_major_slice_mut(&mut v[..r * c], r, c)
}

fn build<T: Scalar>(store: &mut ParamStore<T>) -> TinyModel {
    let cfg = BlockConfig {
        d_model: C,
        n_heads: 2,
        d_ff: 32,
        cond_dim: None,
    };
    TinyModel {
        inp: Linear::new(store, "toy.inp", D_IN, C, true),
        block: TransformerBlock::new(store, "toy.block0", cfg),
        head: Linear::new(store, "toy.head", C, 1, true),
    }
}

#[test]
fn one_transformer_block_learns_a_causal_running_mean() {
    let (b, t) = (16, 8);
    let n = b * t;
    let mut r = rng(100);
    let x: Vec<f32> = randv(&mut r, D_IN * n, 1.7)
        .into_iter()
        .map(|v| v as f32)
        .collect();
    // target_t = mean of feature 0 over tokens 0..=t of the same sequence
    let mut y = vec![0f32; n];
    for s in 0..b {
        let mut acc = 0.0;
        for k in 0..t {
            acc += x[(s * t + k) * D_IN];
            y[s * t + k] = acc / (k + 1) as f32;
        }
    }
    let mut store = ParamStore::<f32>::new();
    let m = build(&mut store);
    store.init(&mut rng(101));
    let mut acts = m.block.acts::<f32>(b, t, 1);
    let mut opt = AdamW::new(
        AdamWConfig {
            lr: 3e-3,
            ..AdamWConfig::default()
        },
        &store,
    );
    let (mut h0, mut h1, mut pred) = (vec![0f32; C * n], vec![0f32; C * n], vec![0f32; n]);
    let (mut dh0, mut dh1, mut dpred) = (vec![0f32; C * n], vec![0f32; C * n], vec![0f32; n]);
    let mut losses = vec![];
    for _ in 0..400 {
        let p = store.params();
        m.inp.forward(&p, mat_mut(&mut h0, C, n), mat(&x, D_IN, n));
        m.block.forward(
            &p,
            &mut acts,
            mat_mut(&mut h1, C, n),
            mat(&h0, C, n),
            None,
            &Mask::Causal,
            b,
        );
        m.head.forward(&p, mat_mut(&mut pred, 1, n), mat(&h1, C, n));
        losses.push(mse_loss(
            Some(mat_mut(&mut dpred, 1, n)),
            mat(&pred, 1, n),
            mat(&y, 1, n),
        ));

        store.zero_grad();
        dh0.fill(0.0);
        dh1.fill(0.0);
        let (p, mut g) = store.split();
        m.head.backward(
            &p,
            &mut g,
            Some(mat_mut(&mut dh1, C, n)),
            mat(&dpred, 1, n),
            mat(&h1, C, n),
        );
        m.block.backward(
            &p,
            &mut g,
            &mut acts,
            mat_mut(&mut dh0, C, n),
            None,
            mat(&dh1, C, n),
            mat(&h0, C, n),
            None,
        );
        m.inp
            .backward(&p, &mut g, None, mat(&dh0, C, n), mat(&x, D_IN, n));
        opt.step(&mut store);
    }
    let first = losses[0];
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!("toy regression loss {first:.4} -> {last:.5}");
    assert!(
        last < first / 20.0,
        "loss went from {first:.4} to {last:.4}"
    );
}

#[test]
fn f32_forward_agrees_with_f64_forward_of_the_same_parameters() {
    let (b, t) = (2, 5);
    let n = b * t;
    let mut s64 = ParamStore::<f64>::new();
    let m = build(&mut s64);
    s64.init(&mut rng(102));
    let s32: ParamStore<f32> = s64.cast();
    let x64 = randv(&mut rng(103), D_IN * n, 1.0);
    let x32: Vec<f32> = x64.iter().map(|&v| v as f32).collect();
    fn run<T: Scalar>(m: &TinyModel, s: &ParamStore<T>, x: &[T], b: usize, n: usize) -> Vec<f64> {
        let mut acts = m.block.acts::<T>(b, n / b, 1);
        let (mut h0, mut h1, mut out) =
            (vec![T::ZERO; C * n], vec![T::ZERO; C * n], vec![T::ZERO; n]);
        let p = s.params();
        m.inp.forward(&p, mat_mut(&mut h0, C, n), mat(x, D_IN, n));
        m.block.forward(
            &p,
            &mut acts,
            mat_mut(&mut h1, C, n),
            mat(&h0, C, n),
            None,
            &Mask::Causal,
            b,
        );
        m.head.forward(&p, mat_mut(&mut out, 1, n), mat(&h1, C, n));
        out.iter().map(|v| v.to_f64()).collect()
    }
    let (a, c) = (run(&m, &s64, &x64, b, n), run(&m, &s32, &x32, b, n));
    let max = a
        .iter()
        .zip(&c)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max);
    assert!(max < 1e-4, "f32 and f64 differ by {max}");
}
