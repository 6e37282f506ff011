//! safetensors save/load of a [`ParamStore`] (written by hand: 8-byte little-endian
//! header length, JSON header, raw little-endian data), plus a SHA-256 content
//! hash for provenance. Writes F32; reads F32 or F64. This is the crate's only IO.

use crate::{ParamStore, Scalar};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Value of the `format` metadata key written into every checkpoint.
pub const FORMAT: &str = "checkvla-nn/1";

/// Why a checkpoint could not be written or read into a store.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot access checkpoint `{path}`: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint is not valid safetensors: {0}")]
    Format(String),
    #[error("tensor `{name}` (shape {expected:?}) is missing from the checkpoint")]
    MissingTensor { name: String, expected: Vec<usize> },
    #[error("tensor `{name}` (shape {found:?}) in checkpoint is not part of the model")]
    UnexpectedTensor { name: String, found: Vec<usize> },
    #[error("tensor `{name}` has shape {found:?} in checkpoint, expected {expected:?}")]
    ShapeMismatch {
        name: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("tensor `{name}` has dtype {found} in checkpoint, expected F32 or F64")]
    UnsupportedDtype { name: String, found: String },
}

/// What a successful load read besides the tensors.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadedCheckpoint {
    /// `sha256:<hex>` of the file bytes.
    pub hash: String,
    /// The `__metadata__` map of the header.
    pub metadata: BTreeMap<String, String>,
}

/// `sha256:<hex>` of some bytes (the provenance id of a checkpoint file).
pub fn content_hash(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    let mut s = String::with_capacity(7 + 64);
    s.push_str("sha256:");
    for b in digest {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

/// Serialises every tensor as F32 (2-D tensors row-major, as their shape reads),
/// in registration order, with `metadata` plus `format` in `__metadata__`.
pub fn to_safetensors_bytes<T: Scalar>(
    store: &ParamStore<T>,
    metadata: &BTreeMap<String, String>,
) -> Vec<u8> {
    let mut meta = metadata.clone();
    meta.insert("format".to_string(), FORMAT.to_string());
    let mut header = String::from("{\"__metadata__\":");
    header.push_str(&serde_json::to_string(&meta).expect("metadata serialises"));
    let mut offset = 0usize;
    for info in store.infos() {
        let end = offset + 4 * info.len;
        header.push(',');
        header.push_str(&serde_json::to_string(&info.name).expect("name serialises"));
        header.push_str(&format!(
            ":{{\"dtype\":\"F32\",\"shape\":{},\"data_offsets\":[{offset},{end}]}}",
            serde_json::to_string(&info.shape).expect("shape serialises")
        ));
        offset = end;
    }
    header.push('}');
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + offset);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for info in store.infos() {
        let (r, c) = info.rows_cols();
        let data = &store.values()[info.offset..info.offset + info.len];
        for i in 0..r {
            for j in 0..c {
                let x = data[j * r + i].to_f64() as f32;
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
    }
    out
}

/// Writes the store to `path` as F32 safetensors; returns the content hash.
pub fn save_safetensors<T: Scalar>(
    store: &ParamStore<T>,
    path: impl AsRef<Path>,
    metadata: &BTreeMap<String, String>,
) -> Result<String, CheckpointError> {
    let path = path.as_ref();
    let bytes = to_safetensors_bytes(store, metadata);
    std::fs::write(path, &bytes).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(content_hash(&bytes))
}

/// Reads `path` into `store` (see [`load_safetensors_bytes`]).
pub fn load_safetensors<T: Scalar>(
    store: &mut ParamStore<T>,
    path: impl AsRef<Path>,
) -> Result<LoadedCheckpoint, CheckpointError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    load_safetensors_bytes(store, &bytes)
}

struct Entry {
    dtype: String,
    shape: Vec<usize>,
    begin: usize,
    end: usize,
}

/// Copies the tensors of a safetensors file into `store`, converting F32/F64 to `T`.
///
/// Every tensor of the store must be present with the same shape and no other
/// tensor may be present; on any error the store is left unchanged.
pub fn load_safetensors_bytes<T: Scalar>(
    store: &mut ParamStore<T>,
    bytes: &[u8],
) -> Result<LoadedCheckpoint, CheckpointError> {
    let fmt = |s: String| CheckpointError::Format(s);
    if bytes.len() < 8 {
        return Err(fmt(format!("file of {} bytes has no header", bytes.len())));
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    if n > bytes.len() - 8 {
        return Err(fmt(format!(
            "header length {n} exceeds the file ({} bytes)",
            bytes.len()
        )));
    }
    let header: serde_json::Map<String, Value> = serde_json::from_slice(&bytes[8..8 + n])
        .map_err(|e| fmt(format!("header is not a JSON object: {e}")))?;
    let data = &bytes[8 + n..];
    let mut metadata = BTreeMap::new();
    let mut entries: BTreeMap<String, Entry> = BTreeMap::new();
    for (name, v) in &header {
        if name == "__metadata__" {
            let obj = v
                .as_object()
                .ok_or_else(|| fmt("__metadata__ is not an object".into()))?;
            for (k, v) in obj {
                let s = v
                    .as_str()
                    .ok_or_else(|| fmt(format!("metadata `{k}` is not a string")))?;
                metadata.insert(k.clone(), s.to_string());
            }
            continue;
        }
        entries.insert(name.clone(), parse_entry(name, v, data.len())?);
    }
    // Check everything before touching the store.
    for info in store.infos() {
        let Some(e) = entries.get(&info.name) else {
            return Err(CheckpointError::MissingTensor {
                name: info.name.clone(),
                expected: info.shape.clone(),
            });
        };
        if e.shape != info.shape {
            return Err(CheckpointError::ShapeMismatch {
                name: info.name.clone(),
                found: e.shape.clone(),
                expected: info.shape.clone(),
            });
        }
        if e.dtype != "F32" && e.dtype != "F64" {
            return Err(CheckpointError::UnsupportedDtype {
                name: info.name.clone(),
                found: e.dtype.clone(),
            });
        }
    }
    for (name, e) in &entries {
        if store.id(name).is_none() {
            return Err(CheckpointError::UnexpectedTensor {
                name: name.clone(),
                found: e.shape.clone(),
            });
        }
    }
    let (infos, value, _) = store.parts_mut();
    for info in infos {
        let e = &entries[&info.name];
        let raw = &data[e.begin..e.end];
        let (r, c) = info.rows_cols();
        let dst = &mut value[info.offset..info.offset + info.len];
        let read = |k: usize| -> T {
            match e.dtype.as_str() {
                "F32" => T::from_f64(
                    f32::from_le_bytes(raw[4 * k..4 * k + 4].try_into().unwrap()) as f64,
                ),
                _ => T::from_f64(f64::from_le_bytes(
                    raw[8 * k..8 * k + 8].try_into().unwrap(),
                )),
            }
        };
        for i in 0..r {
            for j in 0..c {
                dst[j * r + i] = read(i * c + j);
            }
        }
    }
    Ok(LoadedCheckpoint {
        hash: content_hash(bytes),
        metadata,
    })
}

fn parse_entry(name: &str, v: &Value, data_len: usize) -> Result<Entry, CheckpointError> {
    let bad = |what: &str| CheckpointError::Format(format!("tensor `{name}`: {what}"));
    let obj = v.as_object().ok_or_else(|| bad("entry is not an object"))?;
    let dtype = obj
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or_else(|| bad("missing dtype"))?
        .to_string();
    let shape: Vec<usize> = obj
        .get("shape")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("missing shape"))?
        .iter()
        .map(|d| d.as_u64().map(|d| d as usize))
        .collect::<Option<_>>()
        .ok_or_else(|| bad("shape is not a list of sizes"))?;
    let offs = obj
        .get("data_offsets")
        .and_then(Value::as_array)
        .filter(|a| a.len() == 2)
        .ok_or_else(|| bad("missing data_offsets"))?;
    let begin = offs[0].as_u64().ok_or_else(|| bad("bad data_offsets"))? as usize;
    let end = offs[1].as_u64().ok_or_else(|| bad("bad data_offsets"))? as usize;
    if begin > end || end > data_len {
        return Err(bad(&format!(
            "data_offsets [{begin}, {end}] outside the {data_len} data bytes"
        )));
    }
    let size = match dtype.as_str() {
        "F64" | "I64" | "U64" => 8,
        "F32" | "I32" | "U32" => 4,
        "F16" | "BF16" | "I16" | "U16" => 2,
        _ => 1,
    };
    let numel: usize = shape.iter().product();
    if end - begin != numel * size {
        return Err(bad(&format!(
            "{} data bytes for shape {shape:?} of {dtype}",
            end - begin
        )));
    }
    Ok(Entry {
        dtype,
        shape,
        begin,
        end,
    })
}
