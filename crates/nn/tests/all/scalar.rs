use checkvla_nn::{exp_f32, tanh_f32};

#[test]
fn f32_exp_and_tanh_stay_within_a_few_ulp_of_the_f64_functions() {
    let mut worst_exp = 0.0f64;
    let mut worst_tanh = 0.0f64;
    for k in -200_000..=200_000 {
        let x = k as f32 * 4.3e-4; // [-86, 86]
        let e = exp_f32(x) as f64;
        let want = (x as f64).exp();
        worst_exp = worst_exp.max(((e - want) / want).abs());
        let y = x / 10.0;
        let t = tanh_f32(y) as f64;
        let want = (y as f64).tanh();
        worst_tanh = worst_tanh.max((t - want).abs() / want.abs().clamp(f32::EPSILON as f64, 1.0));
    }
    assert!(
        worst_exp < 4.0 * f32::EPSILON as f64,
        "exp relative error {worst_exp:e}"
    );
    assert!(
        worst_tanh < 8.0 * f32::EPSILON as f64,
        "tanh error {worst_tanh:e}"
    );
    assert_eq!(exp_f32(-1000.0), 0.0);
    assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
    assert_eq!(exp_f32(1000.0), f32::INFINITY);
    assert!(exp_f32(f32::NAN).is_nan());
    assert_eq!(tanh_f32(50.0), 1.0);
    assert_eq!(tanh_f32(-50.0), -1.0);
    assert_eq!(exp_f32(0.0), 1.0);
}
