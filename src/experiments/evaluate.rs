//! `checkvla evaluate`: the policy's success over many tasks in one execution mode (open loop
//! by default) on held-out kitchens, per task and averaged over each task kind (atomic,
//! composite-seen, composite-unseen), with exact intervals; per-episode results are written
//! as they finish (resumable) and the per-task rates are plotted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use checkvla_control::ExecutionMode;
use checkvla_stats::binomial::clopper_pearson;
use serde::{Deserialize, Serialize};

use super::assets::AssetPaths;
use super::batch::run_jobs;
use super::episode::EpisodeResult;
use super::run::{
    episode_specs, grasp_and_lift_rates, mean_subgoal_progress, mode_name, run_spec, summarize,
    Models, RunSummary, WorldCache,
};
use crate::kitchen::layout::Split;
use crate::kitchen::tasks::{registry, TaskDef, TaskKind};
use crate::report::plot::{write_category_plot, CategoryGroup, CategoryPlot, Estimate};
use crate::settings::Settings;

/// Job ids: the task's index in the registry times this, plus the episode index, so a results
/// file stays valid when the task list of a resumed run changes.
const JOBS_PER_TASK: u64 = 1_000_000;

pub struct EvalArgs {
    pub tasks: Vec<TaskDef>,
    pub mode: ExecutionMode,
    pub episodes: usize,
    pub seed: u64,
    pub split: Split,
    pub out: Option<PathBuf>,
    pub assets: AssetPaths,
}

/// The macro average over the tasks of one kind (each task weighs the same) and the pooled
/// episode count with its exact interval.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KindSummary {
    pub kind: String,
    pub tasks: usize,
    /// mean over tasks of the per-task success rate
    pub mean_success: f64,
    pub episodes: usize,
    pub successes: usize,
    /// Clopper-Pearson 95 % interval of the pooled rate successes / episodes
    pub pooled_interval_95: (f64, f64),
    /// Successes by the policy call during whose chunk they came: entry i counts the
    /// successful episodes that had made i + 1 calls (open loop: succeeded in chunk i + 1).
    /// Shows whether the policy recovers once a chunk has missed. Sums to `successes`.
    pub successes_by_call: Vec<usize>,
    /// mean over the kind's episodes of the fraction of subgoals reached (composites: how far
    /// they get when they fail)
    #[serde(default)]
    pub subgoal_progress: Option<f64>,
    /// over the kind's episodes of tasks with an object: the fraction that ever held it and
    /// the fraction that lifted it (where pick-and-place fails: before or after the grasp)
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp_rate: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lift_rate: Option<f64>,
}

fn progress_note(p: Option<f64>, grasp: Option<f64>, lift: Option<f64>) -> String {
    let mut s = p
        .map(|p| format!(", {:.0}% of subgoals reached", 100.0 * p))
        .unwrap_or_default();
    if let (Some(g), Some(l)) = (grasp, lift) {
        s += &format!(
            ", object grasped in {:.0}% and lifted in {:.0}%",
            100.0 * g,
            100.0 * l
        );
    }
    s
}

/// Entry i: successful episodes among `rows` that made i + 1 policy calls (one that succeeded
/// before its first call counts in entry 0).
pub fn successes_by_call<'a>(rows: impl IntoIterator<Item = &'a EpisodeResult>) -> Vec<usize> {
    let mut out: Vec<usize> = Vec::new();
    for r in rows.into_iter().filter(|r| r.success) {
        let i = (r.policy_calls as usize).saturating_sub(1);
        if out.len() <= i {
            out.resize(i + 1, 0);
        }
        out[i] += 1;
    }
    out
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub mode: String,
    pub split: String,
    pub episodes_per_task: usize,
    pub tasks: Vec<(String, RunSummary)>,
    pub kinds: Vec<KindSummary>,
}

impl EvalReport {
    pub fn lines(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (kind, s) in &self.tasks {
            out.push(format!(
                "{:<28} {:<17} {:>3}/{:<3} = {:>5.1}% (95% CI {:>5.1}-{:>5.1}%), {:.1} calls/episode{}",
                s.task,
                kind,
                s.successes,
                s.episodes,
                100.0 * s.success_rate,
                100.0 * s.success_interval_95.0,
                100.0 * s.success_interval_95.1,
                s.policy_calls_per_episode,
                progress_note(s.subgoal_progress, s.grasp_rate, s.lift_rate)
            ));
        }
        for k in &self.kinds {
            out.push(format!(
                "{} [{}]: mean over {} tasks {:.1}%; pooled {}/{} (95% CI {:.1}-{:.1}%){}",
                k.kind,
                self.mode,
                k.tasks,
                100.0 * k.mean_success,
                k.successes,
                k.episodes,
                100.0 * k.pooled_interval_95.0,
                100.0 * k.pooled_interval_95.1,
                progress_note(k.subgoal_progress, k.grasp_rate, k.lift_rate)
            ));
            if k.successes > 0 {
                let by: Vec<String> = k
                    .successes_by_call
                    .iter()
                    .enumerate()
                    .filter(|(_, &n)| n > 0)
                    .map(|(i, n)| format!("call {}: {n}", i + 1))
                    .collect();
                out.push(format!(
                    "{} successes by the policy call they came in: {}",
                    k.kind,
                    by.join(", ")
                ));
            }
        }
        out
    }

    /// Per-task success with intervals, one bar colour per task kind.
    pub fn plot(&self) -> CategoryPlot {
        let mut p = CategoryPlot::new(
            &format!(
                "{} success, {} kitchens, {} ep/task",
                self.mode, self.split, self.episodes_per_task
            ),
            "task",
            "success rate",
        )
        .with_range((0.0, 1.0));
        p.categories = self.tasks.iter().map(|(_, s)| s.task.clone()).collect();
        p.width = (160 + 48 * self.tasks.len()).max(640);
        p.annotate = false;
        let kinds: Vec<String> = self.kinds.iter().map(|k| k.kind.clone()).collect();
        for kind in kinds {
            p.groups.push(CategoryGroup {
                label: kind.clone(),
                values: self
                    .tasks
                    .iter()
                    .map(|(k, s)| {
                        (*k == kind).then(|| {
                            Estimate::with_interval(
                                s.success_rate,
                                s.success_interval_95.0,
                                s.success_interval_95.1,
                            )
                        })
                    })
                    .collect(),
                color: None,
            });
        }
        p
    }

    /// Writes `evaluation.json` and `evaluation.png` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        let json = dir.join("evaluation.json");
        std::fs::write(&json, serde_json::to_string_pretty(self)?)
            .with_context(|| format!("writing {}", json.display()))?;
        let png = dir.join("evaluation.png");
        write_category_plot(&png, &self.plot())?;
        Ok(vec![json, png])
    }
}

/// Runs `episodes` episodes of every task, in parallel over all (task, episode) pairs.
pub fn evaluate(args: &EvalArgs, settings: &Settings) -> Result<EvalReport> {
    if args.tasks.is_empty() {
        anyhow::bail!("no tasks to evaluate");
    }
    // each task's index in the registry: the stable part of its job ids
    let reg = registry();
    let ids: Vec<u64> = args
        .tasks
        .iter()
        .map(|t| {
            reg.iter()
                .position(|r| r.name == t.name)
                .map(|i| i as u64)
                .with_context(|| format!("task {} is not in the registry", t.name))
        })
        .collect::<Result<_>>()?;
    let mut specs = BTreeMap::new();
    for (t, &ti) in args.tasks.iter().zip(&ids) {
        let s = episode_specs(
            t.name,
            args.mode,
            args.episodes,
            args.seed,
            None,
            args.split,
        )?;
        for (i, spec) in s.into_iter().enumerate() {
            specs.insert(ti * JOBS_PER_TASK + i as u64, spec);
        }
    }
    let models = Models::load(&args.assets, args.mode, settings)?;
    let results_path = match &args.out {
        Some(dir) => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let config = crate::config::to_toml(settings)?;
            let results = dir.join("episodes.jsonl");
            // the tasks and the episode count may change between resumed runs (job ids are
            // per task and episode); what each episode is and what ran it may not
            let identity = serde_json::json!({
                "command": "evaluate",
                "mode": mode_name(args.mode),
                "split": format!("{:?}", args.split),
                "seed": args.seed,
                "settings": settings.hash(),
                "models": models.provenance,
            });
            super::batch::claim_results(&results, &identity, &config)?;
            std::fs::write(dir.join("config.toml"), config)?;
            Some(results)
        }
        None => None,
    };
    let cache = WorldCache::default();
    let jobs: Vec<u64> = specs.keys().copied().collect();
    let rows = run_jobs("episodes", &jobs, results_path.as_deref(), |j| {
        let spec = &specs[&j];
        let world = cache.get(spec.kitchen_seed)?;
        run_spec(&world, spec, settings, &models, None)
    })?;
    let mut by_task: BTreeMap<u64, Vec<EpisodeResult>> = BTreeMap::new();
    for (j, r) in rows {
        by_task.entry(j / JOBS_PER_TASK).or_default().push(r);
    }
    let mut tasks = Vec::new();
    let mut task_rows: Vec<Vec<EpisodeResult>> = Vec::new();
    for (t, ti) in args.tasks.iter().zip(&ids) {
        let rows = by_task.remove(ti).unwrap_or_default();
        tasks.push((
            t.kind.as_str().to_string(),
            summarize(t.name, args.mode, &rows),
        ));
        task_rows.push(rows);
    }
    let mut kinds: Vec<KindSummary> = Vec::new();
    for kind in [
        TaskKind::Atomic,
        TaskKind::CompositeSeen,
        TaskKind::CompositeUnseen,
    ]
    .map(TaskKind::as_str)
    {
        let of: Vec<&RunSummary> = tasks
            .iter()
            .filter(|(k, _)| k == kind)
            .map(|(_, s)| s)
            .collect();
        if of.is_empty() {
            continue;
        }
        let kind_rows = || {
            tasks
                .iter()
                .zip(&task_rows)
                .filter(|((k, _), _)| k == kind)
                .flat_map(|(_, rows)| rows)
        };
        let successes_by_call = successes_by_call(kind_rows());
        let subgoal_progress = mean_subgoal_progress(kind_rows());
        let (grasp_rate, lift_rate) = grasp_and_lift_rates(kind_rows());
        let episodes: usize = of.iter().map(|s| s.episodes).sum();
        let successes: usize = of.iter().map(|s| s.successes).sum();
        let ci = clopper_pearson(successes as u64, episodes as u64, 0.95)
            .map(|i| (i.lo, i.hi))
            .unwrap_or((0.0, 1.0));
        kinds.push(KindSummary {
            kind: kind.to_string(),
            tasks: of.len(),
            mean_success: of.iter().map(|s| s.success_rate).sum::<f64>() / of.len() as f64,
            episodes,
            successes,
            pooled_interval_95: ci,
            successes_by_call,
            subgoal_progress,
            grasp_rate,
            lift_rate,
        });
    }
    let report = EvalReport {
        mode: mode_name(args.mode).to_string(),
        split: args.split.as_str().to_string(),
        episodes_per_task: args.episodes,
        tasks,
        kinds,
    };
    if let Some(dir) = &args.out {
        report.write(dir)?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(success: bool, calls: u64) -> EpisodeResult {
        serde_json::from_value(serde_json::json!({
            "task": "close-drawer", "kitchen_seed": 6, "episode_seed": 0, "mode": "open_loop",
            "perturbation": null, "success": success,
            "end_reason": if success { "success" } else { "env_timeout" },
            "ticks": 50 * calls, "policy_calls": calls, "interventions": 0,
            "deployed_rewrites": 0, "first_alarm_tick": null, "onset_tick": null,
            "realarm": false, "switch_jumps": [], "subgoal_regressions": 0, "grasp_losses": 0,
            "sim_unstable": false
        }))
        .unwrap()
    }

    #[test]
    fn successes_are_counted_by_the_call_they_came_in_and_failures_not_at_all() {
        let rows = [
            row(true, 1),
            row(false, 4),
            row(true, 3),
            row(true, 1),
            row(false, 2),
        ];
        assert_eq!(successes_by_call(&rows), vec![2, 0, 1]);
        assert!(successes_by_call(&[row(false, 4)]).is_empty());
    }
}
