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
    /// The resolved configuration the assets were trained under (written by `train`).
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }
}

/// The `[env]` keys on which this run differs from the configuration the assets were trained
/// under (their `config.toml`), as `env.key: assets A, this run B` lines; empty when the
/// assets record no configuration. What the environment observes (probes, scans, prompts)
/// then differs from what the policy and monitor were trained on.
pub fn env_differences(
    paths: &AssetPaths,
    env: &crate::kitchen::env::EnvConfig,
) -> Result<Vec<String>> {
    let p = paths.config();
    if !p.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
    let Some(recorded) = table.get("env") else {
        return Ok(Vec::new());
    };
    let trained = crate::kitchen::env::EnvConfig::from_recorded(serde_json::to_value(recorded)?)
        .with_context(|| format!("the [env] section of {}", p.display()))?;
    env.differences(&trained, "assets")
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
/// version of the task predicates (which episodes are nominal successes), the settings hash.
pub fn provenance(
    policy_hash: &str,
    monitor: &MonitorModels,
    settings_hash: &str,
) -> BTreeMap<String, String> {
    let mut p: BTreeMap<String, String> = monitor.provenance().into_iter().collect();
    p.insert("policy".into(), policy_hash.to_string());
    p.insert(
        "predicates".into(),
        crate::kitchen::tasks::PREDICATES_VERSION.to_string(),
    );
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
                "calibration {} records no {k}: it was made for other checkpoints or by an older checkvla; run `checkvla calibrate`",
                p.display()
            ),
        }
    }
    Ok(cal)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kitchen::env::EnvConfig;

    #[test]
    fn env_differences_name_the_keys_the_run_changes_from_the_assets_configuration() {
        let dir = std::env::temp_dir().join(format!("checkvla-assets-env-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let paths = AssetPaths::new(&dir);
        // no configuration recorded: nothing to compare
        assert!(env_differences(&paths, &EnvConfig::default())
            .unwrap()
            .is_empty());
        let trained = crate::settings::Settings {
            env: EnvConfig {
                articulation_panel_probes: true,
                ..EnvConfig::default()
            },
            ..Default::default()
        };
        std::fs::write(paths.config(), crate::config::to_toml(&trained).unwrap()).unwrap();
        let off = EnvConfig {
            articulation_panel_probes: false,
            ..EnvConfig::default()
        };
        let d = env_differences(&paths, &off).unwrap();
        assert_eq!(
            d,
            vec!["env.articulation_panel_probes: assets true, this run false".to_string()]
        );
        assert!(env_differences(&paths, &trained.env).unwrap().is_empty());
        let other = EnvConfig {
            init_jitter_m: 0.05,
            ..trained.env.clone()
        };
        let d = env_differences(&paths, &other).unwrap();
        assert_eq!(d.len(), 1, "{d:?}");
        assert!(d[0].starts_with("env.init_jitter_m: assets 0.02"), "{d:?}");
        // a configuration written before the probes existed ran without them
        let old = crate::config::to_toml(&crate::settings::Settings::default())
            .unwrap()
            .replace("articulation_panel_probes = true\n", "");
        std::fs::write(paths.config(), old).unwrap();
        assert!(env_differences(&paths, &off).unwrap().is_empty());
        assert_eq!(
            env_differences(&paths, &EnvConfig::default())
                .unwrap()
                .len(),
            1
        );
        // a configuration that is not TOML is an error naming the file
        std::fs::write(paths.config(), "[env\n").unwrap();
        let e = env_differences(&paths, &EnvConfig::default()).unwrap_err();
        assert!(format!("{e:#}").contains("config.toml"), "{e:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
