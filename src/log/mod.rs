//! MCAP episode logs: one file per episode with zstd-compressed chunks, readable by Foxglove
//! and the official mcap readers (`/tf`, `/scene`, `/monitor`, `/events`, `/actions`), and the
//! reader behind `checkvla replay`. It is not a general MCAP toolkit and knows nothing of the
//! kitchen or the loop: callers convert their state into the plain records of [`records`].
//!
//! Log time is simulated time (tick × 100 ms), so identical runs give byte-identical files.

pub mod foxglove;
pub mod reader;
pub mod records;
pub mod writer;

pub use reader::{read_episode, replay_timeline, EpisodeReplay};
pub use records::{
    tick_time_ns, ActionRecord, EpisodeMeta, EventKind, EventRecord, FrameTransform, GeomKind,
    GeomPrimitive, MonitorRecord, Pose, TickPoses, BASE_FRAME, EE_FRAME, TICK_NS, WORLD_FRAME,
};
pub use writer::{EpisodeLog, LogOptions, EPISODE_METADATA, WALL_CLOCK_METADATA};

use std::path::PathBuf;

/// Channel topics.
pub mod topics {
    /// `foxglove.FrameTransform`, one message per transform.
    pub const TF: &str = "/tf";
    /// `foxglove.SceneUpdate`, the kitchen geometry.
    pub const SCENE: &str = "/scene";
    /// `checkvla.Monitor`, one per tick.
    pub const MONITOR: &str = "/monitor";
    /// `checkvla.Event`.
    pub const EVENTS: &str = "/events";
    /// `checkvla.Action`, one per tick.
    pub const ACTIONS: &str = "/actions";
    pub const ALL: [&str; 5] = [TF, SCENE, MONITOR, EVENTS, ACTIONS];
}

pub const MONITOR_SCHEMA_NAME: &str = "checkvla.Monitor";
pub const MONITOR_SCHEMA: &str = include_str!("schemas/checkvla.Monitor.json");
pub const EVENT_SCHEMA_NAME: &str = "checkvla.Event";
pub const EVENT_SCHEMA: &str = include_str!("schemas/checkvla.Event.json");
pub const ACTION_SCHEMA_NAME: &str = "checkvla.Action";
pub const ACTION_SCHEMA: &str = include_str!("schemas/checkvla.Action.json");

/// Errors of writing or reading a log; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: MCAP error: {source}", path.display())]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{}: cannot encode a record as JSON: {source}", path.display())]
    Encode {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: the log was already finished", path.display())]
    Finished { path: PathBuf },
    #[error("{}: not an MCAP file ({detail})", path.display())]
    NotMcap { path: PathBuf, detail: String },
    #[error("{}: truncated MCAP file ({detail}); was the episode log finished?", path.display())]
    Truncated { path: PathBuf, detail: String },
    #[error("{}: corrupt MCAP file: {detail}", path.display())]
    Corrupt { path: PathBuf, detail: String },
    #[error("{}: no `{topic}` channel; not a checkvla episode log", path.display())]
    MissingChannel { path: PathBuf, topic: String },
    #[error("{}: bad `{topic}` message #{sequence}: {detail}", path.display())]
    BadMessage {
        path: PathBuf,
        topic: String,
        sequence: u32,
        detail: String,
    },
}

pub type Result<T> = std::result::Result<T, LogError>;
