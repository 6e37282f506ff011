//! Errors from the MuJoCo layer and the installation of MuJoCo's error/warning handlers.
//! Handlers are installed once per process; fatal errors longjmp back to the guarded shim call.

use std::ffi::CStr;
use std::sync::Once;

use super::ffi;

#[derive(Debug, thiserror::Error)]
pub enum MjError {
    /// The MJCF did not parse or compile; `message` is MuJoCo's own text.
    #[error("MuJoCo could not load model `{model}`: {message}")]
    Load { model: String, message: String },
    /// A name that the model does not define.
    #[error("model `{model}` has no {kind} named `{name}`{}", suggest(.suggestions))]
    UnknownName {
        model: String,
        kind: &'static str,
        name: String,
        suggestions: Vec<String>,
    },
    /// MuJoCo raised a fatal error (mju_error) inside a call.
    #[error("MuJoCo fatal error in {call} on model `{model}`: {message}")]
    Fatal {
        model: String,
        call: &'static str,
        message: String,
    },
    /// The data was left inconsistent by an earlier fatal error; reset it first.
    #[error("data of model `{model}` is poisoned by an earlier fatal error; call reset() first")]
    Poisoned { model: String },
    /// A snapshot taken from a different model.
    #[error("snapshot does not fit model `{model}`: {what}")]
    SnapshotMismatch { model: String, what: String },
    #[error("{0}")]
    Invalid(String),
}

fn suggest(s: &[String]) -> String {
    if s.is_empty() {
        String::new()
    } else {
        format!(
            "; did you mean {}?",
            s.iter()
                .map(|x| format!("`{x}`"))
                .collect::<Vec<_>>()
                .join(", ")
        )
    }
}

static INSTALL: Once = Once::new();

/// Install the shim's error and warning handlers (idempotent).
pub(crate) fn install_handlers() {
    INSTALL.call_once(|| {
        // SAFETY: sets two global function pointers before any other MuJoCo call of ours.
        unsafe { ffi::cv_install_handlers() };
    });
}

pub(crate) fn last_error() -> String {
    // SAFETY: the shim returns a pointer to a NUL-terminated thread-local buffer.
    unsafe { CStr::from_ptr(ffi::cv_last_error()) }
        .to_string_lossy()
        .trim()
        .to_string()
}

/// Levenshtein distance, for "did you mean" suggestions.
pub(crate) fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, ca) in a.chars().enumerate() {
        cur[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != *cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

/// Up to three names closest to `name` (substring matches first, then by edit distance).
pub(crate) fn closest<'a>(name: &str, candidates: impl Iterator<Item = &'a str>) -> Vec<String> {
    let mut scored: Vec<(usize, &str)> = candidates
        .filter(|c| !c.is_empty())
        .map(|c| {
            let d = if c.contains(name) || name.contains(c) {
                0
            } else {
                edit_distance(name, c)
            };
            (d, c)
        })
        .collect();
    scored.sort();
    let limit = (name.len() / 2).max(3);
    scored
        .into_iter()
        .filter(|(d, _)| *d <= limit)
        .take(3)
        .map(|(_, c)| c.to_string())
        .collect()
}
