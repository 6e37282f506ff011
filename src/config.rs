//! Configuration files and `--set key=value` overrides, resolved into typed structs whose
//! `#[serde(deny_unknown_fields)]` turns a misspelt key into an error that lists valid keys.
//! The resolved configuration is written into every run's output so a run can be reproduced.

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::Serialize;

/// Parse one `key.path=value` override; the value is read as TOML (numbers, booleans,
/// arrays, quoted strings) and falls back to a bare string.
pub fn parse_set(s: &str) -> Result<(Vec<String>, toml::Value)> {
    let (key, value) = s
        .split_once('=')
        .ok_or_else(|| anyhow!("--set expects key=value (e.g. control.d_lat=5), got `{s}`"))?;
    let key = key.trim();
    if key.is_empty() || key.split('.').any(|p| p.is_empty()) {
        bail!("--set key `{key}` is malformed: use dotted names such as control.d_lat");
    }
    let value = value.trim();
    let parsed = format!("v = {value}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    Ok((key.split('.').map(str::to_string).collect(), parsed))
}

/// Apply an override to a TOML tree, creating intermediate tables.
pub fn apply_set(root: &mut toml::Value, path: &[String], value: toml::Value) -> Result<()> {
    let mut cur = root;
    for (i, part) in path.iter().enumerate() {
        let table = cur.as_table_mut().ok_or_else(|| {
            anyhow!(
                "--set {}: `{}` is not a table",
                path.join("."),
                path[..i].join(".")
            )
        })?;
        if i + 1 == path.len() {
            table.insert(part.clone(), value);
            return Ok(());
        }
        cur = table
            .entry(part.clone())
            .or_insert_with(|| toml::Value::Table(Default::default()));
    }
    unreachable!("path is non-empty")
}

/// Resolve a configuration: defaults, then the TOML file (if any), then the overrides.
/// Only keys present in the file or overrides change; everything else keeps its default.
pub fn resolve<T: DeserializeOwned + Serialize + Default>(
    file: Option<&Path>,
    sets: &[String],
) -> Result<T> {
    let mut tree =
        toml::Value::try_from(T::default()).context("serialising the default configuration")?;
    if let Some(path) = file {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        let user: toml::Table = text
            .parse()
            .map_err(|e| anyhow!("config {} is not valid TOML: {e}", path.display()))?;
        merge(&mut tree, toml::Value::Table(user));
    }
    for s in sets {
        let (path, value) = parse_set(s)?;
        apply_set(&mut tree, &path, value)?;
    }
    let source = file.map_or("defaults and --set".to_string(), |p| {
        p.display().to_string()
    });
    T::deserialize(tree).map_err(|e| anyhow!("invalid configuration ({source}): {e}"))
}

/// Deep-merge `over` into `base` (tables merge key by key; anything else replaces).
pub fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// The resolved configuration as TOML text, for writing beside a run's results.
pub fn to_toml<T: Serialize>(cfg: &T) -> Result<String> {
    toml::to_string_pretty(cfg).context("serialising the configuration")
}

/// One line `{prefix}key: {label} A, this run B` for each top-level key on which two
/// serialised configurations differ (`missing` for a key one of them leaves out).
pub fn key_differences(
    recorded: &serde_json::Value,
    now: &serde_json::Value,
    prefix: &str,
    label: &str,
    missing: &str,
) -> Vec<String> {
    let empty = serde_json::Map::new();
    let (a, b) = (
        recorded.as_object().unwrap_or(&empty),
        now.as_object().unwrap_or(&empty),
    );
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let show = |v: Option<&serde_json::Value>| v.map_or(missing.to_string(), |v| v.to_string());
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            format!(
                "{prefix}{k}: {label} {}, this run {}",
                show(a.get(k)),
                show(b.get(k))
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, Serialize, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct Inner {
        d_lat: u32,
        beta: f64,
    }
    #[derive(Debug, Default, Serialize, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct Outer {
        control: Inner,
        name: String,
    }

    #[test]
    fn overrides_change_only_the_named_keys() {
        let c: Outer = resolve(None, &["control.d_lat=5".into(), "name=kitchen".into()]).unwrap();
        assert_eq!(
            c,
            Outer {
                control: Inner {
                    d_lat: 5,
                    beta: 0.0
                },
                name: "kitchen".into()
            }
        );
    }

    #[test]
    fn an_unknown_key_is_an_error_that_lists_the_valid_ones() {
        let e = resolve::<Outer>(None, &["control.d_lta=5".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("d_lta") && e.contains("d_lat") && e.contains("beta"),
            "{e}"
        );
    }

    #[test]
    fn malformed_toml_and_malformed_overrides_are_clear_errors() {
        let dir = std::env::temp_dir().join(format!("checkvla-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.toml");
        std::fs::write(&p, "[control\nd_lat = ").unwrap();
        let e = resolve::<Outer>(Some(&p), &[]).unwrap_err().to_string();
        assert!(
            e.contains("not valid TOML") && e.contains("bad.toml"),
            "{e}"
        );
        assert!(resolve::<Outer>(None, &["nokey".into()])
            .unwrap_err()
            .to_string()
            .contains("key=value"));
        let e = resolve::<Outer>(None, &["control.d_lat=abc".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("invalid"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
