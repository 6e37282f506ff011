//! Recorded trajectories on disk: the demonstrations `collect` writes and the rollouts the
//! verifier trains on. Format: a folder with `manifest.json` (what was collected, by which
//! command and config) and one `<task>.jsonl.zst` per task — zstd-compressed JSON lines, one
//! `checkvla_obs::Trajectory` per line — appended as episodes finish, so long runs lose nothing.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use checkvla_obs::Trajectory;
use serde::{Deserialize, Serialize};

pub const DATASET_VERSION: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub version: u32,
    /// the command line that made the dataset
    pub command: String,
    /// what the dataset holds, e.g. "expert demonstrations (DART noise 0.1)"
    pub kind: String,
    /// tasks and how many trajectories of each
    pub counts: BTreeMap<String, usize>,
    pub kitchen_seeds: Vec<u64>,
    pub settings_hash: String,
    /// the `[env]` the trajectories were recorded under (what the observations hold); absent
    /// in datasets written before it was recorded
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env: Option<serde_json::Value>,
    /// for rollouts: the hash of the policy checkpoint that was rolled out
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    /// for expert demonstrations: the recipe that decides which trajectories come out (the
    /// `[collect]` settings but the quota, and the seed; `experiments::collect::recipe`), so a
    /// collection under another one is not appended to the folder; absent in datasets written
    /// before it was recorded
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collect: Option<serde_json::Value>,
}

/// `kind` of the manifest [`claim_for_append`] writes into a new folder before its first
/// trajectory; the run that finishes the collection replaces it with its own.
pub const PROVISIONAL_KIND: &str = "collection in progress";

impl Manifest {
    /// The manifest a collection writes before its first trajectory: only the `[env]` and
    /// the collection's recipe.
    pub fn provisional(
        env: &crate::kitchen::env::EnvConfig,
        collect: Option<serde_json::Value>,
    ) -> Result<Self> {
        Ok(Self {
            version: DATASET_VERSION,
            command: String::new(),
            kind: PROVISIONAL_KIND.to_string(),
            counts: BTreeMap::new(),
            kitchen_seeds: Vec::new(),
            settings_hash: String::new(),
            env: Some(serde_json::to_value(env)?),
            policy: None,
            collect,
        })
    }

    pub fn is_provisional(&self) -> bool {
        self.kind == PROVISIONAL_KIND
    }

    /// The `[env]` keys on which `env` differs from the one the dataset was recorded under,
    /// or a note that the dataset does not say (written before manifests kept it, and so most
    /// likely collected without the articulation panel probes).
    pub fn env_differences(&self, env: &crate::kitchen::env::EnvConfig) -> Result<Vec<String>> {
        match &self.env {
            Some(v) => {
                let recorded = crate::kitchen::env::EnvConfig::from_recorded(v.clone())
                    .context("the manifest's env record")?;
                env.differences(&recorded, "dataset")
            }
            None => Ok(vec![
                "the manifest records no [env] (it was written before manifests kept one), so it was most likely collected without the articulation panel probes, which are on by default now; re-collect, or train and run with --set env.articulation_panel_probes=false".to_string(),
            ]),
        }
    }
}

fn task_file(dir: &Path, task: &str) -> PathBuf {
    dir.join(format!("{task}.jsonl.zst"))
}

/// Append trajectories of one task (each call writes one complete zstd frame, so a file is
/// readable after every call, even if a later run is interrupted).
pub fn append(dir: &Path, task: &str, trajectories: &[Trajectory]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = task_file(dir, task);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    let mut enc = zstd::Encoder::new(file, 3)?;
    for t in trajectories {
        serde_json::to_writer(&mut enc, t)?;
        enc.write_all(b"\n")?;
    }
    enc.finish()?.sync_all()?;
    Ok(())
}

/// Read every trajectory of `task` (empty when the file does not exist).
pub fn read_task(dir: &Path, task: &str) -> Result<Vec<Trajectory>> {
    let path = task_file(dir, task);
    if !path.exists() {
        return Ok(Vec::new());
    }
    let file = File::open(&path).with_context(|| format!("opening {}", path.display()))?;
    let dec = zstd::Decoder::new(file)?;
    let mut out = Vec::new();
    for (i, line) in BufReader::new(dec).lines().enumerate() {
        let line = match line {
            Ok(l) => l,
            // a frame cut short by an interruption: keep what was complete
            Err(_) => break,
        };
        if line.trim().is_empty() {
            continue;
        }
        let t: Trajectory = serde_json::from_str(&line)
            .with_context(|| format!("{} line {}: not a trajectory", path.display(), i + 1))?;
        out.push(t);
    }
    Ok(out)
}

/// Read every task file of a dataset folder.
pub fn read_all(dir: &Path) -> Result<Vec<Trajectory>> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .with_context(|| {
            format!(
                "reading dataset folder {} (run `checkvla collect` first)",
                dir.display()
            )
        })?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.file_name()
                .to_str()
                .and_then(|n| n.strip_suffix(".jsonl.zst"))
                .map(str::to_string)
        })
        .collect();
    names.sort();
    let mut out = Vec::new();
    for n in names {
        out.extend(read_task(dir, &n)?);
    }
    Ok(out)
}

pub fn write_manifest(dir: &Path, m: &Manifest) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join("manifest.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(m)?)?;
    std::fs::rename(&tmp, dir.join("manifest.json"))?;
    Ok(())
}

/// Print a warning for each `[env]` key on which `env` differs from the one the dataset in
/// `dir` was recorded under, or one that says nothing records it (trajectories without a
/// manifest).
pub fn warn_env_differences(dir: &Path, env: &crate::kitchen::env::EnvConfig) -> Result<()> {
    if !dir.join("manifest.json").exists() {
        if holds_trajectories(dir) {
            eprintln!(
                "warning: {} has no manifest.json, so nothing says which [env] its observations were recorded under",
                dir.display()
            );
        }
        return Ok(());
    }
    for d in read_manifest(dir)?.env_differences(env)? {
        eprintln!(
            "warning: {} was recorded under another environment: {d}",
            dir.display()
        );
    }
    Ok(())
}

/// Whether `dir` holds any task file (`<task>.jsonl.zst`).
pub fn holds_trajectories(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|rd| {
        rd.filter_map(|e| e.ok()).any(|e| {
            e.file_name()
                .to_str()
                .is_some_and(|n| n.ends_with(".jsonl.zst"))
        })
    })
}

/// Make `dir` ready for trajectories recorded under `env` (and, for expert demonstrations, made
/// by the recipe `collect`). A folder with a manifest must record the same `[env]`, or the
/// folder would mix observations of two kinds, and the same recipe where both say one, or it
/// would mix two kinds of demonstrations. A folder with trajectories but no manifest is
/// refused, since nothing says what its observations hold. A new or empty folder gets a
/// provisional manifest with `env` and `collect`, so a collection interrupted before it writes
/// its own still says what it recorded.
pub fn claim_for_append(
    dir: &Path,
    env: &crate::kitchen::env::EnvConfig,
    collect: Option<&serde_json::Value>,
) -> Result<()> {
    if !dir.join("manifest.json").exists() {
        if holds_trajectories(dir) {
            anyhow::bail!(
                "{} holds trajectories but no manifest.json, so nothing says which [env] they were recorded under: collect into a new folder (or write the manifest, with its \"env\" record, by hand; README \"Demonstrations\")",
                dir.display()
            );
        }
        return write_manifest(dir, &Manifest::provisional(env, collect.cloned())?);
    }
    let m = read_manifest(dir)?;
    let d = m.env_differences(env)?;
    if !d.is_empty() {
        anyhow::bail!(
            "{} was recorded under another environment ({}): collect into a new folder, or pass the dataset's values with --set",
            dir.display(),
            d.join("; ")
        );
    }
    if m.collect.is_none() && collect.is_some() && holds_trajectories(dir) {
        eprintln!(
            "warning: {} records no collection recipe (written before recipes were recorded), so nothing checks that its demonstrations were collected with this run's settings; new ones are added as if they were",
            dir.display()
        );
    }
    if let (Some(recorded), Some(now)) = (&m.collect, collect) {
        let d = crate::config::key_differences(recorded, now, "", "dataset", "default");
        if !d.is_empty() {
            anyhow::bail!(
                "{} holds demonstrations of another recipe ({}): collect into a new folder, or pass the dataset's values",
                dir.display(),
                d.join("; ")
            );
        }
    }
    Ok(())
}

pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let p = dir.join("manifest.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let m: Manifest = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a dataset manifest", p.display()))?;
    if m.version != DATASET_VERSION {
        anyhow::bail!(
            "{} has dataset version {}, this checkvla reads {DATASET_VERSION}: recollect",
            p.display(),
            m.version
        );
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use checkvla_obs::{Observation, Proprio};

    fn traj(seed: u64) -> Trajectory {
        let obs = Observation {
            tick: 0,
            proprio: Proprio {
                arm_q: vec![0.1; 5],
                ..Default::default()
            },
            entities: vec![],
            instruction: "open the drawer".into(),
            subtask: String::new(),
            head_depth: None,
            wrist_depth: None,
            range_scan: None,
        };
        Trajectory::successful(
            "open-drawer",
            3,
            seed,
            vec![obs; 3],
            vec![vec![0.25; 10]; 3],
        )
    }

    #[test]
    fn appended_trajectories_read_back_exactly_across_frames() {
        let dir = std::env::temp_dir().join(format!("checkvla-ds-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        append(&dir, "open-drawer", &[traj(1), traj(2)]).unwrap();
        append(&dir, "open-drawer", &[traj(3)]).unwrap();
        let back = read_task(&dir, "open-drawer").unwrap();
        assert_eq!(back, vec![traj(1), traj(2), traj(3)]);
        assert_eq!(read_all(&dir).unwrap().len(), 3);
        assert!(read_task(&dir, "missing").unwrap().is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_dataset_recorded_under_another_environment_is_named_and_not_appended_to() {
        use crate::kitchen::env::EnvConfig;
        let dir = std::env::temp_dir().join(format!("checkvla-ds-env-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let env = EnvConfig::default();
        // a new folder is claimed: a provisional manifest records the [env] before any
        // trajectory is written
        claim_for_append(&dir, &env, None).unwrap();
        let provisional = read_manifest(&dir).unwrap();
        assert!(provisional.is_provisional() && provisional.counts.is_empty());
        assert_eq!(provisional.env, Some(serde_json::to_value(&env).unwrap()));
        claim_for_append(&dir, &env, None).unwrap();
        let manifest = |env: Option<serde_json::Value>| Manifest {
            version: DATASET_VERSION,
            command: "test".into(),
            kind: "test".into(),
            counts: BTreeMap::new(),
            kitchen_seeds: Vec::new(),
            settings_hash: String::new(),
            env,
            policy: None,
            collect: None,
        };
        let off = EnvConfig {
            articulation_panel_probes: false,
            ..EnvConfig::default()
        };
        write_manifest(&dir, &manifest(Some(serde_json::to_value(&off).unwrap()))).unwrap();
        assert_eq!(
            read_manifest(&dir).unwrap().env,
            manifest(Some(serde_json::to_value(&off).unwrap())).env
        );
        claim_for_append(&dir, &off, None).unwrap();
        let e = claim_for_append(&dir, &env, None).unwrap_err().to_string();
        assert!(
            e.contains("env.articulation_panel_probes: dataset false, this run true")
                && e.contains("--set"),
            "{e}"
        );
        // a manifest from before the record: its observations had no panel probes
        write_manifest(&dir, &manifest(None)).unwrap();
        let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
        assert!(!text.contains("\"env\""), "{text}");
        let e = claim_for_append(&dir, &env, None).unwrap_err().to_string();
        assert!(e.contains("records no [env]"), "{e}");
        // trajectories without any manifest: nothing says what they hold
        std::fs::remove_file(dir.join("manifest.json")).unwrap();
        claim_for_append(&dir, &env, None).unwrap();
        std::fs::remove_file(dir.join("manifest.json")).unwrap();
        append(&dir, "open-drawer", &[traj(1)]).unwrap();
        assert!(holds_trajectories(&dir));
        let e = claim_for_append(&dir, &env, None).unwrap_err().to_string();
        assert!(
            e.contains("no manifest.json") && e.contains("new folder"),
            "{e}"
        );
        assert!(!dir.join("manifest.json").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
