//! Small shared helpers of the neural parts: column views, fixed feature hashing of
//! text, the padded proprio vector, and checkpoint-metadata parsing. No learning here.

use std::collections::BTreeMap;

use checkvla_nn::Scalar;
use faer::prelude::ReborrowMut;
use faer::{MatMut, MatRef};

use crate::error::VerifierError;

/// Column `j` of a view with row stride 1.
#[inline]
pub(crate) fn col<T>(m: MatRef<'_, T>, j: usize) -> &[T] {
    m.col(j)
        .try_as_col_major()
        .expect("activation views have row stride 1")
        .as_slice()
}

/// Mutable column `j` of a view with row stride 1.
#[inline]
pub(crate) fn col_mut<'a, T>(m: &'a mut MatMut<'_, T>, j: usize) -> &'a mut [T] {
    m.rb_mut()
        .col_mut(j)
        .try_as_col_major_mut()
        .expect("activation views have row stride 1")
        .as_slice_mut()
}

/// Fixed (not learned) signed feature hashing of a text into `dim` slots: word unigrams and
/// character trigrams of `#word#`, FNV-1a hashed, one sign bit each, L2-normalised.
/// Category names like "drawer handle" and "apple" land on stable, mostly distinct codes.
pub fn hash_text(text: &str, dim: usize, out: &mut [f32]) {
    out[..dim].fill(0.0);
    if dim == 0 {
        return;
    }
    let mut add = |bytes: &[u8], weight: f32| {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for &b in bytes {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        let slot = (h % dim as u64) as usize;
        let sign = if (h >> 63) & 1 == 1 { -1.0 } else { 1.0 };
        out[slot] += sign * weight;
    };
    for word in text.split_whitespace() {
        let w = word.to_lowercase();
        add(w.as_bytes(), 1.0);
        let padded: Vec<u8> = std::iter::once(b'#')
            .chain(w.bytes())
            .chain(std::iter::once(b'#'))
            .collect();
        for tri in padded.windows(3) {
            add(tri, 0.5);
        }
    }
    let norm = out[..dim].iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 0.0 {
        out[..dim].iter_mut().for_each(|v| *v /= norm);
    }
}

/// `Proprio::to_vec` zero-padded or truncated to `dim`.
pub fn proprio_features(p: &checkvla_obs::Proprio, dim: usize, out: &mut Vec<f32>) {
    out.clear();
    out.extend(p.to_vec().into_iter().take(dim));
    out.resize(dim, 0.0);
}

/// Mean over columns: out (C) = mean_j x[:, j].
pub(crate) fn mean_cols<T: Scalar>(x: MatRef<'_, T>, out: &mut [T]) {
    out.fill(T::ZERO);
    let n = x.ncols();
    for j in 0..n {
        for (o, v) in out.iter_mut().zip(col(x, j)) {
            *o += *v;
        }
    }
    let inv = T::from_f64(1.0 / n.max(1) as f64);
    out.iter_mut().for_each(|o| *o *= inv);
}

/// Reads the `__metadata__` map of a safetensors file without loading tensors.
pub(crate) fn safetensors_metadata(
    bytes: &[u8],
) -> Result<BTreeMap<String, String>, VerifierError> {
    let err = |s: &str| VerifierError::CheckpointMetadata(s.to_string());
    if bytes.len() < 8 {
        return Err(err("file has no header"));
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    if n > bytes.len() - 8 {
        return Err(err("header length exceeds the file"));
    }
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + n]).map_err(|e| err(&e.to_string()))?;
    let meta = header
        .get("__metadata__")
        .and_then(|m| m.as_object())
        .ok_or_else(|| err("no __metadata__"))?;
    Ok(meta
        .iter()
        .filter_map(|(k, v)| v.as_str().map(|s| (k.clone(), s.to_string())))
        .collect())
}

/// The model config stored under `config` in a checkpoint's metadata, checked against `kind`.
/// Checkpoint bytes of a model: its parameters with `model` = `kind` and the serialised
/// config as metadata (what [`config_from_metadata`] reads back).
pub(crate) fn model_to_bytes<T: Scalar, C: serde::Serialize>(
    store: &checkvla_nn::ParamStore<T>,
    kind: &str,
    cfg: &C,
) -> Vec<u8> {
    let mut meta = BTreeMap::new();
    meta.insert("model".into(), kind.to_string());
    meta.insert(
        "config".into(),
        serde_json::to_string(cfg).expect("config serialises"),
    );
    checkvla_nn::to_safetensors_bytes(store, &meta)
}

/// Rebuild a model from [`model_to_bytes`] output: read its config, build it with `build`,
/// load the parameters into the store `store_of` points at; returns the model and the
/// checkpoint's content hash (its version).
pub(crate) fn model_from_bytes<T: Scalar, C: serde::de::DeserializeOwned, M>(
    bytes: &[u8],
    kind: &str,
    build: impl FnOnce(C) -> Result<M, VerifierError>,
    store_of: impl FnOnce(&mut M) -> &mut checkvla_nn::ParamStore<T>,
) -> Result<(M, String), VerifierError> {
    let cfg: C = config_from_metadata(bytes, kind)?;
    let mut m = build(cfg)?;
    let loaded = checkvla_nn::load_safetensors_bytes(store_of(&mut m), bytes)?;
    Ok((m, loaded.hash))
}

pub(crate) fn config_from_metadata<C: serde::de::DeserializeOwned>(
    bytes: &[u8],
    kind: &str,
) -> Result<C, VerifierError> {
    let meta = safetensors_metadata(bytes)?;
    match meta.get("model") {
        Some(m) if m == kind => {}
        other => {
            return Err(VerifierError::CheckpointMetadata(format!(
                "expected a `{kind}` checkpoint, found {other:?}"
            )))
        }
    }
    let cfg = meta
        .get("config")
        .ok_or_else(|| VerifierError::CheckpointMetadata("no `config` entry".into()))?;
    serde_json::from_str(cfg).map_err(|e| VerifierError::CheckpointMetadata(e.to_string()))
}

/// Largest f32 strictly below `x` (for finite x).
pub(crate) fn f32_below(x: f32) -> f32 {
    if !x.is_finite() {
        return x;
    }
    if x == 0.0 {
        return -f32::from_bits(1);
    }
    let b = x.to_bits();
    if x > 0.0 {
        f32::from_bits(b - 1)
    } else {
        f32::from_bits(b + 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_hashing_is_deterministic_normalised_and_separates_categories() {
        let mut a = vec![0.0; 16];
        let mut b = vec![0.0; 16];
        let mut c = vec![0.0; 16];
        hash_text("apple", 16, &mut a);
        hash_text("Apple", 16, &mut b);
        hash_text("drawer handle", 16, &mut c);
        assert_eq!(a, b);
        let n: f32 = a.iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-5);
        let dot: f32 = a.iter().zip(&c).map(|(x, y)| x * y).sum();
        assert!(dot.abs() < 0.9);
    }

    #[test]
    fn f32_below_is_the_previous_float() {
        for x in [1.0f32, -1.0, 0.5, 1e-30, 0.0] {
            let y = f32_below(x);
            assert!(y < x);
        }
        assert_eq!(f32_below(1.0), 1.0 - f32::EPSILON / 2.0);
    }
}
