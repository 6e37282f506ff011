use crate::common::*;
use checkvla_nn::{mse_loss, AdamW, AdamWConfig, Init, Linear, ParamStore};
use rand::Rng;

#[test]
fn adamw_decreases_a_linear_regression_loss_by_a_large_factor() {
    let mut r = rng(90);
    let (d_in, d_out, n) = (5, 3, 64);
    let truth: Vec<f64> = randv(&mut r, d_out * d_in, 1.0);
    let x = randv(&mut r, d_in * n, 1.0);
    let mut y = vec![0.0; d_out * n];
    faer::linalg::matmul::matmul(
        view_mut(&mut y, d_out, n),
        faer::Accum::Replace,
        view(&truth, d_out, d_in),
        view(&x, d_in, n),
        1.0,
        faer::Par::Seq,
    );
    let mut store = ParamStore::<f64>::new();
    let lin = Linear::new(&mut store, "lin", d_in, d_out, true);
    store.init(&mut r);
    let cfg = AdamWConfig {
        lr: 0.05,
        weight_decay: 0.0,
        ..AdamWConfig::default()
    };
    let mut opt = AdamW::new(cfg, &store);
    let mut pred = vec![0.0; d_out * n];
    let mut dpred = vec![0.0; d_out * n];
    let mut losses = vec![];
    for _ in 0..300 {
        lin.forward(
            &store.params(),
            view_mut(&mut pred, d_out, n),
            view(&x, d_in, n),
        );
        let l = mse_loss(
            Some(view_mut(&mut dpred, d_out, n)),
            view(&pred, d_out, n),
            view(&y, d_out, n),
        );
        losses.push(l);
        store.zero_grad();
        let (p, mut g) = store.split();
        lin.backward(&p, &mut g, None, view(&dpred, d_out, n), view(&x, d_in, n));
        opt.step(&mut store);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    assert!(last < first * 1e-3, "loss went from {first} to {last}");
    assert_eq!(opt.t, 300);
}

#[test]
fn adamw_decays_only_tensors_flagged_for_decay() {
    let mut store = ParamStore::<f64>::new();
    let w = store.add("w", &[2, 2], Init::Ones, true);
    let b = store.add("b", &[2], Init::Ones, false);
    store.init(&mut rng(0));
    let cfg = AdamWConfig {
        lr: 0.1,
        weight_decay: 0.5,
        max_grad_norm: None,
        ..AdamWConfig::default()
    };
    let mut opt = AdamW::new(cfg, &store);
    store.zero_grad();
    opt.step(&mut store);
    // Zero gradients: Adam's update is 0, only the decoupled decay acts.
    assert!(store
        .value(w)
        .iter()
        .all(|&v| (v - (1.0 - 0.1 * 0.5)).abs() < 1e-12));
    assert!(store.value(b).iter().all(|&v| v == 1.0));
}

#[test]
fn adamw_first_step_moves_each_parameter_by_about_the_learning_rate() {
    // Bias correction: the first update is lr * g / |g| (up to eps).
    let mut store = ParamStore::<f64>::new();
    let w = store.add("w", &[3], Init::Zeros, false);
    store.grad_mut(w).copy_from_slice(&[0.5, -2.0, 1e-3]);
    let cfg = AdamWConfig {
        lr: 0.01,
        max_grad_norm: None,
        ..AdamWConfig::default()
    };
    AdamW::new(cfg, &store).step(&mut store);
    let v = store.value(w);
    assert!((v[0] + 0.01).abs() < 1e-6 && (v[1] - 0.01).abs() < 1e-6 && (v[2] + 0.01).abs() < 1e-4);
}

#[test]
fn gradient_clipping_bounds_the_global_norm_and_reports_the_norm_before() {
    let mut r = rng(91);
    let mut store = ParamStore::<f64>::new();
    store.add("a", &[4, 3], Init::Zeros, true);
    store.add("b", &[5], Init::Zeros, false);
    for g in store.grads_mut() {
        *g = r.gen_range(-10.0..10.0);
    }
    let before = store.grad_norm();
    let dir: Vec<f64> = store.grads().iter().map(|g| g / before).collect();
    assert!(before > 1.0);
    let reported = store.clip_grad_norm(1.0);
    assert_eq!(reported, before);
    assert!(
        (store.grad_norm() - 1.0).abs() < 1e-9,
        "norm after clip {}",
        store.grad_norm()
    );
    for (g, d) in store.grads().iter().zip(&dir) {
        assert!((g - d).abs() < 1e-9, "clipping must keep the direction");
    }
    // Below the bound nothing changes.
    let kept = store.grads().to_vec();
    store.clip_grad_norm(5.0);
    assert_eq!(store.grads(), &kept[..]);
}

#[test]
fn adamw_step_reports_clipping() {
    let mut store = ParamStore::<f64>::new();
    let w = store.add("w", &[2], Init::Zeros, true);
    store.grad_mut(w).copy_from_slice(&[3.0, 4.0]);
    let mut opt = AdamW::new(AdamWConfig::default(), &store);
    let s = opt.step(&mut store);
    assert_eq!(s.grad_norm, 5.0);
    assert!(s.clipped);
}
