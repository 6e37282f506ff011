//! Frozen-policy feature probe: a small causal classifier over the sequence of pooled policy
//! features F_t, a policy-side failure detector (baseline for the verifier). Per tick
//! h_t = GELU(W₁ x̃_t + b₁) on standardised features, s_t = mean of h over the last w ticks,
//! r_t = σ(w₂ · s_t + b₂). Trained by masked BCE; it never changes the policy.

use checkvla_nn::{
    bce_with_logits_loss, content_hash, gelu_backward, gelu_forward, load_safetensors_bytes,
    to_safetensors_bytes, AdamW, AdamWConfig, Grads, Linear, ParamStore, Params, Scalar,
};
use checkvla_obs::{Trajectory, TrajectoryLabel};
use faer::{Mat, MatRef};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::PolicyError;

/// Probe architecture and training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProbeConfig {
    pub hidden: usize,
    /// Causal window w (ticks) of the mean.
    pub window: usize,
    /// Full-batch AdamW steps.
    pub steps: usize,
    pub optimizer: AdamWConfig,
    /// Positive window Δ after onset (ticks) for [`probe_labels`].
    pub delta_ticks: u64,
}

impl Default for ProbeConfig {
    fn default() -> Self {
        Self {
            hidden: 32,
            window: 8,
            steps: 300,
            optimizer: AdamWConfig {
                lr: 3e-3,
                weight_decay: 1e-4,
                ..Default::default()
            },
            delta_ticks: 20,
        }
    }
}

/// One labelled sequence: features `(T, F)` row-major and a per-tick label (None = masked).
#[derive(Clone, Debug, PartialEq)]
pub struct ProbeSequence {
    pub features: Vec<f32>,
    pub labels: Vec<Option<f32>>,
}

/// Per-tick labels of a recorded episode: successes and benign perturbations are negative
/// throughout; a failed episode is negative before onset, positive on [onset, onset + Δ] and
/// masked after (no supervision after the failure is under way). A natural failure without an
/// annotated onset uses [failure − Δ, failure]; without either, everything is masked.
pub fn probe_labels(traj: &Trajectory, delta_ticks: u64) -> Vec<Option<f32>> {
    let t_len = traj.observations.len();
    let failed = !traj.success;
    let onset = match &traj.label {
        TrajectoryLabel::Nominal => None,
        TrajectoryLabel::Perturbed {
            onset_tick, benign, ..
        } => (!benign && failed).then_some(*onset_tick),
        TrajectoryLabel::NaturalFailure { onset_tick } => onset_tick
            .or_else(|| traj.failure_tick.map(|f| f.saturating_sub(delta_ticks)))
            .filter(|_| failed),
    };
    let unlabelled_failure =
        failed && onset.is_none() && matches!(traj.label, TrajectoryLabel::NaturalFailure { .. });
    (0..t_len as u64)
        .map(|t| match onset {
            _ if unlabelled_failure => None,
            None => Some(0.0),
            Some(o) if t < o => Some(0.0),
            Some(o) if t <= o + delta_ticks => Some(1.0),
            Some(_) => None,
        })
        .collect()
}

/// The probe's layers (parameters in a separate store).
#[derive(Clone, Debug)]
pub struct ProbeNet {
    pub feature_len: usize,
    pub hidden: usize,
    pub window: usize,
    pub l1: Linear, // (hidden, F)
    pub l2: Linear, // (1, hidden)
}

impl ProbeNet {
    pub fn new<T: Scalar>(
        store: &mut ParamStore<T>,
        feature_len: usize,
        hidden: usize,
        window: usize,
    ) -> Self {
        Self {
            feature_len,
            hidden,
            window: window.max(1),
            l1: Linear::new(store, "probe.l1", feature_len, hidden, true),
            l2: Linear::new(store, "probe.l2", hidden, 1, true),
        }
    }

    /// Logits of every tick, `(1, T)`, with caches for backward. x: (F, T) standardised.
    fn forward<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        x: MatRef<'_, T>,
    ) -> (Mat<T>, Mat<T>, Mat<T>, Mat<T>) {
        let t = x.ncols();
        let mut a = Mat::<T>::zeros(self.hidden, t); // (hid, T) pre-activation
        self.l1.forward(p, a.as_mut(), x);
        let mut hg = Mat::<T>::zeros(self.hidden, t); // (hid, T) GELU
        gelu_forward(hg.as_mut(), a.as_ref());
        let mut s = Mat::<T>::zeros(self.hidden, t); // (hid, T) causal window mean
        for j in 0..t {
            let lo = (j + 1).saturating_sub(self.window);
            let inv = T::from_f64(1.0 / (j + 1 - lo) as f64);
            for k in lo..=j {
                for i in 0..self.hidden {
                    s[(i, j)] += hg[(i, k)] * inv;
                }
            }
        }
        let mut logit = Mat::<T>::zeros(1, t);
        self.l2.forward(p, logit.as_mut(), s.as_ref());
        (logit, a, hg, s)
    }

    /// Masked mean BCE over labelled ticks of one sequence, `(loss, count)`; with `g`,
    /// accumulates `count`-weighted gradients (the caller divides by the total count).
    pub fn loss<T: Scalar>(
        &self,
        p: &Params<'_, T>,
        g: Option<&mut Grads<'_, T>>,
        x: MatRef<'_, T>,
        labels: &[Option<f32>],
    ) -> (f64, usize) {
        let t = x.ncols();
        let (logit, a, _hg, s) = self.forward(p, x);
        let idx: Vec<usize> = (0..t).filter(|&j| labels[j].is_some()).collect();
        if idx.is_empty() {
            return (0.0, 0);
        }
        let n = idx.len();
        let lg = Mat::<T>::from_fn(1, n, |_, k| logit[(0, idx[k])]);
        let tg = Mat::<T>::from_fn(1, n, |_, k| {
            T::from_f64(labels[idx[k]].unwrap_or(0.0) as f64)
        });
        let mut dl = Mat::<T>::zeros(1, n);
        let loss = bce_with_logits_loss(Some(dl.as_mut()), lg.as_ref(), tg.as_ref()) * n as f64;
        if let Some(g) = g {
            let scale = T::from_f64(n as f64); // undo the mean: gradient of the sum
            let mut dlogit = Mat::<T>::zeros(1, t);
            for (k, &j) in idx.iter().enumerate() {
                dlogit[(0, j)] = dl[(0, k)] * scale;
            }
            let mut ds = Mat::<T>::zeros(self.hidden, t);
            self.l2
                .backward(p, g, Some(ds.as_mut()), dlogit.as_ref(), s.as_ref());
            let mut dh = Mat::<T>::zeros(self.hidden, t);
            for j in 0..t {
                let lo = (j + 1).saturating_sub(self.window);
                let inv = T::from_f64(1.0 / (j + 1 - lo) as f64);
                for k in lo..=j {
                    for i in 0..self.hidden {
                        dh[(i, k)] += ds[(i, j)] * inv;
                    }
                }
            }
            let mut da = Mat::<T>::zeros(self.hidden, t);
            gelu_backward(da.as_mut(), dh.as_ref(), a.as_ref());
            self.l1.backward(p, g, None, da.as_ref(), x);
        }
        (loss, n)
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProbeSidecar {
    cfg: ProbeConfig,
    feature_len: usize,
    mean: Vec<f32>,
    std: Vec<f32>,
    weights_hash: String,
}

/// A trained probe with its feature standardisation.
#[derive(Clone, Debug)]
pub struct FeatureProbe {
    pub cfg: ProbeConfig,
    pub net: ProbeNet,
    pub store: ParamStore<f32>,
    pub mean: Vec<f32>, // (F)
    pub std: Vec<f32>,  // (F)
}

impl FeatureProbe {
    /// Trains on labelled sequences of pooled policy features (frozen policy).
    pub fn train(
        seqs: &[ProbeSequence],
        feature_len: usize,
        cfg: &ProbeConfig,
        rng: &mut impl Rng,
    ) -> Result<(Self, Vec<f64>), PolicyError> {
        if feature_len == 0 || cfg.hidden == 0 {
            return Err(PolicyError::InvalidConfig {
                field: "probe",
                why: "feature_len and hidden must be positive",
            });
        }
        for s in seqs {
            if s.features.len() != s.labels.len() * feature_len {
                return Err(PolicyError::Data(format!(
                    "probe sequence of {} labels has {} feature values, expected {}",
                    s.labels.len(),
                    s.features.len(),
                    s.labels.len() * feature_len
                )));
            }
            if s.features.iter().any(|x| !x.is_finite()) {
                return Err(PolicyError::NonFinite {
                    what: "probe feature",
                });
            }
        }
        // standardisation from all ticks
        let mut mean = vec![0.0f64; feature_len];
        let mut sq = vec![0.0f64; feature_len];
        let mut n = 0usize;
        for s in seqs {
            for row in s.features.chunks_exact(feature_len) {
                for (i, &x) in row.iter().enumerate() {
                    mean[i] += x as f64;
                    sq[i] += (x as f64) * (x as f64);
                }
                n += 1;
            }
        }
        let nn = n.max(1) as f64;
        let mean_f: Vec<f32> = mean.iter().map(|m| (m / nn) as f32).collect();
        let std_f: Vec<f32> = (0..feature_len)
            .map(|i| {
                let m = mean[i] / nn;
                ((sq[i] / nn - m * m).max(0.0).sqrt() as f32).max(1e-3)
            })
            .collect();
        let mut store = ParamStore::<f32>::new();
        let net = ProbeNet::new(&mut store, feature_len, cfg.hidden, cfg.window);
        store.init(rng);
        let mut probe = FeatureProbe {
            cfg: cfg.clone(),
            net,
            store,
            mean: mean_f,
            std: std_f,
        };
        let xs: Vec<Mat<f32>> = seqs
            .iter()
            .map(|s| probe.standardise(&s.features))
            .collect();
        let mut opt = AdamW::new(cfg.optimizer, &probe.store);
        let mut history = Vec::with_capacity(cfg.steps);
        for _ in 0..cfg.steps {
            probe.store.zero_grad();
            let (mut total, mut count) = (0.0, 0usize);
            {
                let (p, mut g) = probe.store.split();
                for (x, s) in xs.iter().zip(seqs) {
                    let (l, c) = probe.net.loss(&p, Some(&mut g), x.as_ref(), &s.labels);
                    total += l;
                    count += c;
                }
            }
            if count == 0 {
                return Err(PolicyError::Data("no labelled ticks for the probe".into()));
            }
            let inv = 1.0 / count as f32;
            probe.store.grads_mut().iter_mut().for_each(|g| *g *= inv);
            opt.step(&mut probe.store);
            history.push(total / count as f64);
        }
        Ok((probe, history))
    }

    /// Safetensors weights and a JSON sidecar (config, standardisation, weights hash).
    pub fn to_bytes(&self) -> (Vec<u8>, String) {
        let w = to_safetensors_bytes(&self.store, &Default::default());
        let side = ProbeSidecar {
            cfg: self.cfg.clone(),
            feature_len: self.net.feature_len,
            mean: self.mean.clone(),
            std: self.std.clone(),
            weights_hash: content_hash(&w),
        };
        (
            w,
            serde_json::to_string_pretty(&side).expect("probe sidecar serialises"),
        )
    }

    /// Inverse of [`Self::to_bytes`]; shape, name and hash mismatches are refused.
    pub fn from_bytes(weights: &[u8], sidecar_json: &str) -> Result<Self, PolicyError> {
        let bad = |why: String| PolicyError::Sidecar {
            path: "probe".into(),
            why,
        };
        let side: ProbeSidecar =
            serde_json::from_str(sidecar_json).map_err(|e| bad(e.to_string()))?;
        if side.mean.len() != side.feature_len || side.std.len() != side.feature_len {
            return Err(bad("standardisation length differs from feature_len".into()));
        }
        let mut store = ParamStore::<f32>::new();
        let net = ProbeNet::new(
            &mut store,
            side.feature_len,
            side.cfg.hidden,
            side.cfg.window,
        );
        let loaded = load_safetensors_bytes(&mut store, weights)?;
        if loaded.hash != side.weights_hash {
            return Err(bad("weights hash differs from the sidecar's".into()));
        }
        Ok(Self {
            cfg: side.cfg,
            net,
            store,
            mean: side.mean,
            std: side.std,
        })
    }

    fn standardise(&self, features: &[f32]) -> Mat<f32> {
        let f = self.net.feature_len;
        let t = features.len() / f;
        Mat::from_fn(f, t, |i, j| {
            (features[j * f + i] - self.mean[i]) / self.std[i]
        })
    }

    /// Risk r_t ∈ (0, 1) for every tick of a feature sequence `(T, F)` (causal: r_t uses only
    /// ticks ≤ t, so scoring a growing prefix gives the same values as scoring it online).
    pub fn scores(&self, features: &[f32]) -> Result<Vec<f32>, PolicyError> {
        let f = self.net.feature_len;
        if features.len() % f != 0 {
            return Err(PolicyError::InputShape);
        }
        if features.iter().any(|x| !x.is_finite()) {
            return Err(PolicyError::NonFinite {
                what: "probe feature",
            });
        }
        let x = self.standardise(features);
        let (logit, ..) = self.net.forward(&self.store.params(), x.as_ref());
        Ok((0..logit.ncols())
            .map(|j| 1.0 / (1.0 + (-logit[(0, j)]).exp()))
            .collect())
    }

    /// Risk at the last tick given the features of the last ≤ `window` ticks `(T', F)`.
    pub fn score_latest(&self, recent: &[f32]) -> Result<f32, PolicyError> {
        let f = self.net.feature_len;
        let t = recent.len() / f;
        let from = t.saturating_sub(self.net.window);
        let s = self.scores(&recent[from * f..])?;
        s.last().copied().ok_or(PolicyError::InputShape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use checkvla_nn::gradcheck::{check_gradient, Tolerance};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn labels_are_negative_before_onset_positive_in_the_window_and_masked_after() {
        let traj = |label: TrajectoryLabel, success: bool| Trajectory {
            task: "t".into(),
            kitchen_seed: 0,
            episode_seed: 0,
            observations: (0..10)
                .map(|t| checkvla_obs::Observation {
                    tick: t,
                    proprio: Default::default(),
                    entities: vec![],
                    instruction: String::new(),
                    subtask: String::new(),
                    head_depth: None,
                    wrist_depth: None,
                    range_scan: None,
                })
                .collect(),
            actions: vec![],
            chunk_starts: vec![0],
            success,
            label,
            failure_tick: (!success).then_some(9),
            off_label_ticks: Vec::new(),
            success_tick: None,
        };
        let perturbed = |benign| TrajectoryLabel::Perturbed {
            family: "impulse".into(),
            severity: "high".into(),
            onset_tick: 4,
            benign,
        };
        let l = probe_labels(&traj(perturbed(false), false), 2);
        let want: Vec<Option<f32>> = [0., 0., 0., 0., 1., 1., 1.]
            .iter()
            .map(|&x| Some(x))
            .chain([None, None, None])
            .collect();
        assert_eq!(l, want);
        assert!(probe_labels(&traj(perturbed(true), true), 2)
            .iter()
            .all(|x| *x == Some(0.0)));
        assert!(probe_labels(&traj(TrajectoryLabel::Nominal, true), 2)
            .iter()
            .all(|x| *x == Some(0.0)));
        let nat = probe_labels(
            &traj(TrajectoryLabel::NaturalFailure { onset_tick: None }, false),
            2,
        );
        assert_eq!(nat[6], Some(0.0));
        assert_eq!(nat[7], Some(1.0));
    }

    #[test]
    fn probe_backward_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut store = ParamStore::<f64>::new();
        let net = ProbeNet::new(&mut store, 5, 4, 3);
        store.init(&mut rng);
        let x = Mat::<f64>::from_fn(5, 7, |i, j| ((i * 7 + j) as f64 * 0.61).sin());
        let labels: Vec<Option<f32>> = vec![
            Some(0.0),
            None,
            Some(1.0),
            Some(0.0),
            Some(1.0),
            None,
            Some(1.0),
        ];
        {
            let (p, mut g) = store.split();
            net.loss(&p, Some(&mut g), x.as_ref(), &labels);
        }
        let analytic = store.grads().to_vec();
        check_gradient(
            "probe",
            &mut store,
            |s| s.values_mut(),
            &analytic,
            |s| net.loss(&s.params(), None, x.as_ref(), &labels).0,
            Tolerance::default(),
        )
        .unwrap();
    }

    #[test]
    fn probe_learns_a_separable_signal_in_the_features() {
        // Failing sequences carry a drift in a few feature dims after onset; nominal ones don't.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let f = 16;
        let make = |failing: bool, rng: &mut ChaCha8Rng| {
            let t_len = 40;
            let onset = 15;
            let mut feats = Vec::with_capacity(t_len * f);
            let mut labels = Vec::with_capacity(t_len);
            for t in 0..t_len {
                for i in 0..f {
                    let mut v: f32 = rng.gen_range(-1.0..1.0);
                    if failing && t >= onset && i < 3 {
                        v += 1.5;
                    }
                    feats.push(v);
                }
                labels.push(match (failing, t) {
                    (false, _) => Some(0.0),
                    (true, t) if t < onset => Some(0.0),
                    (true, t) if t <= onset + 15 => Some(1.0),
                    _ => None,
                });
            }
            ProbeSequence {
                features: feats,
                labels,
            }
        };
        let train: Vec<ProbeSequence> = (0..20).map(|k| make(k % 2 == 0, &mut rng)).collect();
        let test: Vec<ProbeSequence> = (0..10).map(|k| make(k % 2 == 0, &mut rng)).collect();
        let (probe, hist) =
            FeatureProbe::train(&train, f, &ProbeConfig::default(), &mut rng).unwrap();
        assert!(hist.last().unwrap() < &(0.5 * hist[0]), "loss {hist:?}");
        let (mut pos, mut neg) = (Vec::new(), Vec::new());
        for s in &test {
            let r = probe.scores(&s.features).unwrap();
            for (ri, l) in r.iter().zip(&s.labels) {
                match l {
                    Some(1.0) => pos.push(*ri),
                    Some(_) => neg.push(*ri),
                    None => {}
                }
            }
        }
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        assert!(
            mean(&pos) > 0.7 && mean(&neg) < 0.3,
            "pos {} neg {}",
            mean(&pos),
            mean(&neg)
        );
        // causal: the score at t does not change when later ticks are appended
        let s = &test[0].features;
        let full = probe.scores(s).unwrap();
        let part = probe.scores(&s[..20 * f]).unwrap();
        assert_eq!(&full[..20], &part[..]);
        assert_eq!(probe.score_latest(&s[..20 * f]).unwrap(), part[19]);
        let (w, side) = probe.to_bytes();
        let back = FeatureProbe::from_bytes(&w, &side).unwrap();
        assert_eq!(back.scores(s).unwrap(), full);
    }
}
