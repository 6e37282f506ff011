//! The trained artefacts a run needs and where they live: the policy checkpoint, the monitor
//! bundle and the calibration file, under one folder (default `assets/`, shipped with the
//! repository). Loading checks that the calibration was made for exactly these checkpoints.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use checkvla_policy::PolicyCheckpoint;
use checkvla_verifier::conformal::Calibration;
use checkvla_verifier::monitor::MonitorModels;

/// Paths inside an assets folder.
#[derive(Clone, Debug)]
pub struct AssetPaths {
    pub root: PathBuf,
}

impl AssetPaths {
    pub fn new(root: &Path) -> AssetPaths {
        AssetPaths {
            root: root.to_path_buf(),
        }
    }
    /// The folder shipped with the repository (`assets/` beside Cargo.toml), unless
    /// `CHECKVLA_ASSETS` points elsewhere.
    pub fn shipped() -> AssetPaths {
        let root = std::env::var_os("CHECKVLA_ASSETS")
            .map(PathBuf::from)
            .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("assets"));
        AssetPaths { root }
    }
    /// The folder a command names with `--assets`, else the shipped one.
    pub fn or_shipped(dir: Option<PathBuf>) -> AssetPaths {
        dir.map(|p| AssetPaths::new(&p))
            .unwrap_or_else(AssetPaths::shipped)
    }
    pub fn policy(&self) -> PathBuf {
        self.root.join("checkpoints/policy.safetensors")
    }
    pub fn monitor(&self) -> PathBuf {
        self.root.join("checkpoints/monitor")
    }
    pub fn calibration(&self) -> PathBuf {
        self.root.join("calibration.json")
    }
    pub fn manifest(&self) -> PathBuf {
        self.root.join("MANIFEST.json")
    }
}

fn file_hash(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(checkvla_nn::content_hash(&bytes))
}

/// The policy checkpoint and its content hash.
pub fn load_policy(paths: &AssetPaths) -> Result<(PolicyCheckpoint, String)> {
    let p = paths.policy();
    if !p.exists() {
        anyhow::bail!(
            "no policy checkpoint at {}: train one with `checkvla train --preset smoke` (or full), or point --assets at a folder that has one",
            p.display()
        );
    }
    let ckpt = PolicyCheckpoint::load(&p)
        .with_context(|| format!("loading policy checkpoint {}", p.display()))?;
    Ok((ckpt, file_hash(&p)?))
}

pub fn load_monitor(paths: &AssetPaths) -> Result<Arc<MonitorModels>> {
    let dir = paths.monitor();
    if !dir.join("monitor.json").exists() {
        anyhow::bail!(
            "no monitor bundle at {}: train the verifier with `checkvla train`",
            dir.display()
        );
    }
    Ok(Arc::new(super::verifier_pipeline::load_bundle(&dir)?))
}

/// What a calibration must match: the policy hash, every monitor model's version, the
/// settings hash.
pub fn provenance(
    policy_hash: &str,
    monitor: &MonitorModels,
    settings_hash: &str,
) -> BTreeMap<String, String> {
    let mut p: BTreeMap<String, String> = monitor.provenance().into_iter().collect();
    p.insert("policy".into(), policy_hash.to_string());
    p.insert("settings".into(), settings_hash.to_string());
    p
}

/// Load the calibration and refuse it unless it was made for these checkpoints.
pub fn load_calibration(
    paths: &AssetPaths,
    expected: &BTreeMap<String, String>,
) -> Result<Calibration> {
    let p = paths.calibration();
    if !p.exists() {
        anyhow::bail!(
            "no calibration at {}: run `checkvla calibrate`",
            p.display()
        );
    }
    let cal = Calibration::load(&p).with_context(|| format!("loading {}", p.display()))?;
    for (k, v) in expected {
        if k == "settings" {
            continue; // the settings hash is informative; the checkpoints must match exactly
        }
        match cal.provenance.get(k) {
            Some(got) if got == v => {}
            Some(got) => anyhow::bail!(
                "calibration {} was made for {k} {got}, the loaded {k} is {v}: run `checkvla calibrate` for these checkpoints",
                p.display()
            ),
            None => anyhow::bail!(
                "calibration {} records no {k}: it was made for other checkpoints; run `checkvla calibrate`",
                p.display()
            ),
        }
    }
    Ok(cal)
}
