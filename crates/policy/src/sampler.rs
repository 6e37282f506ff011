//! Euler integration of a flow-matching velocity field with reference guidance.
//! Flow time u runs from 0 (noise) to 1 (data): y_u = u A + (1 − u) ε, target velocity A − ε
//! (paper Eqs. S1–S2). Not the network: any [`VelocityField`] plugs in.
//!
//! Guidance (paper Eqs. 9–10): v = (1 − W) ⊙ v_θ + W ⊙ v_ref with
//! v_ref = (A_ref − y) / max(1 − u, Δu) on rows with a reference (W = 0 elsewhere), and the hard
//! prefix: rows h < prefix_len are overwritten with the reference after every step, so they
//! equal it bit for bit. RTC inpainting (Black et al. 2025) uses the identity-Jacobian form
//! that LeRobot runs: v ← v + min(β, (1 − u)/(u r²)) W ⊙ (A_ref − Â¹), Â¹ = y + (1 − u) v,
//! r² = (1 − u)² / (u² + (1 − u)²).

use serde::{Deserialize, Serialize};

/// A velocity field v_θ(y, u) over a whole chunk, `(H, M)` row-major.
pub trait VelocityField {
    /// Write v_θ(y, u) into `v`. `y` and `v` are `(H, M)`.
    fn velocity(&mut self, y: &[f32], u: f32, v: &mut [f32]);
}

impl<F: FnMut(&[f32], f32, &mut [f32])> VelocityField for F {
    fn velocity(&mut self, y: &[f32], u: f32, v: &mut [f32]) {
        self(y, u, v)
    }
}

/// How the reference enters the flow.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GuidanceMode {
    /// Paper: mix velocities with W (W = 0 is an unguided, possibly hard-prefixed rewrite).
    VelocityMix,
    /// RTC prefix-preserving inpainting with weight clip β (identity Jacobian).
    RtcInpainting { beta_clip: f32 },
}

/// The reference a call is guided toward.
#[derive(Clone, Debug)]
pub struct Guidance<'a> {
    /// reference rows `(reference_len, M)`; row h is the reference for candidate position h
    pub reference: &'a [f32],
    pub reference_len: usize,
    /// rows h < prefix_len are clamped to the reference (must be ≤ reference_len)
    pub prefix_len: usize,
    /// weights W `(H, M)`; entries on rows ≥ reference_len are ignored (treated as 0)
    pub weights: &'a [f32],
    pub mode: GuidanceMode,
    /// channels whose velocity mix acts on their running sums over the chunk (where the
    /// commands have taken the robot by each row) instead of on each row's command; empty:
    /// the paper's mix on every channel as it is. For rate commands the plain mix leaves the
    /// pull's accumulated offset in every later position; on the sums the pull fades and the
    /// chunk returns to where its own plan goes ([`VelocityMix`](GuidanceMode::VelocityMix)
    /// only; rows where W = 1 from the chunk's first row on still equal the reference bit for bit)
    pub summed_channels: &'a [usize],
}

impl Guidance<'_> {
    /// No reference: plain sampling.
    pub fn none() -> Guidance<'static> {
        Guidance {
            reference: &[],
            reference_len: 0,
            prefix_len: 0,
            weights: &[],
            mode: GuidanceMode::VelocityMix,
            summed_channels: &[],
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    /// Euler steps (paper: 10, Δu = 0.1)
    pub flow_steps: usize,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig { flow_steps: 10 }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SamplerError {
    #[error("noise has {got} entries, chunk needs H x M = {want}")]
    NoiseShape { got: usize, want: usize },
    #[error("reference has {got} entries, reference_len x M = {want}")]
    ReferenceShape { got: usize, want: usize },
    #[error("weights have {got} entries, H x M = {want}")]
    WeightShape { got: usize, want: usize },
    #[error("prefix_len {prefix} exceeds reference_len {reference}")]
    PrefixTooLong { prefix: usize, reference: usize },
    #[error("flow_steps must be at least 1")]
    NoSteps,
}

/// Per-step record of the integration, for the policy-side detectors.
#[derive(Clone, Debug, Default)]
pub struct FlowPath {
    /// the guided velocity used at each step, `(steps, H*M)`
    pub velocities: Vec<Vec<f32>>,
}

/// A velocity field evaluated on several flow states at the same flow time in one call
/// (e.g. one batched network pass). Each state's velocity must not depend on the others.
pub trait BatchVelocityField {
    /// Write v_θ(ys[b], u) into `vs[b]` for every b; each `(H, M)`.
    fn velocities(&mut self, ys: &[&[f32]], u: f32, vs: &mut [&mut [f32]]);
}

/// A [`VelocityField`] as a batch field (one state at a time).
struct OneByOne<'f>(&'f mut dyn VelocityField);

impl BatchVelocityField for OneByOne<'_> {
    fn velocities(&mut self, ys: &[&[f32]], u: f32, vs: &mut [&mut [f32]]) {
        for (y, v) in ys.iter().zip(vs.iter_mut()) {
            self.0.velocity(y, u, v);
        }
    }
}

/// Integrate from `noise` (`(H, M)`, the flow state at u = 0) to a chunk. Deterministic given
/// its inputs: all randomness is in `noise`. When `path` is given, the velocities are recorded.
pub fn integrate(
    field: &mut dyn VelocityField,
    noise: &[f32],
    horizon: usize,
    action_dim: usize,
    guidance: &Guidance<'_>,
    config: &SamplerConfig,
    path: Option<&mut FlowPath>,
) -> Result<Vec<f32>, SamplerError> {
    let mut out = integrate_batch(
        &mut OneByOne(field),
        std::slice::from_ref(&noise),
        horizon,
        action_dim,
        guidance,
        config,
        path.map(std::slice::from_mut),
    )?;
    Ok(out.pop().expect("one state"))
}

/// [`integrate`] of several noises in lockstep under the same guidance: at every Euler step
/// one [`BatchVelocityField`] call gives all velocities, then each state takes its own guided
/// step. Chunk b is the chunk [`integrate`] gives from `noises[b]` with the same field.
pub fn integrate_batch(
    field: &mut dyn BatchVelocityField,
    noises: &[&[f32]],
    horizon: usize,
    action_dim: usize,
    guidance: &Guidance<'_>,
    config: &SamplerConfig,
    mut paths: Option<&mut [FlowPath]>,
) -> Result<Vec<Vec<f32>>, SamplerError> {
    let n = horizon * action_dim;
    if let Some(noise) = noises.iter().find(|z| z.len() != n) {
        return Err(SamplerError::NoiseShape {
            got: noise.len(),
            want: n,
        });
    }
    if config.flow_steps == 0 {
        return Err(SamplerError::NoSteps);
    }
    let ref_len = guidance.reference_len.min(horizon);
    if guidance.reference.len() != guidance.reference_len * action_dim {
        return Err(SamplerError::ReferenceShape {
            got: guidance.reference.len(),
            want: guidance.reference_len * action_dim,
        });
    }
    let guided = ref_len > 0;
    if guided && guidance.weights.len() != n {
        return Err(SamplerError::WeightShape {
            got: guidance.weights.len(),
            want: n,
        });
    }
    if guidance.prefix_len > guidance.reference_len {
        return Err(SamplerError::PrefixTooLong {
            prefix: guidance.prefix_len,
            reference: guidance.reference_len,
        });
    }
    if let Some(p) = paths.as_deref() {
        assert_eq!(p.len(), noises.len(), "one flow path per noise");
    }
    let prefix = guidance.prefix_len.min(horizon) * action_dim;
    let with_ref = ref_len * action_dim;
    let a_ref = &guidance.reference[..with_ref];

    // the hard prefix holds from the start, so the network always sees the executing prefix
    let mut ys: Vec<Vec<f32>> = noises
        .iter()
        .map(|z| {
            let mut y = z.to_vec(); // (H, M)
            y[..prefix].copy_from_slice(&a_ref[..prefix]);
            y
        })
        .collect();
    let mut vs = vec![vec![0.0f32; n]; noises.len()]; // (H, M) each
    let steps = config.flow_steps;
    let du = 1.0 / steps as f32;
    for k in 0..steps {
        let u = k as f32 * du;
        {
            let y_refs: Vec<&[f32]> = ys.iter().map(|y| &y[..]).collect();
            let mut v_refs: Vec<&mut [f32]> = vs.iter_mut().map(|v| &mut v[..]).collect();
            field.velocities(&y_refs, u, &mut v_refs);
        }
        for (b, (y, v)) in ys.iter_mut().zip(vs.iter_mut()).enumerate() {
            guided_step(y, v, k, steps, action_dim, guidance, a_ref);
            y[..prefix].copy_from_slice(&a_ref[..prefix]);
            if let Some(p) = paths.as_deref_mut() {
                p[b].velocities.push(v.clone());
            }
        }
    }
    Ok(ys)
}

/// Euler step `k` of `steps` of one state `y` with the network's velocity `v` (replaced by
/// the guided velocity actually used).
fn guided_step(
    y: &mut [f32],
    v: &mut [f32],
    k: usize,
    steps: usize,
    action_dim: usize,
    guidance: &Guidance<'_>,
    a_ref: &[f32],
) {
    let n = y.len();
    let with_ref = a_ref.len();
    let du = 1.0 / steps as f32;
    let u = k as f32 * du;
    match guidance.mode {
        GuidanceMode::VelocityMix => {
            // y_next = (1 − W)(y + Δu v_θ) + W (y + c (A_ref − y)),  c = Δu / max(1 − u, Δu).
            // Written this way, c = 1 on the last step gives exactly A_ref where W = 1.
            // 1 − u = (steps − k) Δu exactly, so c = 1 / (steps − k): 1 on the last step.
            let c = 1.0 / (steps - k) as f32;
            let summed_channels: &[usize] = if with_ref > 0 && action_dim > 0 {
                guidance.summed_channels
            } else {
                &[]
            };
            let summed = |i: usize| summed_channels.contains(&(i % action_dim.max(1)));
            for i in 0..with_ref {
                if summed(i) {
                    continue;
                }
                let w = guidance.weights[i];
                if w == 0.0 {
                    y[i] += du * v[i];
                    continue;
                }
                let toward = if c >= 1.0 {
                    a_ref[i]
                } else {
                    y[i] + c * (a_ref[i] - y[i])
                };
                let free = y[i] + du * v[i];
                let next = if w == 1.0 {
                    toward
                } else {
                    (1.0 - w) * free + w * toward
                };
                v[i] = (next - y[i]) / du;
                y[i] = next;
            }
            for i in with_ref..n {
                if !summed(i) {
                    y[i] += du * v[i];
                }
            }
            // the same mix on the running sums of the summed channels, then back to rows
            let rows = n / action_dim.max(1);
            let ref_rows = with_ref / action_dim.max(1);
            for &ch in summed_channels.iter().filter(|&&ch| ch < action_dim) {
                let (mut sy, mut sv, mut sa, mut prev) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
                // W = 1 on every row so far at the last step: the sums are the reference's,
                // and the rows are taken from it directly (bit for bit)
                let mut exact_run = true;
                for h in 0..rows {
                    let i = h * action_dim + ch;
                    sy += y[i];
                    sv += v[i];
                    let free = sy + du * sv;
                    let (next, exact) = if h < ref_rows {
                        sa += a_ref[i];
                        let w = guidance.weights[i];
                        let toward = if c >= 1.0 { sa } else { sy + c * (sa - sy) };
                        let next = if w == 0.0 {
                            free
                        } else if w == 1.0 {
                            toward
                        } else {
                            (1.0 - w) * free + w * toward
                        };
                        (next, w == 1.0 && c >= 1.0)
                    } else {
                        (free, false)
                    };
                    exact_run &= exact;
                    let row = if exact_run { a_ref[i] } else { next - prev };
                    v[i] = (row - y[i]) / du;
                    y[i] = row;
                    prev = next;
                }
            }
        }
        GuidanceMode::RtcInpainting { beta_clip } => {
            let one_m = 1.0 - u;
            let r2 = one_m * one_m / (u * u + one_m * one_m);
            let gain = if u <= 0.0 {
                beta_clip
            } else {
                (one_m / (u * r2)).min(beta_clip)
            };
            for i in 0..with_ref {
                let a_hat = y[i] + one_m * v[i];
                v[i] += gain * guidance.weights[i] * (a_ref[i] - a_hat);
            }
            for i in 0..n {
                y[i] += du * v[i];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn noise(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
    }

    /// The exact velocity field of a point-mass target: v = (A − y)/(1 − u) transports any y to A.
    fn point_target(target: Vec<f32>) -> impl FnMut(&[f32], f32, &mut [f32]) {
        move |y, u, v| {
            for i in 0..y.len() {
                v[i] = (target[i] - y[i]) / (1.0 - u).max(0.1);
            }
        }
    }

    #[test]
    fn unguided_sampling_of_an_exact_field_reaches_its_target() {
        let (h, m) = (50, 4);
        let target: Vec<f32> = (0..h * m).map(|i| (i as f32 * 0.1).sin()).collect();
        let mut f = point_target(target.clone());
        let y = integrate(
            &mut f,
            &noise(h * m, 1),
            h,
            m,
            &Guidance::none(),
            &SamplerConfig::default(),
            None,
        )
        .unwrap();
        for (a, b) in y.iter().zip(&target) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn hard_prefix_equals_the_reference_bit_for_bit() {
        let (h, m, d_lat) = (50, 5, 3);
        let reference: Vec<f32> = (0..40 * m).map(|i| (i as f32 * 0.37).cos() * 0.9).collect();
        let w = vec![0.0f32; h * m];
        let g = Guidance {
            reference: &reference,
            reference_len: 40,
            prefix_len: d_lat,
            weights: &w,
            mode: GuidanceMode::VelocityMix,
            summed_channels: &[],
        };
        // a field that pulls everything elsewhere
        let mut f = |_y: &[f32], _u: f32, v: &mut [f32]| v.fill(3.0);
        for seed in 0..5 {
            let y = integrate(
                &mut f,
                &noise(h * m, seed),
                h,
                m,
                &g,
                &SamplerConfig::default(),
                None,
            )
            .unwrap();
            for i in 0..d_lat * m {
                assert_eq!(
                    y[i].to_bits(),
                    reference[i].to_bits(),
                    "position {} channel {}",
                    i / m,
                    i % m
                );
            }
            assert!(y[d_lat * m..].iter().all(|x| x.is_finite()));
            assert_ne!(y[d_lat * m], reference[d_lat * m]);
        }
        let mut rtc = g.clone();
        rtc.mode = GuidanceMode::RtcInpainting { beta_clip: 5.0 };
        let y = integrate(
            &mut f,
            &noise(h * m, 9),
            h,
            m,
            &rtc,
            &SamplerConfig::default(),
            None,
        )
        .unwrap();
        assert_eq!(&y[..d_lat * m], &reference[..d_lat * m]);
    }

    #[test]
    fn weight_one_everywhere_reproduces_the_reference_chunk() {
        let (h, m) = (50, 6);
        let reference: Vec<f32> = (0..h * m)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let w = vec![1.0f32; h * m];
        let g = Guidance {
            reference: &reference,
            reference_len: h,
            prefix_len: 0,
            weights: &w,
            mode: GuidanceMode::VelocityMix,
            summed_channels: &[],
        };
        let mut f = |_y: &[f32], u: f32, v: &mut [f32]| v.fill(10.0 * (u - 0.3));
        for seed in 0..5 {
            let y = integrate(
                &mut f,
                &noise(h * m, seed),
                h,
                m,
                &g,
                &SamplerConfig::default(),
                None,
            )
            .unwrap();
            assert_eq!(y, reference, "seed {seed}");
        }
    }

    #[test]
    fn a_mix_on_running_sums_fades_back_to_the_plan_and_keeps_the_exact_cases() {
        // an exact field toward a plan A that commands 0.2 per row; the reference holds the
        // last executed command 0.8 over the chunk with W = exp(-0.15 h), a regular transition
        let (h, m) = (50, 2);
        let plan = vec![0.2f32; h * m];
        let reference = vec![0.8f32; h * m];
        let w: Vec<f32> = (0..h * m).map(|i| (-0.15 * (i / m) as f32).exp()).collect();
        let sum_to =
            |y: &[f32], ch: usize, rows: usize| -> f32 { (0..rows).map(|r| y[r * m + ch]).sum() };
        let run = |summed: &[usize], w: &[f32], prefix_len: usize, seed: u64| {
            let g = Guidance {
                reference: &reference,
                reference_len: h,
                prefix_len,
                weights: w,
                mode: GuidanceMode::VelocityMix,
                summed_channels: summed,
            };
            integrate(
                &mut point_target(plan.clone()),
                &noise(h * m, seed),
                h,
                m,
                &g,
                &SamplerConfig::default(),
                None,
            )
            .unwrap()
        };
        // channel 1 summed, channel 0 mixed as it is
        let y = run(&[1], &w, 0, 1);
        // both start at the held command
        assert!(
            (y[0] - 0.8).abs() < 1e-5 && (y[1] - 0.8).abs() < 1e-5,
            "{:?}",
            &y[..2]
        );
        // the plain mix keeps the pull's whole offset (about sum W (0.8 - 0.2) = 4.3 rows'
        // worth) in the chunk's end point; the mix on sums returns to the plan's end point
        let plan_end = 0.2 * h as f32;
        let plain_off = sum_to(&y, 0, h) - plan_end;
        let summed_off = sum_to(&y, 1, h) - plan_end;
        assert!(plain_off > 3.5, "plain {plain_off}");
        assert!(summed_off.abs() < 0.05, "summed {summed_off}");
        // and the sums follow the held command first: the offset peaks early, then fades
        let mid = sum_to(&y, 1, 5) - 0.2 * 5.0;
        assert!(mid > 1.0, "{mid}");
        // W = 1 everywhere still reproduces the reference bit for bit, the hard prefix is exact,
        // and without a reference the summed channels change nothing
        let ones = vec![1.0f32; h * m];
        assert_eq!(run(&[0, 1], &ones, 0, 2), reference);
        let y = run(&[0, 1], &w, 3, 3);
        for i in 0..3 * m {
            assert_eq!(y[i].to_bits(), reference[i].to_bits());
        }
        let free = |summed: &[usize]| {
            let g = Guidance {
                summed_channels: summed,
                ..Guidance::none()
            };
            integrate(
                &mut point_target(plan.clone()),
                &noise(h * m, 4),
                h,
                m,
                &g,
                &SamplerConfig::default(),
                None,
            )
            .unwrap()
        };
        assert_eq!(free(&[0, 1]), free(&[]));
    }

    #[test]
    fn weight_zero_beyond_the_reference_leaves_the_policy_free() {
        let (h, m) = (10, 2);
        let reference = vec![0.5f32; 4 * m];
        let w = vec![1.0f32; h * m]; // rows ≥ reference_len must be ignored
        let g = Guidance {
            reference: &reference,
            reference_len: 4,
            prefix_len: 0,
            weights: &w,
            mode: GuidanceMode::VelocityMix,
            summed_channels: &[],
        };
        let target = vec![-0.7f32; h * m];
        let mut f = point_target(target);
        let y = integrate(
            &mut f,
            &noise(h * m, 3),
            h,
            m,
            &g,
            &SamplerConfig::default(),
            None,
        )
        .unwrap();
        assert!(y[..4 * m].iter().all(|&x| x == 0.5));
        assert!(y[4 * m..].iter().all(|&x| (x + 0.7).abs() < 1e-5));
    }

    #[test]
    fn intermediate_weights_interpolate_between_policy_and_reference() {
        let (h, m) = (8, 1);
        let reference = vec![1.0f32; h];
        let target = vec![-1.0f32; h];
        let mut errs = Vec::new();
        for w0 in [0.0f32, 0.3, 0.7, 1.0] {
            let w = vec![w0; h];
            let g = Guidance {
                reference: &reference,
                reference_len: h,
                prefix_len: 0,
                weights: &w,
                mode: GuidanceMode::VelocityMix,
                summed_channels: &[],
            };
            let mut f = point_target(target.clone());
            let y = integrate(
                &mut f,
                &noise(h, 4),
                h,
                m,
                &g,
                &SamplerConfig::default(),
                None,
            )
            .unwrap();
            errs.push((y[0] - 1.0).abs());
        }
        assert!(
            errs.windows(2).all(|p| p[1] <= p[0] + 1e-6),
            "closer to the reference as W grows: {errs:?}"
        );
        assert!(errs[3] < 1e-6 && (errs[0] - 2.0).abs() < 1e-4);
    }

    #[test]
    fn rtc_inpainting_pulls_the_guided_region_toward_the_reference() {
        let (h, m) = (20, 1);
        let reference = vec![1.0f32; 10];
        let mut w = vec![0.0f32; h];
        w[..10].fill(1.0);
        let g = Guidance {
            reference: &reference,
            reference_len: 10,
            prefix_len: 2,
            weights: &w,
            mode: GuidanceMode::RtcInpainting { beta_clip: 5.0 },
            summed_channels: &[],
        };
        let mut f = point_target(vec![-1.0; h]);
        let free = integrate(
            &mut f,
            &noise(h, 5),
            h,
            m,
            &Guidance::none(),
            &SamplerConfig::default(),
            None,
        )
        .unwrap();
        let mut f = point_target(vec![-1.0; h]);
        let y = integrate(
            &mut f,
            &noise(h, 5),
            h,
            m,
            &g,
            &SamplerConfig::default(),
            None,
        )
        .unwrap();
        for i in 2..10 {
            assert!(
                (y[i] - 1.0).abs() < (free[i] - 1.0).abs(),
                "row {i}: {} vs free {}",
                y[i],
                free[i]
            );
        }
        for i in 10..h {
            assert!((y[i] - free[i]).abs() < 1e-5, "unguided rows are untouched");
        }
    }

    #[test]
    fn bad_shapes_are_errors_not_panics() {
        let mut f = |_y: &[f32], _u: f32, v: &mut [f32]| v.fill(0.0);
        let cfg = SamplerConfig::default();
        assert!(matches!(
            integrate(&mut f, &[0.0; 3], 2, 2, &Guidance::none(), &cfg, None),
            Err(SamplerError::NoiseShape { .. })
        ));
        let r = [0.0f32; 2];
        let g = Guidance {
            reference: &r,
            reference_len: 1,
            prefix_len: 2,
            weights: &[0.0; 4],
            mode: GuidanceMode::VelocityMix,
            summed_channels: &[],
        };
        assert!(matches!(
            integrate(&mut f, &[0.0; 4], 2, 2, &g, &cfg, None),
            Err(SamplerError::PrefixTooLong { .. })
        ));
        assert!(integrate(
            &mut f,
            &[0.0; 4],
            2,
            2,
            &Guidance::none(),
            &SamplerConfig { flow_steps: 0 },
            None
        )
        .is_err());
    }

    /// A batch field that evaluates states one by one and counts its calls.
    struct Counting<F> {
        f: F,
        calls: usize,
    }

    impl<F: FnMut(&[f32], f32, &mut [f32])> BatchVelocityField for Counting<F> {
        fn velocities(&mut self, ys: &[&[f32]], u: f32, vs: &mut [&mut [f32]]) {
            self.calls += 1;
            for (y, v) in ys.iter().zip(vs.iter_mut()) {
                (self.f)(y, u, v);
            }
        }
    }

    #[test]
    fn lockstep_batches_equal_single_integrations_bit_for_bit() {
        let (h, m) = (12, 3);
        let n = h * m;
        let reference: Vec<f32> = (0..8 * m).map(|i| (i as f32 * 0.21).sin()).collect();
        let w: Vec<f32> = (0..n).map(|i| (i % 5) as f32 / 4.0).collect();
        let field = |y: &[f32], u: f32, v: &mut [f32]| {
            for i in 0..y.len() {
                v[i] = (y[i] * 1.3 - u).sin() + 0.1 * i as f32;
            }
        };
        let noises: Vec<Vec<f32>> = (0..4).map(|s| noise(n, 10 + s)).collect();
        for mode in [
            GuidanceMode::VelocityMix,
            GuidanceMode::RtcInpainting { beta_clip: 5.0 },
        ] {
            let g = Guidance {
                reference: &reference,
                reference_len: 8,
                prefix_len: 2,
                weights: &w,
                mode,
                summed_channels: &[],
            };
            let cfg = SamplerConfig::default();
            let mut batch = Counting { f: field, calls: 0 };
            let refs: Vec<&[f32]> = noises.iter().map(|z| &z[..]).collect();
            let mut paths = vec![FlowPath::default(); noises.len()];
            let got = integrate_batch(&mut batch, &refs, h, m, &g, &cfg, Some(&mut paths)).unwrap();
            assert_eq!(batch.calls, cfg.flow_steps, "one field call per Euler step");
            for (b, z) in noises.iter().enumerate() {
                let mut f = field;
                let mut path = FlowPath::default();
                let want = integrate(&mut f, z, h, m, &g, &cfg, Some(&mut path)).unwrap();
                assert_eq!(got[b], want, "draw {b}, {mode:?}");
                assert_eq!(paths[b].velocities, path.velocities);
            }
        }
    }
}
