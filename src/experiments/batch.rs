//! Batches of independent jobs (episodes) on rayon with results that are written as they are
//! produced and resumable: each finished job appends one JSON line `{"job": id, "result": …}`
//! to the results file; a rerun skips the ids already there. Results come back sorted by job
//! id, so the outcome does not depend on the thread count.

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::de::DeserializeOwned;
use serde::Serialize;

#[derive(Serialize, serde::Deserialize)]
struct Line<T> {
    job: u64,
    result: T,
}

/// A progress line on stderr when it is a terminal; silent otherwise.
pub struct Progress {
    label: String,
    total: usize,
    done: usize,
    start: Instant,
    tty: bool,
    last_draw: Instant,
}

impl Progress {
    pub fn new(label: &str, total: usize) -> Progress {
        Progress {
            label: label.to_string(),
            total,
            done: 0,
            start: Instant::now(),
            tty: std::io::stderr().is_terminal(),
            last_draw: Instant::now(),
        }
    }
    pub fn inc(&mut self, n: usize) {
        self.done += n;
        if self.tty && (self.last_draw.elapsed().as_millis() > 100 || self.done == self.total) {
            self.last_draw = Instant::now();
            let frac = self.done as f64 / self.total.max(1) as f64;
            let width = 30;
            let filled = (frac * width as f64).round() as usize;
            let elapsed = self.start.elapsed().as_secs_f64();
            let eta = if self.done > 0 {
                elapsed / self.done as f64 * (self.total - self.done) as f64
            } else {
                0.0
            };
            eprint!(
                "\r{} [{}{}] {}/{} {:.0}s eta {:.0}s ",
                self.label,
                "#".repeat(filled),
                "-".repeat(width - filled),
                self.done,
                self.total,
                elapsed,
                eta
            );
            if self.done == self.total {
                eprintln!();
            }
        }
    }
}

/// What the rows of a results file depend on, kept beside it as `<results stem>.run.json`:
/// the command, its execution mode and episode choice, the settings hash and the checkpoints
/// ([`super::run::Models::provenance`]). A run that would add rows to a results file written
/// under another identity is refused, naming the keys that differ, since resuming it would mix
/// two experiments' rows. A results file without the record (written before it existed) is
/// resumed only if the `config.toml` beside it is this run's configuration.
pub fn claim_results(
    results: &Path,
    identity: &serde_json::Value,
    config_toml: &str,
) -> Result<()> {
    let record = results.with_extension("run.json");
    let has_rows = std::fs::metadata(results).is_ok_and(|m| m.len() > 0);
    if has_rows {
        let fix = "write to another --out folder, or delete its results to start over";
        match std::fs::read_to_string(&record) {
            Ok(text) => {
                let kept: serde_json::Value = serde_json::from_str(&text)
                    .with_context(|| format!("{} is not a run record", record.display()))?;
                let differ = identity_differences(&kept, identity);
                if !differ.is_empty() {
                    anyhow::bail!(
                        "{} holds rows of another run ({}): {fix}",
                        results.display(),
                        differ.join("; ")
                    );
                }
            }
            Err(_) => {
                let config = results.with_file_name("config.toml");
                let kept = std::fs::read_to_string(&config).unwrap_or_default();
                if kept != config_toml {
                    anyhow::bail!(
                        "{} holds rows without a run record, and {} is not this run's configuration (or is missing): {fix}",
                        results.display(),
                        config.display()
                    );
                }
                eprintln!(
                    "note: resuming {} (written before runs kept a record of their checkpoints; its configuration matches)",
                    results.display()
                );
            }
        }
    }
    std::fs::write(&record, serde_json::to_string_pretty(identity)?)
        .with_context(|| format!("writing {}", record.display()))?;
    Ok(())
}

/// The keys (dotted for nested objects) on which two run records differ, with both values.
fn identity_differences(kept: &serde_json::Value, now: &serde_json::Value) -> Vec<String> {
    fn walk(prefix: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        match (a, b) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    let null = serde_json::Value::Null;
                    walk(
                        &key,
                        x.get(k).unwrap_or(&null),
                        y.get(k).unwrap_or(&null),
                        out,
                    );
                }
            }
            _ if a != b => out.push(format!("{prefix}: kept {a}, this run {b}")),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", kept, now, &mut out);
    out
}

/// Run `f` on every job id in `jobs` in parallel, the workers taking jobs in the order of
/// `jobs` (longest first keeps the cores busy to the end). With `results` set, finished jobs
/// are appended to that JSONL file and jobs already present there are not run again. The
/// first error stops the workers from taking new jobs and is returned.
pub fn run_jobs<T, F>(
    label: &str,
    jobs: &[u64],
    results: Option<&Path>,
    f: F,
) -> Result<BTreeMap<u64, T>>
where
    T: Serialize + DeserializeOwned + Send,
    F: Fn(u64) -> Result<T> + Sync,
{
    let mut done: BTreeMap<u64, T> = BTreeMap::new();
    if let Some(path) = results {
        if path.exists() {
            let file =
                std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
            for (i, line) in BufReader::new(file).lines().enumerate() {
                let line = line?;
                if line.trim().is_empty() {
                    continue;
                }
                match serde_json::from_str::<Line<T>>(&line) {
                    Ok(l) => {
                        done.insert(l.job, l.result);
                    }
                    // a line cut short by an interruption is dropped and its job rerun
                    Err(_) if i > 0 => {}
                    Err(e) => anyhow::bail!(
                        "{} is not a results file of this command: {e}",
                        path.display()
                    ),
                }
            }
        }
    }
    let todo: Vec<u64> = jobs
        .iter()
        .copied()
        .filter(|j| !done.contains_key(j))
        .collect();
    let writer = match results {
        Some(path) => {
            let cut_short = std::fs::read(path)
                .map(|b| !b.is_empty() && !b.ends_with(b"\n"))
                .unwrap_or(false);
            let mut file = OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .with_context(|| format!("opening {}", path.display()))?;
            if cut_short {
                writeln!(file)?; // end the line an interruption cut short
            }
            Some(Mutex::new(file))
        }
        None => None,
    };
    let progress = Mutex::new(Progress::new(label, jobs.len()));
    progress.lock().unwrap().inc(jobs.len() - todo.len());
    // The workers take the jobs in the order given (a caller that knows which jobs are long
    // puts them first, so that no core is left idle behind one long job at the end).
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let finished: Mutex<Vec<(u64, T)>> = Mutex::new(Vec::with_capacity(todo.len()));
    let run_one = |job: u64| -> Result<(u64, T)> {
        let r = f(job).with_context(|| format!("{label}: job {job}"))?;
        if let Some(w) = &writer {
            let line = serde_json::to_string(&Line { job, result: &r })?;
            let mut w = w.lock().unwrap();
            writeln!(w, "{line}")?;
            w.flush()?;
        }
        progress.lock().unwrap().inc(1);
        Ok((job, r))
    };
    let workers = rayon::current_num_threads().clamp(1, todo.len().max(1));
    (0..workers).into_par_iter().for_each(|_| loop {
        if failed.load(Ordering::SeqCst) {
            break;
        }
        let i = next.fetch_add(1, Ordering::SeqCst);
        let Some(&job) = todo.get(i) else { break };
        match run_one(job) {
            Ok(r) => finished.lock().unwrap().push(r),
            Err(e) => {
                failed.store(true, Ordering::SeqCst);
                first_error.lock().unwrap().get_or_insert(e);
                break;
            }
        }
    });
    if let Some(e) = first_error.into_inner().unwrap() {
        return Err(e);
    }
    let fresh = finished.into_inner().unwrap();
    done.extend(fresh);
    Ok(done.into_iter().filter(|(k, _)| jobs.contains(k)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_results_file_resumes_only_under_the_run_record_it_was_made_with() {
        let dir = std::env::temp_dir().join(format!("checkvla-claim-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let results = dir.join("rows.jsonl");
        let id = serde_json::json!({"mode": "open-loop", "models": {"policy": "a"}});
        // a new file: claimed, and the record written beside it
        claim_results(&results, &id, "cfg").unwrap();
        assert!(dir.join("rows.run.json").exists());
        std::fs::write(&results, "{\"job\":0,\"result\":1}\n").unwrap();
        claim_results(&results, &id, "cfg").unwrap();
        let other = serde_json::json!({"mode": "checkvla", "models": {"policy": "b"}});
        let e = claim_results(&results, &other, "cfg")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("mode: kept \"open-loop\", this run \"checkvla\"")
                && e.contains("models.policy: kept \"a\", this run \"b\""),
            "{e}"
        );
        // rows without a record: only under the configuration beside them
        std::fs::remove_file(dir.join("rows.run.json")).unwrap();
        assert!(claim_results(&results, &id, "cfg")
            .unwrap_err()
            .to_string()
            .contains("without a run record"));
        std::fs::write(dir.join("config.toml"), "cfg").unwrap();
        claim_results(&results, &id, "other cfg").unwrap_err();
        claim_results(&results, &id, "cfg").unwrap();
        assert!(dir.join("rows.run.json").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count_and_runs_resume() {
        let jobs: Vec<u64> = (0..40).collect();
        let f = |j: u64| -> Result<u64> { Ok(j * j + 1) };
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| run_jobs("t", &jobs, None, f))
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap()
            .install(|| run_jobs("t", &jobs, None, f))
            .unwrap();
        assert_eq!(one, two);
        let dir = std::env::temp_dir().join(format!("checkvla-batch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.jsonl");
        let _ = std::fs::remove_file(&path);
        // first run: only half of the jobs
        run_jobs("t", &jobs[..20], Some(&path), f).unwrap();
        // simulate an interrupted write
        let mut file = OpenOptions::new().append(true).open(&path).unwrap();
        write!(file, "{{\"job\": 33, \"res").unwrap();
        drop(file);
        let ran = std::sync::atomic::AtomicUsize::new(0);
        let all = run_jobs("t", &jobs, Some(&path), |j| {
            ran.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            f(j)
        })
        .unwrap();
        assert_eq!(
            ran.load(std::sync::atomic::Ordering::SeqCst),
            20,
            "only the missing jobs run"
        );
        assert_eq!(all, one);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
