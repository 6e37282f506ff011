//! Reading an episode log back (with the mcap crate) for `checkvla replay`.

use super::records::{ActionRecord, EventKind, EventRecord, MonitorRecord, TICK_NS};
use super::writer::EPISODE_METADATA;
use super::{topics, LogError, Result};
use mcap::records::Record;
use mcap::McapError;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What `checkvla replay` needs from a log.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeReplay {
    /// The `episode` metadata record (task, seed, mode, extras).
    pub meta: BTreeMap<String, String>,
    /// `/events` in tick order (file order within a tick).
    pub events: Vec<EventRecord>,
    /// Episode length: one past the last tick seen on `/monitor`, `/actions` or `/events`.
    pub ticks: u64,
    /// Message count per topic.
    pub messages: BTreeMap<String, u64>,
}

fn classify(path: &Path, e: McapError) -> LogError {
    let path = path.to_path_buf();
    match e {
        McapError::BadMagic => LogError::NotMcap {
            path,
            detail: "bad magic bytes".into(),
        },
        McapError::UnexpectedEof | McapError::UnexpectedEoc | McapError::BadFooter => {
            LogError::Truncated {
                path,
                detail: e.to_string(),
            }
        }
        McapError::BadChunkCrc { .. }
        | McapError::BadDataCrc { .. }
        | McapError::BadSummaryCrc { .. }
        | McapError::BadIndex
        | McapError::BadChunkLength { .. }
        | McapError::BadSchemaLength { .. }
        | McapError::Parse(_)
        | McapError::DecompressionError(_)
        | McapError::UnknownChannel(..)
        | McapError::UnknownSchema(..)
        | McapError::RecordTooLarge { .. }
        | McapError::ChunkTooLarge(_)
        | McapError::BytesAfterEndMagic => LogError::Corrupt {
            path,
            detail: e.to_string(),
        },
        source => LogError::Mcap { path, source },
    }
}

fn parse<T: serde::de::DeserializeOwned>(
    path: &Path,
    topic: &str,
    sequence: u32,
    data: &[u8],
) -> Result<T> {
    serde_json::from_slice(data).map_err(|e| LogError::BadMessage {
        path: path.to_path_buf(),
        topic: topic.to_string(),
        sequence,
        detail: e.to_string(),
    })
}

/// Read a checkvla episode log: metadata, events, length.
pub fn read_episode(path: impl AsRef<Path>) -> Result<EpisodeReplay> {
    let path = path.as_ref();
    let buf = std::fs::read(path).map_err(|source| LogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_episode_bytes(path, &buf)
}

/// [`read_episode`] on bytes already in memory; `path` only names the file in errors.
pub fn read_episode_bytes(path: &Path, buf: &[u8]) -> Result<EpisodeReplay> {
    let magic = mcap::MAGIC;
    if buf.len() < magic.len() || &buf[..magic.len()] != magic {
        return Err(LogError::NotMcap {
            path: path.to_path_buf(),
            detail: if buf.is_empty() {
                "empty file".into()
            } else {
                "does not start with the MCAP magic bytes".into()
            },
        });
    }
    if buf.len() < 2 * magic.len() || &buf[buf.len() - magic.len()..] != magic {
        return Err(LogError::Truncated {
            path: path.to_path_buf(),
            detail: "no end magic".into(),
        });
    }

    // Top-level records: metadata, channels of the summary.
    let mut meta = None;
    let mut topics_seen = BTreeSet::new();
    for record in mcap::read::LinearReader::new(buf).map_err(|e| classify(path, e))? {
        match record.map_err(|e| classify(path, e))? {
            Record::Metadata(m) if m.name == EPISODE_METADATA && meta.is_none() => {
                meta = Some(m.metadata)
            }
            Record::Channel(c) => {
                topics_seen.insert(c.topic);
            }
            _ => {}
        }
    }

    let options = mcap::read::Options::ValidateChunkCrcs.into();
    let stream =
        mcap::MessageStream::new_with_options(buf, options).map_err(|e| classify(path, e))?;
    let mut events = Vec::new();
    let mut messages: BTreeMap<String, u64> = BTreeMap::new();
    let mut last_tick: Option<u64> = None;
    let mut see = |tick: u64| last_tick = Some(last_tick.map_or(tick, |t| t.max(tick)));
    for message in stream {
        let message = message.map_err(|e| classify(path, e))?;
        let topic = message.channel.topic.as_str();
        topics_seen.insert(topic.to_string());
        *messages.entry(topic.to_string()).or_default() += 1;
        let (seq, data) = (message.sequence, &message.data[..]);
        match topic {
            topics::EVENTS => {
                let e: EventRecord = parse(path, topic, seq, data)?;
                see(e.tick);
                events.push(e);
            }
            topics::MONITOR => see(parse::<MonitorRecord>(path, topic, seq, data)?.tick),
            topics::ACTIONS => see(parse::<ActionRecord>(path, topic, seq, data)?.tick),
            _ => {}
        }
    }
    if !topics_seen.contains(topics::EVENTS) {
        return Err(LogError::MissingChannel {
            path: path.to_path_buf(),
            topic: topics::EVENTS.into(),
        });
    }
    let meta = meta.ok_or_else(|| LogError::Corrupt {
        path: PathBuf::from(path),
        detail: format!("no `{EPISODE_METADATA}` metadata record"),
    })?;
    events.sort_by_key(|e| e.tick);
    Ok(EpisodeReplay {
        meta,
        events,
        ticks: last_tick.map_or(0, |t| t + 1),
        messages,
    })
}

/// Header line, one line per event in tick order, summary line.
pub fn replay_timeline(path: impl AsRef<Path>) -> Result<Vec<String>> {
    Ok(read_episode(path)?.timeline())
}

/// Detail fields printed first, in this order, per kind; the rest follow sorted by name.
fn preferred_keys(kind: EventKind) -> &'static [&'static str] {
    match kind {
        EventKind::ChunkCommit => &["chunk_index"],
        EventKind::Trigger => &["r", "delta", "e"],
        EventKind::RewriteStart => &["d_lat"],
        EventKind::Deploy => &["d_eff", "switch_jump"],
        EventKind::KeyframeWrite => &["bank_size", "reason"],
        EventKind::PerturbationOnset => &["family", "severity"],
        EventKind::SubgoalDone | EventKind::SubgoalRegressed => &["subgoal"],
        EventKind::EpisodeEnd => &["reason", "success"],
    }
}

fn display_key(key: &str) -> &str {
    match key {
        "delta" => "δ",
        other => other,
    }
}

/// Numbers with at most two decimals, trailing zeros dropped; tiny values in scientific form.
fn format_value(v: &Value) -> String {
    match v {
        Value::Number(n) if n.is_f64() => {
            let x = n.as_f64().unwrap_or(f64::NAN);
            if x != 0.0 && x.abs() < 0.01 {
                format!("{x:.2e}")
            } else {
                let s = format!("{x:.2}");
                let s = s.trim_end_matches('0').trim_end_matches('.');
                if s == "-0" {
                    "0".into()
                } else {
                    s.into()
                }
            }
        }
        Value::Number(n) => n.to_string(),
        Value::String(s) => s.clone(),
        Value::Null => "null".into(),
        other => other.to_string(),
    }
}

fn format_detail(kind: EventKind, detail: &Value) -> String {
    let Value::Object(map) = detail else {
        return match detail {
            Value::Null => String::new(),
            other => format_value(other),
        };
    };
    let preferred = preferred_keys(kind);
    let mut parts: Vec<String> = preferred
        .iter()
        .filter_map(|k| {
            map.get(*k)
                .map(|v| format!("{}={}", display_key(k), format_value(v)))
        })
        .collect();
    for (k, v) in map {
        if !preferred.contains(&k.as_str()) {
            parts.push(format!("{}={}", display_key(k), format_value(v)));
        }
    }
    parts.join(" ")
}

impl EpisodeReplay {
    /// `episode …` header, `t=  4.30 s tick  43  trigger  r=0.81 δ=0.62 e=1.2` lines,
    /// `summary …` line.
    pub fn timeline(&self) -> Vec<String> {
        let mut lines = Vec::with_capacity(self.events.len() + 2);
        let get = |k: &str| self.meta.get(k).map(String::as_str).unwrap_or("?");
        let mut header = format!(
            "episode  task={} seed={} mode={}",
            get("task"),
            get("seed"),
            get("mode")
        );
        for (k, v) in &self.meta {
            if !matches!(k.as_str(), "task" | "seed" | "mode") {
                header.push_str(&format!(" {k}={v}"));
            }
        }
        lines.push(header);
        let width = EventKind::ALL
            .iter()
            .map(|k| k.as_str().len())
            .max()
            .unwrap_or(0);
        for e in &self.events {
            let t = (e.tick * TICK_NS) as f64 * 1e-9;
            let detail = format_detail(e.kind, &e.detail);
            let line = format!(
                "t={t:>6.2} s tick {:>4}  {:<width$}  {detail}",
                e.tick,
                e.kind.as_str()
            );
            lines.push(line.trim_end().to_string());
        }
        let mut counts: BTreeMap<EventKind, usize> = BTreeMap::new();
        for e in &self.events {
            *counts.entry(e.kind).or_default() += 1;
        }
        let by_kind: Vec<String> = EventKind::ALL
            .iter()
            .filter_map(|k| counts.get(k).map(|n| format!("{k}={n}")))
            .collect();
        let mut summary = format!("summary  ticks={} events={}", self.ticks, self.events.len());
        if !by_kind.is_empty() {
            summary.push_str(&format!(" ({})", by_kind.join(" ")));
        }
        if let Some(end) = self
            .events
            .iter()
            .rev()
            .find(|e| e.kind == EventKind::EpisodeEnd)
        {
            if let Some(s) = end.detail.get("success").and_then(Value::as_bool) {
                summary.push_str(if s { " success" } else { " failure" });
            }
        }
        lines.push(summary);
        lines
    }
}
