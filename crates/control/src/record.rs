//! What an episode leaves behind: the serde `EpisodeRecord` (triggers, deployed rewrites,
//! re-alarms, switch jumps, subgoal events, optional per-tick trace) and the `EventSink` seam
//! through which a binary can stream loop events (e.g. to MCAP). No IO here.

use serde::{Deserialize, Serialize};

use crate::config::RewriteRule;
use crate::env::EnvStatus;
use crate::policy::{Chunk, RequestKind};

/// How the loop executes (paper baselines and the full method).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ExecutionMode {
    /// Commit only at chunk ends; no monitor.
    OpenLoop,
    /// Replan every `periodic_interval_ticks` with rewrite mechanics (hard prefix, d_lat,
    /// d_eff) and e = 0 regular-rate guidance; the monitor runs in shadow.
    Periodic,
    /// Open-loop execution; the monitor runs and its alarms are logged, never acted on.
    Shadow,
    /// A trigger only marks; the next regular boundary commits a reference-free chunk.
    WaitForBoundary,
    /// Full method: trigger, hard prefix, deploy at d_eff, invalidate, suppress.
    #[default]
    CheckVla,
}

/// Why the episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    Success,
    Failure,
    SimUnstable,
    /// The environment's own horizon.
    EnvTimeout,
    /// The run's `max_ticks`.
    MaxTicks,
}

impl EndReason {
    pub(crate) fn from_status(s: EnvStatus) -> Option<Self> {
        match s {
            EnvStatus::Running => None,
            EnvStatus::Success => Some(Self::Success),
            EnvStatus::Failure => Some(Self::Failure),
            EnvStatus::SimUnstable => Some(Self::SimUnstable),
            EnvStatus::Timeout => Some(Self::EnvTimeout),
        }
    }
}

/// What the loop did with an alarm that passed the gates (or, in shadow modes, any alarm
/// that starts a run of alarming ticks).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TriggerAction {
    /// A rewrite was started.
    RewriteStarted,
    /// Marked for the next boundary (`WaitForBoundary`).
    MarkedForBoundary,
    /// Not acted on: fewer than d_lat + 1 old actions remain (empty-suffix rule).
    SkippedEmptySuffix,
    /// Logged only (`Shadow`, `Periodic`): first tick of a run of alarming ticks.
    Logged,
}

/// One trigger (paper t*, r, δ, e).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TriggerRecord {
    pub tick: u64,
    pub risk: f32,
    pub threshold: f32,
    pub exceedance: f32,
    /// j = h_{t*}: old-chunk position executing at the trigger tick.
    pub chunk_position: usize,
    pub action: TriggerAction,
}

/// Why an alarm did not fire a trigger.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SuppressionReason {
    InFlight,
    Cooldown,
    /// Subsequent triggers disabled (one-shot branches).
    Disabled,
}

/// An alarm tick (r_t > δ_t) that was suppressed: a re-alarm in the paper's audit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SuppressedAlarm {
    pub tick: u64,
    pub risk: f32,
    pub reason: SuppressionReason,
}

/// What caused a mid-chunk replacement.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RewriteCause {
    Trigger {
        rule: RewriteRule,
    },
    Periodic,
    /// `WaitForBoundary`: the trigger's replacement became the next boundary chunk.
    Boundary,
}

/// A deployed replacement (only deployed ones count as interventions).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewriteRecord {
    pub cause: RewriteCause,
    pub trigger_tick: u64,
    pub deploy_tick: u64,
    pub d_lat_ticks: u32,
    /// Elapsed ticks until deployment (`deploy_tick − trigger_tick`).
    pub d_eff_ticks: u32,
    /// j: old-chunk position at the trigger tick.
    pub old_position: usize,
    pub exceedance: f32,
    /// ||a_new,d_eff − a_old,j+d_eff||₂ (= the paper's d_lat form under nominal timing);
    /// `None` for boundary replacements and for a deployment exactly at the old chunk's end
    /// (j + d_eff = H), where no old action exists to compare with.
    pub switch_jump: Option<f32>,
    pub call_index: u64,
}

/// A started rewrite whose old chunk ran out strictly before its deployment tick
/// (overrun with j + d_eff > H); the regular boundary commit takes over.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AbandonedRewrite {
    pub trigger_tick: u64,
    pub would_deploy_tick: u64,
    pub boundary_tick: u64,
}

/// Subgoal and perturbation annotations from the environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum AnnotatedEvent {
    PerturbationOnset { tick: u64, label: String },
    SubgoalDone { tick: u64, index: usize },
    SubgoalRegressed { tick: u64, index: usize },
}

/// One tick of the optional trace.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TickTrace {
    pub tick: u64,
    pub risk: f32,
    pub threshold: f32,
    pub discrepancy: Option<f32>,
    pub span_ticks: Option<u32>,
    /// Running index of the active chunk.
    pub chunk_seq: u64,
    /// h_t.
    pub chunk_position: usize,
    pub rewrite_in_flight: bool,
    pub action: Vec<f32>,
}

/// Everything one episode (or branch) produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub seed: u64,
    pub mode: ExecutionMode,
    /// Ticks executed (env steps).
    pub ticks: u64,
    pub end_reason: Option<EndReason>,
    pub success: bool,
    pub policy_calls: u64,
    /// First tick with r_t > δ_t, whatever the mode (t* of the FWER metric).
    pub first_alarm_tick: Option<u64>,
    pub triggers: Vec<TriggerRecord>,
    pub rewrites: Vec<RewriteRecord>,
    pub abandoned_rewrites: Vec<AbandonedRewrite>,
    pub suppressed_alarms: Vec<SuppressedAlarm>,
    pub events: Vec<AnnotatedEvent>,
    pub trace: Option<Vec<TickTrace>>,
}

impl EpisodeRecord {
    pub(crate) fn new(seed: u64, mode: ExecutionMode, trace: bool) -> Self {
        Self {
            seed,
            mode,
            ticks: 0,
            end_reason: None,
            success: false,
            policy_calls: 0,
            first_alarm_tick: None,
            triggers: Vec::new(),
            rewrites: Vec::new(),
            abandoned_rewrites: Vec::new(),
            suppressed_alarms: Vec::new(),
            events: Vec::new(),
            trace: trace.then(Vec::new),
        }
    }

    /// Deployed rewrites caused by triggers.
    pub fn deployed_trigger_rewrites(&self) -> usize {
        self.rewrites
            .iter()
            .filter(|r| {
                matches!(
                    r.cause,
                    RewriteCause::Trigger { .. } | RewriteCause::Boundary
                )
            })
            .count()
    }

    /// Any alarm (trigger or suppressed) within `(deploy, deploy + window]` of the first
    /// deployed trigger rewrite (paper: re-alarm within K_audit).
    pub fn realarm_within(&self, window_ticks: u64) -> bool {
        let Some(first) = self
            .rewrites
            .iter()
            .find(|r| !matches!(r.cause, RewriteCause::Periodic))
        else {
            return false;
        };
        let in_window = |t: u64| t > first.deploy_tick && t <= first.deploy_tick + window_ticks;
        self.triggers.iter().any(|t| in_window(t.tick))
            || self.suppressed_alarms.iter().any(|a| in_window(a.tick))
    }

    /// A subgoal regressed after the first deployed trigger rewrite.
    pub fn post_repair_subgoal_regression(&self) -> bool {
        let Some(first) = self
            .rewrites
            .iter()
            .find(|r| !matches!(r.cause, RewriteCause::Periodic))
        else {
            return false;
        };
        self.events.iter().any(|e| {
            matches!(e, AnnotatedEvent::SubgoalRegressed { tick, .. } if *tick >= first.deploy_tick)
        })
    }
}

/// Loop events for logging sinks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LoopEvent {
    ChunkCommitted {
        tick: u64,
        request: RequestKind,
        call_index: u64,
        origin_tick: u64,
        chunk: Chunk,
    },
    Trigger {
        tick: u64,
        risk: f32,
        threshold: f32,
        exceedance: f32,
        action: TriggerAction,
    },
    RewriteStarted {
        tick: u64,
        call_index: u64,
        request: RequestKind,
        d_lat_ticks: u32,
        d_eff_ticks: u32,
    },
    RewriteDeployed {
        tick: u64,
        trigger_tick: u64,
        d_eff_ticks: u32,
        chunk: Chunk,
    },
    RewriteAbandoned {
        tick: u64,
        trigger_tick: u64,
    },
    PerturbationOnset {
        tick: u64,
        label: String,
    },
    SubgoalDone {
        tick: u64,
        index: usize,
    },
    SubgoalRegressed {
        tick: u64,
        index: usize,
    },
    EpisodeEnd {
        tick: u64,
        reason: EndReason,
        success: bool,
    },
}

/// Receives loop events as they happen.
pub trait EventSink {
    fn event(&mut self, event: &LoopEvent);
}

/// Discards everything.
#[derive(Clone, Copy, Debug, Default)]
pub struct NullSink;

impl EventSink for NullSink {
    fn event(&mut self, _event: &LoopEvent) {}
}

/// Keeps every event (tests, small runs).
#[derive(Clone, Debug, Default)]
pub struct VecSink(pub Vec<LoopEvent>);

impl EventSink for VecSink {
    fn event(&mut self, event: &LoopEvent) {
        self.0.push(event.clone());
    }
}
