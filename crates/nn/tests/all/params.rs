use crate::common::*;
use checkvla_nn::{GatedCrossAttention, Init, Linear, ParamStore};

#[test]
fn initialisation_is_reproducible_from_the_seed_and_differs_across_seeds() {
    let build = |seed| {
        let mut s = ParamStore::<f32>::new();
        Linear::new(&mut s, "a", 8, 4, true);
        GatedCrossAttention::new(&mut s, "g", 4, 6, 2);
        s.init(&mut rng(seed));
        s
    };
    assert_eq!(build(7).values(), build(7).values());
    assert_ne!(build(7).values(), build(8).values());
}

#[test]
fn xavier_init_stays_within_its_bound_and_biases_start_at_zero() {
    let mut s = ParamStore::<f64>::new();
    let lin = Linear::new(&mut s, "lin", 30, 20, true);
    s.init(&mut rng(3));
    let a = (6.0f64 / 50.0).sqrt();
    let w = s.value(lin.weight);
    assert!(w.iter().all(|v| v.abs() <= a));
    let mean_sq: f64 = w.iter().map(|v| v * v).sum::<f64>() / w.len() as f64;
    assert!(
        (mean_sq - a * a / 3.0).abs() < 0.2 * a * a / 3.0,
        "variance {mean_sq}"
    );
    assert!(s.value(lin.bias.unwrap()).iter().all(|&v| v == 0.0));
    assert!(s.info(lin.weight).decay && !s.info(lin.bias.unwrap()).decay);
}

#[test]
fn tensors_are_found_by_name_and_views_have_their_shape() {
    let mut s = ParamStore::<f64>::new();
    let id = s.add("m", &[2, 3], Init::Const(0.5), true);
    s.add("v", &[4], Init::Zeros, false);
    s.init(&mut rng(0));
    assert_eq!(s.id("m"), Some(id));
    assert_eq!(s.id("nope"), None);
    assert_eq!(s.n_params(), 10);
    assert_eq!(s.params().mat(id).shape(), (2, 3));
    s.set_decay(|n| n == "m", false);
    assert!(!s.info(id).decay);
}

#[test]
#[should_panic(expected = "registered twice")]
fn registering_a_name_twice_is_refused() {
    let mut s = ParamStore::<f64>::new();
    s.add("x", &[1], Init::Zeros, false);
    s.add("x", &[1], Init::Zeros, false);
}

#[test]
fn external_gradient_slabs_sum_into_the_store() {
    let mut s = ParamStore::<f64>::new();
    let lin = Linear::new(&mut s, "lin", 2, 2, true);
    s.init(&mut rng(0));
    let x = [1.0, 2.0];
    let d = [1.0, -1.0];
    let mut slabs = vec![s.new_grad_slab(), s.new_grad_slab()];
    for slab in &mut slabs {
        let (p, mut g) = s.split_with(slab);
        lin.backward(&p, &mut g, None, view(&d, 2, 1), view(&x, 2, 1));
    }
    for slab in &slabs {
        s.add_grads(slab);
    }
    assert_eq!(s.grad(lin.weight), &[2.0, -2.0, 4.0, -4.0]);
}
