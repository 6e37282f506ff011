//! `EpisodeLog`: streams one episode into an MCAP file with zstd-compressed chunks.

use super::foxglove;
use super::records::{
    tick_time_ns, ActionRecord, EpisodeMeta, EventRecord, FrameTransform, GeomPrimitive,
    MonitorRecord, TickPoses,
};
use super::{topics, LogError, Result};
use mcap::records::{MessageHeader, Metadata};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Name of the MCAP metadata record holding [`EpisodeMeta`].
pub const EPISODE_METADATA: &str = "episode";
/// Name of the MCAP metadata record holding wall-clock fields (the only non-deterministic part).
pub const WALL_CLOCK_METADATA: &str = "wall_clock";

/// How to write a log.
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// Target uncompressed chunk size in bytes: the most message data held in memory.
    pub chunk_size: u64,
    /// zstd level (0 = library default).
    pub compression_level: u32,
    /// Write a `wall_clock` metadata record with the Unix time at creation. Off by default so
    /// identical runs give byte-identical files; with it on, files differ only in that record.
    pub record_wall_clock: bool,
}

impl Default for LogOptions {
    fn default() -> Self {
        LogOptions {
            chunk_size: 1 << 20,
            compression_level: 0,
            record_wall_clock: false,
        }
    }
}

const N_TOPICS: usize = 5;
const TF: usize = 0;
const SCENE: usize = 1;
const MONITOR: usize = 2;
const EVENTS: usize = 3;
const ACTIONS: usize = 4;

/// An episode log being written. Messages go to disk as chunks fill; [`EpisodeLog::finish`]
/// writes the summary and index. Dropping without `finish` still tries to finish (errors lost).
pub struct EpisodeLog {
    path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channel_ids: [u16; N_TOPICS],
    sequences: [u32; N_TOPICS],
    buf: Vec<u8>,
}

impl EpisodeLog {
    /// Create (truncate) `path` with default [`LogOptions`].
    pub fn create(path: impl AsRef<Path>, meta: &EpisodeMeta) -> Result<Self> {
        Self::create_with(path, meta, LogOptions::default())
    }

    pub fn create_with(
        path: impl AsRef<Path>,
        meta: &EpisodeMeta,
        options: LogOptions,
    ) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| LogError::Io {
            path: path.clone(),
            source,
        })?;
        let mcap_err = |p: &Path| {
            let p = p.to_path_buf();
            move |source| LogError::Mcap { path: p, source }
        };
        let write_options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.compression_level)
            // Single-threaded zstd: same bytes on every machine, no extra threads.
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size))
            .library(format!(
                "checkvla/{} mcap-rust/{}",
                env!("CARGO_PKG_VERSION"),
                mcap::VERSION
            ));
        let mut writer = write_options
            .create(BufWriter::new(file))
            .map_err(mcap_err(&path))?;

        let mut channel_ids = [0u16; N_TOPICS];
        let specs: [(usize, &str, &str, &str); N_TOPICS] = [
            (
                TF,
                topics::TF,
                foxglove::FRAME_TRANSFORM_SCHEMA_NAME,
                foxglove::FRAME_TRANSFORM_SCHEMA,
            ),
            (
                SCENE,
                topics::SCENE,
                foxglove::SCENE_UPDATE_SCHEMA_NAME,
                foxglove::SCENE_UPDATE_SCHEMA,
            ),
            (
                MONITOR,
                topics::MONITOR,
                super::MONITOR_SCHEMA_NAME,
                super::MONITOR_SCHEMA,
            ),
            (
                EVENTS,
                topics::EVENTS,
                super::EVENT_SCHEMA_NAME,
                super::EVENT_SCHEMA,
            ),
            (
                ACTIONS,
                topics::ACTIONS,
                super::ACTION_SCHEMA_NAME,
                super::ACTION_SCHEMA,
            ),
        ];
        // Metadata before schemas: writing metadata closes the open chunk.
        let mut fields = meta.extra.clone();
        fields.insert("task".into(), meta.task.clone());
        fields.insert("seed".into(), meta.seed.to_string());
        fields.insert("mode".into(), meta.mode.clone());
        writer
            .write_metadata(&Metadata {
                name: EPISODE_METADATA.into(),
                metadata: fields,
            })
            .map_err(mcap_err(&path))?;
        if options.record_wall_clock {
            let unix_ms = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_millis())
                .unwrap_or(0);
            let mut fields = BTreeMap::new();
            fields.insert("created_unix_ms".into(), unix_ms.to_string());
            writer
                .write_metadata(&Metadata {
                    name: WALL_CLOCK_METADATA.into(),
                    metadata: fields,
                })
                .map_err(mcap_err(&path))?;
        }

        let no_metadata = BTreeMap::new();
        for (slot, topic, schema_name, schema) in specs {
            let schema_id = writer
                .add_schema(schema_name, "jsonschema", schema.as_bytes())
                .map_err(mcap_err(&path))?;
            channel_ids[slot] = writer
                .add_channel(schema_id, topic, "json", &no_metadata)
                .map_err(mcap_err(&path))?;
        }

        Ok(EpisodeLog {
            path,
            writer: Some(writer),
            channel_ids,
            sequences: [0; N_TOPICS],
            buf: Vec::with_capacity(4096),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_json<T: Serialize>(&mut self, slot: usize, tick: u64, value: &T) -> Result<()> {
        let writer = self.writer.as_mut().ok_or_else(|| LogError::Finished {
            path: self.path.clone(),
        })?;
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, value).map_err(|source| LogError::Encode {
            path: self.path.clone(),
            source,
        })?;
        let t = tick_time_ns(tick);
        let header = MessageHeader {
            channel_id: self.channel_ids[slot],
            sequence: self.sequences[slot],
            log_time: t,
            publish_time: t,
        };
        self.sequences[slot] = self.sequences[slot].wrapping_add(1);
        writer
            .write_to_known_channel(&header, &self.buf)
            .map_err(|source| LogError::Mcap {
                path: self.path.clone(),
                source,
            })
    }

    /// One `foxglove.FrameTransform` message on `/tf` per transform, all at `tick`.
    pub fn write_tf(&mut self, tick: u64, transforms: &[FrameTransform]) -> Result<()> {
        for tf in transforms {
            let msg = foxglove::frame_transform(tick, tf);
            self.write_json(TF, tick, &msg)?;
        }
        Ok(())
    }

    /// The robot, object and fixture-part frames of one tick on `/tf`.
    pub fn write_poses(&mut self, tick: u64, poses: &TickPoses) -> Result<()> {
        self.write_tf(tick, &poses.transforms())
    }

    /// One `foxglove.SceneUpdate` on `/scene`. Call once at the start; calling again replaces
    /// entities with the same id. Movable parts move through their `/tf` frames instead.
    pub fn write_scene(&mut self, tick: u64, geoms: &[GeomPrimitive]) -> Result<()> {
        let msg = foxglove::scene_update(tick, geoms);
        self.write_json(SCENE, tick, &msg)
    }

    pub fn write_monitor(&mut self, record: &MonitorRecord) -> Result<()> {
        self.write_json(MONITOR, record.tick, record)
    }

    pub fn write_event(&mut self, record: &EventRecord) -> Result<()> {
        self.write_json(EVENTS, record.tick, record)
    }

    pub fn write_actions(&mut self, record: &ActionRecord) -> Result<()> {
        self.write_json(ACTIONS, record.tick, record)
    }

    /// Flush the last chunk, write the summary section and footer, and close the file.
    pub fn finish(mut self) -> Result<()> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<()> {
        let Some(mut writer) = self.writer.take() else {
            return Ok(());
        };
        let mcap_err = |source| LogError::Mcap {
            path: self.path.clone(),
            source,
        };
        writer.finish().map_err(mcap_err)?;
        writer
            .into_inner()
            .into_inner()
            .map(drop)
            .map_err(|e| LogError::Io {
                path: self.path.clone(),
                source: e.into_error(),
            })
    }
}

impl Drop for EpisodeLog {
    fn drop(&mut self) {
        let _ = self.finish_inner();
    }
}
