use crate::common::*;
use checkvla_nn::gradcheck::{check_gradient, Tolerance};
use checkvla_nn::{bce_with_logits_loss, huber_loss, mse_loss};

type LossFn =
    fn(Option<faer::MatMut<'_, f64>>, faer::MatRef<'_, f64>, faer::MatRef<'_, f64>) -> f64;

fn check_loss(name: &str, f: LossFn, target: Vec<f64>, seed: u64) {
    let mut r = rng(seed);
    let mut pred = randv(&mut r, 6, 2.0);
    let mut d = vec![0.0; 6];
    f(
        Some(view_mut(&mut d, 3, 2)),
        view(&pred, 3, 2),
        view(&target, 3, 2),
    );
    check_gradient(
        name,
        &mut pred,
        |p| &mut p[..],
        &d,
        |p| f(None, view(p, 3, 2), view(&target, 3, 2)),
        Tolerance::default(),
    )
    .unwrap_or_else(|m| panic!("{m}"));
}

fn huber_1(
    d: Option<faer::MatMut<'_, f64>>,
    p: faer::MatRef<'_, f64>,
    t: faer::MatRef<'_, f64>,
) -> f64 {
    huber_loss(d, p, t, 1.0)
}

#[test]
fn loss_gradients_match_finite_differences() {
    let mut r = rng(80);
    check_loss("mse", mse_loss, randv(&mut r, 6, 1.0), 81);
    check_loss("huber", huber_1, randv(&mut r, 6, 3.0), 82);
    check_loss(
        "bce",
        bce_with_logits_loss,
        vec![0.0, 1.0, 1.0, 0.0, 0.3, 1.0],
        83,
    );
}

#[test]
fn bce_with_logits_is_stable_for_large_logits() {
    let x = [80.0, -80.0];
    let t = [1.0, 0.0];
    let l = bce_with_logits_loss(None, view(&x, 2, 1), view(&t, 2, 1));
    assert!(l.is_finite() && l < 1e-30);
}
