//! Percentile bootstraps for paired differences (treatment − baseline): a flat
//! paired bootstrap over episodes and the hierarchical one (tasks, then episodes
//! within each drawn task). Randomness is injected; no BCa or studentised variants.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::summary::quantile_sorted;
use crate::{check_confidence, StatsError};

/// One paired observation: the same episode (seed, scene, snapshot) under two arms.
/// For task success both values are 0 or 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    pub baseline: f64,
    pub treatment: f64,
}

impl Paired {
    /// treatment − baseline.
    pub fn diff(&self) -> f64 {
        self.treatment - self.baseline
    }
}

/// The paired episodes of one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskPairs {
    pub task: String,
    pub pairs: Vec<Paired>,
}

/// How the hierarchical statistic averages over tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskWeighting {
    /// Mean over tasks of each task's mean difference (the paper's "task-count
    /// weighted" average: every task counts once).
    #[default]
    Task,
    /// Mean over all episodes pooled (tasks with more episodes count more).
    Episode,
}

/// Bootstrap settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BootstrapOptions {
    /// Number of bootstrap replicates B.
    pub n_resamples: usize,
    /// Two-sided percentile level, e.g. 0.95.
    pub confidence: f64,
    /// Averaging rule of the hierarchical statistic (ignored by the flat bootstrap).
    pub weighting: TaskWeighting,
}

impl Default for BootstrapOptions {
    fn default() -> Self {
        BootstrapOptions {
            n_resamples: 10_000,
            confidence: 0.95,
            weighting: TaskWeighting::Task,
        }
    }
}

/// A percentile bootstrap interval of a mean paired difference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BootstrapInterval {
    /// The statistic on the original sample.
    pub estimate: f64,
    /// (1 − confidence)/2 percentile of the replicates (type-7).
    pub lo: f64,
    /// (1 + confidence)/2 percentile of the replicates (type-7).
    pub hi: f64,
    /// Standard deviation of the replicates.
    pub std_error: f64,
    pub n_resamples: usize,
    pub confidence: f64,
    /// Number of top-level resampling units (episodes, or tasks for the hierarchical bootstrap).
    pub n_units: usize,
}

fn check_options(opts: &BootstrapOptions) -> Result<(), StatsError> {
    check_confidence(opts.confidence)?;
    if opts.n_resamples == 0 {
        return Err(StatsError::InvalidArgument("n_resamples must be positive"));
    }
    Ok(())
}

fn check_finite(pairs: &[Paired]) -> Result<(), StatsError> {
    match pairs.iter().position(|p| !p.diff().is_finite()) {
        Some(i) => Err(StatsError::NonFinite(i)),
        None => Ok(()),
    }
}

fn finish(
    estimate: f64,
    mut reps: Vec<f64>,
    opts: &BootstrapOptions,
    n_units: usize,
) -> BootstrapInterval {
    let b = reps.len() as f64;
    let mean = reps.iter().sum::<f64>() / b;
    let var = reps.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / (b - 1.0).max(1.0);
    reps.sort_by(f64::total_cmp);
    let a = 1.0 - opts.confidence;
    BootstrapInterval {
        estimate,
        lo: quantile_sorted(&reps, a / 2.0),
        hi: quantile_sorted(&reps, 1.0 - a / 2.0),
        std_error: var.sqrt(),
        n_resamples: reps.len(),
        confidence: opts.confidence,
        n_units,
    }
}

fn mean_diff(pairs: &[Paired]) -> f64 {
    pairs.iter().map(Paired::diff).sum::<f64>() / pairs.len() as f64
}

/// Flat paired bootstrap of mean(treatment − baseline): resample episodes with
/// replacement, keeping each pair together. Errors on empty input or non-finite values.
pub fn paired_bootstrap<R: Rng + ?Sized>(
    pairs: &[Paired],
    opts: &BootstrapOptions,
    rng: &mut R,
) -> Result<BootstrapInterval, StatsError> {
    check_options(opts)?;
    if pairs.is_empty() {
        return Err(StatsError::Empty("paired bootstrap without pairs"));
    }
    check_finite(pairs)?;
    let n = pairs.len();
    let reps = (0..opts.n_resamples)
        .map(|_| {
            (0..n)
                .map(|_| pairs[rng.gen_range(0..n)].diff())
                .sum::<f64>()
                / n as f64
        })
        .collect();
    Ok(finish(mean_diff(pairs), reps, opts, n))
}

/// Hierarchical paired bootstrap: draw T tasks with replacement from the T
/// non-empty tasks, then, inside every drawn task, its n_j episode pairs with
/// replacement; the replicate statistic follows `opts.weighting`. Tasks without
/// pairs are skipped. Errors when no task has pairs or values are non-finite.
pub fn hierarchical_paired_bootstrap<R: Rng + ?Sized>(
    tasks: &[TaskPairs],
    opts: &BootstrapOptions,
    rng: &mut R,
) -> Result<BootstrapInterval, StatsError> {
    check_options(opts)?;
    let tasks: Vec<&TaskPairs> = tasks.iter().filter(|t| !t.pairs.is_empty()).collect();
    if tasks.is_empty() {
        return Err(StatsError::Empty("hierarchical bootstrap without pairs"));
    }
    for t in &tasks {
        check_finite(&t.pairs)?;
    }
    let stat = |groups: &mut dyn Iterator<Item = (f64, usize)>| -> f64 {
        // groups yield (sum of diffs, count) per drawn task
        let (mut num, mut den, mut task_sum, mut n_tasks) = (0.0, 0usize, 0.0, 0usize);
        for (s, c) in groups {
            num += s;
            den += c;
            task_sum += s / c as f64;
            n_tasks += 1;
        }
        match opts.weighting {
            TaskWeighting::Task => task_sum / n_tasks as f64,
            TaskWeighting::Episode => num / den as f64,
        }
    };
    let estimate = stat(
        &mut tasks
            .iter()
            .map(|t| (t.pairs.iter().map(Paired::diff).sum(), t.pairs.len())),
    );
    let n_tasks = tasks.len();
    let mut reps = Vec::with_capacity(opts.n_resamples);
    for _ in 0..opts.n_resamples {
        let mut drawn = (0..n_tasks).map(|_| {
            let pairs = &tasks[rng.gen_range(0..n_tasks)].pairs;
            let n = pairs.len();
            let s: f64 = (0..n).map(|_| pairs[rng.gen_range(0..n)].diff()).sum();
            (s, n)
        });
        reps.push(stat(&mut drawn));
    }
    Ok(finish(estimate, reps, opts, n_tasks))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn opts(b: usize) -> BootstrapOptions {
        BootstrapOptions {
            n_resamples: b,
            ..Default::default()
        }
    }

    #[test]
    fn paired_bootstrap_is_deterministic_given_the_seed_and_brackets_the_estimate() {
        let pairs: Vec<Paired> = (0..60)
            .map(|i| Paired {
                baseline: (i % 3 == 0) as u8 as f64,
                treatment: (i % 2 == 0) as u8 as f64,
            })
            .collect();
        let a = paired_bootstrap(&pairs, &opts(2000), &mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        let b = paired_bootstrap(&pairs, &opts(2000), &mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        assert_eq!(a, b);
        assert!(a.lo < a.estimate && a.estimate < a.hi, "{a:?}");
        // bootstrap s.e. of a mean ≈ sd/√n
        let d: Vec<f64> = pairs.iter().map(Paired::diff).collect();
        let m = d.iter().sum::<f64>() / 60.0;
        let sd = (d.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / 60.0).sqrt();
        assert!(
            (a.std_error - sd / 60f64.sqrt()).abs() < 0.15 * sd / 60f64.sqrt(),
            "{a:?}"
        );
    }

    #[test]
    fn constant_differences_give_a_degenerate_interval() {
        let pairs = vec![
            Paired {
                baseline: 0.0,
                treatment: 1.0
            };
            10
        ];
        let r = paired_bootstrap(&pairs, &opts(100), &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
        assert_eq!((r.lo, r.estimate, r.hi, r.std_error), (1.0, 1.0, 1.0, 0.0));
    }

    #[test]
    fn hierarchical_bootstrap_weights_tasks_equally_and_widens_with_task_heterogeneity() {
        let mk = |task: &str, n: usize, d: f64| TaskPairs {
            task: task.into(),
            pairs: vec![
                Paired {
                    baseline: 0.0,
                    treatment: d
                };
                n
            ],
        };
        let tasks = vec![
            mk("a", 2, 1.0),
            mk("b", 18, 0.0),
            TaskPairs {
                task: "empty".into(),
                pairs: vec![],
            },
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let t = hierarchical_paired_bootstrap(&tasks, &opts(4000), &mut rng).unwrap();
        assert!((t.estimate - 0.5).abs() < 1e-12);
        assert_eq!(t.n_units, 2);
        // only task-level variation: replicates take values 0, 0.5, 1
        assert_eq!((t.lo, t.hi), (0.0, 1.0));
        let e = hierarchical_paired_bootstrap(
            &tasks,
            &BootstrapOptions {
                weighting: TaskWeighting::Episode,
                ..opts(10)
            },
            &mut rng,
        )
        .unwrap();
        assert!((e.estimate - 0.1).abs() < 1e-12);
    }

    #[test]
    fn bootstraps_reject_empty_or_non_finite_input() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!(paired_bootstrap(&[], &opts(10), &mut rng).is_err());
        assert!(hierarchical_paired_bootstrap(&[], &opts(10), &mut rng).is_err());
        let bad = [Paired {
            baseline: f64::NAN,
            treatment: 0.0,
        }];
        assert_eq!(
            paired_bootstrap(&bad, &opts(10), &mut rng),
            Err(StatsError::NonFinite(0))
        );
        let one = [Paired {
            baseline: 0.0,
            treatment: 1.0,
        }];
        assert!(paired_bootstrap(&one, &opts(0), &mut rng).is_err());
    }
}
