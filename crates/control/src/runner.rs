//! The execution loop for one episode at 10 Hz, in the stages of paper Algorithm S1:
//! observe → memory write → deploy / commit → monitor → decide → act. Latency is simulated in
//! ticks; nothing sleeps. Also first-trigger branch points for paired rescue/harm branches.

use checkvla_memory::{KeyframeBank, MemoryConfig};
use serde::{Deserialize, Serialize};

use crate::config::{ControlConfig, RewriteRule};
use crate::env::{Env, EnvEvent, Observation};
use crate::guidance::{entry_scale, rtc_soft_mask, suffix_weights};
use crate::monitor::{ChunkSwitch, Monitor, MonitorContext, MonitorOutput};
use crate::policy::{Chunk, ChunkPolicy, RequestKind, SampleRequest};
use crate::record::{
    AbandonedRewrite, AnnotatedEvent, EndReason, EpisodeRecord, EventSink, ExecutionMode,
    LoopEvent, RewriteCause, RewriteRecord, SuppressedAlarm, SuppressionReason, TickTrace,
    TriggerAction, TriggerRecord,
};
use crate::schedule::{effective_delay_ticks, stream_rng, STREAM_LATENCY, STREAM_POLICY};
use crate::ControlError;

/// Per-run options (the configs carry the method's hyperparameters).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunOptions {
    /// Episode seed: env reset, monitor reset, and the root of every per-call seed.
    pub seed: u64,
    pub mode: ExecutionMode,
    /// Hard cap on executed ticks (end reason `MaxTicks`).
    pub max_ticks: u64,
    /// Keep the per-tick trace in the record.
    pub trace: bool,
    /// Capture a [`BranchPoint`] at the first actionable alarm.
    pub capture_first_trigger: bool,
}

/// What a branch does at the captured trigger.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BranchAction {
    /// Reference continuation y⁰: keep executing the flagged chunk.
    Continue,
    /// Mark and replace at the next regular boundary.
    WaitForBoundary,
    /// Rewrite under `rule`; `exceedance_override` replaces e (shuffled-exceedance control).
    Rewrite {
        rule: RewriteRule,
        exceedance_override: Option<f32>,
    },
}

/// A branch from a [`BranchPoint`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BranchSpec {
    pub action: BranchAction,
    /// `false`: one-shot (rescue/harm); `true`: closed loop with re-intervention
    /// (perturbed success), later triggers using the same rule.
    pub later_triggers: bool,
}

/// Frozen state at the first actionable alarm, taken after the monitor's output at t* and
/// before any decision: env, monitor, bank, loop state and the record so far.
#[derive(Clone)]
pub struct BranchPoint<ES, MS, O> {
    pub tick: u64,
    pub output: MonitorOutput,
    env: ES,
    monitor: MS,
    obs: O,
    state: EpisodeState,
}

/// Result of [`Runner::run`].
pub struct EpisodeOutcome<ES, MS, O> {
    pub record: EpisodeRecord,
    pub first_trigger: Option<BranchPoint<ES, MS, O>>,
}

/// The [`BranchPoint`] type for an env `E` and monitor `M`.
pub type BranchPointOf<E, M> =
    BranchPoint<<E as Env>::Snapshot, <M as Monitor<<E as Env>::Obs>>::Snapshot, <E as Env>::Obs>;
/// The [`EpisodeOutcome`] type for an env `E` and monitor `M`.
pub type EpisodeOutcomeOf<E, M> = EpisodeOutcome<
    <E as Env>::Snapshot,
    <M as Monitor<<E as Env>::Obs>>::Snapshot,
    <E as Env>::Obs,
>;

#[derive(Clone, Debug)]
struct Active {
    chunk: Chunk,
    /// Position p executes at tick `origin_tick + p`.
    origin_tick: u64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum PendingCause {
    Trigger(RewriteRule),
    Periodic,
    /// `WaitForBoundary` marker (no replacement until the boundary).
    Boundary,
}

#[derive(Clone, Debug)]
struct InFlight {
    cause: PendingCause,
    trigger_tick: u64,
    old_position: usize,
    d_lat_ticks: u32,
    d_eff_ticks: u32,
    replacement: Option<Chunk>,
    exceedance: f32,
    call_index: u64,
}

impl InFlight {
    fn deploy_tick(&self) -> u64 {
        self.trigger_tick + u64::from(self.d_eff_ticks)
    }
}

#[derive(Clone, Debug)]
struct EpisodeState {
    seed: u64,
    mode: ExecutionMode,
    max_ticks: u64,
    tick: u64,
    active: Option<Active>,
    in_flight: Option<InFlight>,
    triggers_allowed_from_tick: u64,
    triggers_enabled: bool,
    rule: RewriteRule,
    last_switch_tick: u64,
    chunk_seq: u64,
    calls: u64,
    prev_alarm: bool,
    last_action: Option<Vec<f32>>,
    bank: KeyframeBank,
    record: EpisodeRecord,
    feature_buf: Vec<f32>,
    summary_buf: Vec<f32>,
}

/// The monitor's context for the current tick, with the memory summary refreshed into
/// `st.summary_buf`.
fn monitor_context(st: &mut EpisodeState, chunk_len: usize) -> MonitorContext<'_> {
    st.bank.summary_vec(st.tick, &mut st.summary_buf);
    MonitorContext {
        tick: st.tick,
        chunk_position: st.position(st.tick).unwrap_or(0),
        chunk_len,
        ticks_since_switch: st.tick - st.last_switch_tick,
        memory_summary: &st.summary_buf,
        rewrite_in_flight: st.in_flight.is_some(),
    }
}

impl EpisodeState {
    fn position(&self, t: u64) -> Option<usize> {
        self.active.as_ref().map(|a| (t - a.origin_tick) as usize)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Gate {
    Quiet,
    Suppressed(SuppressionReason),
    EmptySuffix,
    Fire,
}

/// Drives one environment with one policy and one monitor.
pub struct Runner<'r, E, P, M, S> {
    env: &'r mut E,
    policy: &'r mut P,
    monitor: &'r mut M,
    sink: &'r mut S,
    cfg: ControlConfig,
    memory: MemoryConfig,
    /// step the environment while the monitor scores the tick's observation (same results)
    overlap: bool,
}

impl<'r, E, P, M, S> Runner<'r, E, P, M, S>
where
    E: Env,
    P: ChunkPolicy<E::Obs>,
    M: Monitor<E::Obs>,
    S: EventSink,
{
    pub fn new(
        env: &'r mut E,
        policy: &'r mut P,
        monitor: &'r mut M,
        sink: &'r mut S,
        cfg: ControlConfig,
        memory: MemoryConfig,
    ) -> Result<Self, ControlError> {
        cfg.validate()?;
        memory.validate()?;
        Ok(Self {
            env,
            policy,
            monitor,
            sink,
            cfg,
            memory,
            overlap: true,
        })
    }

    /// Overlap the monitor with the physics step (default on). Off runs every stage of a
    /// tick in sequence; the results are identical either way (tested), only wall time differs.
    pub fn set_overlap_monitor(&mut self, on: bool) {
        self.overlap = on;
    }

    pub fn config(&self) -> &ControlConfig {
        &self.cfg
    }

    /// Replaces the loop config (e.g. a d_lat sweep over branches of one point).
    pub fn set_config(&mut self, cfg: ControlConfig) -> Result<(), ControlError> {
        cfg.validate()?;
        self.cfg = cfg;
        Ok(())
    }

    /// Runs one episode from `env.reset(seed)`.
    pub fn run(&mut self, opts: &RunOptions) -> Result<EpisodeOutcomeOf<E, M>, ControlError> {
        self.env.reset(opts.seed).map_err(ControlError::Env)?;
        self.monitor
            .reset(opts.seed)
            .map_err(ControlError::Monitor)?;
        let bank = KeyframeBank::new(self.memory.clone(), self.policy.token_dim())?;
        let mut st = EpisodeState {
            seed: opts.seed,
            mode: opts.mode,
            max_ticks: opts.max_ticks,
            tick: 0,
            active: None,
            in_flight: None,
            triggers_allowed_from_tick: 0,
            triggers_enabled: true,
            rule: self.cfg.rewrite_rule,
            last_switch_tick: 0,
            chunk_seq: 0,
            calls: 0,
            prev_alarm: false,
            last_action: None,
            bank,
            record: EpisodeRecord::new(opts.seed, opts.mode, opts.trace),
            feature_buf: Vec::new(),
            summary_buf: Vec::new(),
        };
        let mut point = None;
        if opts.max_ticks == 0 {
            self.finish(&mut st, EndReason::MaxTicks);
            return Ok(EpisodeOutcome {
                record: st.record,
                first_trigger: None,
            });
        }
        loop {
            let end = if opts.capture_first_trigger && point.is_none() {
                // the branch point needs the environment before this tick's step, so the
                // monitor cannot overlap with it here
                self.tick_sequential(&mut st, Some(&mut point))?
            } else {
                self.tick(&mut st)?
            };
            if let Some(end) = end {
                self.finish(&mut st, end);
                break;
            }
        }
        Ok(EpisodeOutcome {
            record: st.record,
            first_trigger: point,
        })
    }

    /// Restores `point` and continues under `spec` with the current config.
    pub fn run_branch(
        &mut self,
        point: &BranchPointOf<E, M>,
        spec: &BranchSpec,
    ) -> Result<EpisodeRecord, ControlError> {
        self.env.restore(&point.env).map_err(ControlError::Env)?;
        self.monitor.restore(&point.monitor);
        let mut st = point.state.clone();
        st.triggers_enabled = spec.later_triggers;
        st.mode = match spec.action {
            BranchAction::WaitForBoundary => ExecutionMode::WaitForBoundary,
            _ => ExecutionMode::CheckVla,
        };
        st.record.mode = st.mode;
        if let BranchAction::Rewrite { rule, .. } = spec.action {
            st.rule = rule;
        }
        let out = point.output;
        let t = st.tick;
        if st.record.first_alarm_tick.is_none() {
            st.record.first_alarm_tick = Some(t);
        }
        let j = st.position(t).unwrap_or(0);
        let suffix_ok = j + (self.cfg.d_lat_ticks as usize) < self.cfg.chunk_len;
        let action = match spec.action {
            BranchAction::Continue => TriggerAction::Logged,
            _ if !suffix_ok => TriggerAction::SkippedEmptySuffix,
            BranchAction::WaitForBoundary => TriggerAction::MarkedForBoundary,
            BranchAction::Rewrite { .. } => TriggerAction::RewriteStarted,
        };
        let exceedance = match spec.action {
            BranchAction::Rewrite {
                exceedance_override: Some(e),
                ..
            } => e,
            _ => out.exceedance,
        };
        self.push_trigger(&mut st, &out, exceedance, action);
        match action {
            TriggerAction::RewriteStarted => {
                let cause = PendingCause::Trigger(st.rule);
                self.start_replan(&mut st, &point.obs, cause, exceedance)?
            }
            TriggerAction::MarkedForBoundary => self.mark_for_boundary(&mut st, exceedance),
            _ => {}
        }
        st.prev_alarm = out.alarm();
        if let Some(end) = self.act(&mut st, &out)? {
            self.finish(&mut st, end);
            return Ok(st.record);
        }
        loop {
            if let Some(end) = self.tick(&mut st)? {
                self.finish(&mut st, end);
                return Ok(st.record);
            }
        }
    }

    // ---- stages ---------------------------------------------------------------------------

    /// One tick with the monitor overlapped with the physics step: for d_lat ≥ 1 the action
    /// of tick t is fixed before the monitor reads observation t (a trigger at t deploys at
    /// t + d_lat at the earliest), so the step runs on a second rayon worker while the monitor
    /// scores the observation, as the verifier overlaps with execution in the paper. The data
    /// flow and every recorded event's order are those of [`Runner::tick_sequential`].
    fn tick(&mut self, st: &mut EpisodeState) -> Result<Option<EndReason>, ControlError> {
        // d_lat = 0 deploys a replacement within the trigger tick: the action is not fixed yet
        if !self.overlap || st.mode == ExecutionMode::OpenLoop || self.cfg.d_lat_ticks == 0 {
            return self.tick_sequential(st, None);
        }
        let obs = self.begin_tick(st)?;
        let (p, action) = self.current_action(st)?;
        let chunk_len = self.cfg.chunk_len;
        let ctx = monitor_context(st, chunk_len);
        let (env, monitor) = (&mut *self.env, &mut *self.monitor);
        let (info, out) = rayon::join(|| env.step(&action), || monitor.observe(&obs, &ctx));
        let out = out.map_err(ControlError::Monitor)?;
        let info = info.map_err(ControlError::Env)?;
        let gate = self.gate(st, &out);
        self.decide(st, &obs, &out, gate)?;
        Ok(self.end_tick(st, &out, p, action, info))
    }

    /// One tick, every stage in sequence; with `capture`, the first actionable alarm's branch
    /// point (environment before the step) is stored there.
    fn tick_sequential(
        &mut self,
        st: &mut EpisodeState,
        capture: Option<&mut Option<BranchPointOf<E, M>>>,
    ) -> Result<Option<EndReason>, ControlError> {
        let obs = self.begin_tick(st)?;
        let out = if st.mode == ExecutionMode::OpenLoop {
            MonitorOutput::QUIET
        } else {
            let ctx = monitor_context(st, self.cfg.chunk_len);
            self.monitor
                .observe(&obs, &ctx)
                .map_err(ControlError::Monitor)?
        };
        let gate = self.gate(st, &out);
        if let Some(point) = capture {
            if gate == Gate::Fire && st.mode != ExecutionMode::OpenLoop {
                *point = Some(BranchPoint {
                    tick: st.tick,
                    output: out,
                    env: self.env.snapshot().map_err(ControlError::Env)?,
                    monitor: self.monitor.snapshot(),
                    obs: obs.clone(),
                    state: st.clone(),
                });
            }
        }
        self.decide(st, &obs, &out, gate)?;
        self.act(st, &out)
    }

    /// observe → memory → deploy due replacement → boundary commit / periodic replan.
    fn begin_tick(&mut self, st: &mut EpisodeState) -> Result<E::Obs, ControlError> {
        let t = st.tick;
        let obs = self.env.observe().map_err(ControlError::Env)?;
        // the policy features F_t only where the bank could ever store them (the same bank)
        let q = obs.joint_positions();
        let feature = if st.bank.wants_feature(t, q) {
            self.policy
                .features(&obs, &mut st.feature_buf)
                .map_err(ControlError::Policy)?;
            Some(&st.feature_buf[..])
        } else {
            None
        };
        st.bank.observe_maybe(t, q, feature)?;

        if st
            .in_flight
            .as_ref()
            .is_some_and(|f| f.replacement.is_some() && f.deploy_tick() == t)
        {
            self.deploy(st)?;
        }

        let h = self.cfg.chunk_len;
        let exhausted = st.position(t).is_none_or(|p| p >= h);
        if exhausted {
            let kind = match st.in_flight.take() {
                Some(f) if f.cause == PendingCause::Boundary => {
                    self.commit_at_boundary(st, &obs, RequestKind::BoundaryAfterTrigger)?;
                    self.record_boundary_replacement(st, &f);
                    None
                }
                Some(f) => {
                    st.record.abandoned_rewrites.push(AbandonedRewrite {
                        trigger_tick: f.trigger_tick,
                        would_deploy_tick: f.deploy_tick(),
                        boundary_tick: t,
                    });
                    self.sink.event(&LoopEvent::RewriteAbandoned {
                        tick: t,
                        trigger_tick: f.trigger_tick,
                    });
                    Some(RequestKind::RegularTransition)
                }
                None if st.active.is_none() => Some(RequestKind::Fresh),
                None => Some(RequestKind::RegularTransition),
            };
            if let Some(kind) = kind {
                self.commit_at_boundary(st, &obs, kind)?;
            }
        } else if st.mode == ExecutionMode::Periodic
            && st.in_flight.is_none()
            && t % u64::from(self.cfg.periodic_interval_ticks) == 0
            && self.suffix_available(st, t)
        {
            self.start_replan(st, &obs, PendingCause::Periodic, 0.0)?;
        }

        Ok(obs)
    }

    fn suffix_available(&self, st: &EpisodeState, t: u64) -> bool {
        st.position(t)
            .is_some_and(|j| j + (self.cfg.d_lat_ticks as usize) < self.cfg.chunk_len)
    }

    fn gate(&self, st: &EpisodeState, out: &MonitorOutput) -> Gate {
        if !out.alarm() {
            Gate::Quiet
        } else if st.in_flight.is_some() {
            Gate::Suppressed(SuppressionReason::InFlight)
        } else if st.tick < st.triggers_allowed_from_tick {
            Gate::Suppressed(SuppressionReason::Cooldown)
        } else if !self.suffix_available(st, st.tick) {
            Gate::EmptySuffix
        } else if !st.triggers_enabled {
            Gate::Suppressed(SuppressionReason::Disabled)
        } else {
            Gate::Fire
        }
    }

    fn decide(
        &mut self,
        st: &mut EpisodeState,
        obs: &E::Obs,
        out: &MonitorOutput,
        gate: Gate,
    ) -> Result<(), ControlError> {
        let alarm = out.alarm();
        if alarm && st.record.first_alarm_tick.is_none() {
            st.record.first_alarm_tick = Some(st.tick);
        }
        match st.mode {
            ExecutionMode::OpenLoop => {}
            ExecutionMode::Shadow | ExecutionMode::Periodic => {
                if alarm && !st.prev_alarm {
                    self.push_trigger(st, out, out.exceedance, TriggerAction::Logged);
                }
            }
            ExecutionMode::CheckVla | ExecutionMode::WaitForBoundary => match gate {
                Gate::Quiet => {}
                Gate::Suppressed(reason) => st.record.suppressed_alarms.push(SuppressedAlarm {
                    tick: st.tick,
                    risk: out.risk,
                    reason,
                }),
                Gate::EmptySuffix => {
                    self.push_trigger(st, out, out.exceedance, TriggerAction::SkippedEmptySuffix)
                }
                Gate::Fire if st.mode == ExecutionMode::CheckVla => {
                    self.push_trigger(st, out, out.exceedance, TriggerAction::RewriteStarted);
                    let rule = st.rule;
                    self.start_replan(st, obs, PendingCause::Trigger(rule), out.exceedance)?;
                }
                Gate::Fire => {
                    self.push_trigger(st, out, out.exceedance, TriggerAction::MarkedForBoundary);
                    self.mark_for_boundary(st, out.exceedance);
                }
            },
        }
        st.prev_alarm = alarm;
        Ok(())
    }

    /// The active chunk's position and action for this tick.
    fn current_action(&self, st: &EpisodeState) -> Result<(usize, Vec<f32>), ControlError> {
        let p = st.position(st.tick).unwrap_or(0);
        let action = st
            .active
            .as_ref()
            .and_then(|a| a.chunk.row(p))
            .ok_or(ControlError::Internal("no action for the current tick"))?
            .to_vec();
        Ok((p, action))
    }

    /// Executes the active chunk's action for this tick and advances time.
    fn act(
        &mut self,
        st: &mut EpisodeState,
        out: &MonitorOutput,
    ) -> Result<Option<EndReason>, ControlError> {
        let (p, action) = self.current_action(st)?;
        let info = self.env.step(&action).map_err(ControlError::Env)?;
        Ok(self.end_tick(st, out, p, action, info))
    }

    /// Records the step's events and the tick trace, advances time.
    fn end_tick(
        &mut self,
        st: &mut EpisodeState,
        out: &MonitorOutput,
        p: usize,
        action: Vec<f32>,
        info: crate::env::StepInfo,
    ) -> Option<EndReason> {
        let t = st.tick;
        for ev in info.events {
            let (annotated, loop_event) = match ev {
                EnvEvent::PerturbationOnset { label } => (
                    AnnotatedEvent::PerturbationOnset {
                        tick: t,
                        label: label.clone(),
                    },
                    LoopEvent::PerturbationOnset { tick: t, label },
                ),
                EnvEvent::SubgoalDone { index } => (
                    AnnotatedEvent::SubgoalDone { tick: t, index },
                    LoopEvent::SubgoalDone { tick: t, index },
                ),
                EnvEvent::SubgoalRegressed { index } => (
                    AnnotatedEvent::SubgoalRegressed { tick: t, index },
                    LoopEvent::SubgoalRegressed { tick: t, index },
                ),
            };
            st.record.events.push(annotated);
            self.sink.event(&loop_event);
        }
        if let Some(trace) = st.record.trace.as_mut() {
            trace.push(TickTrace {
                tick: t,
                risk: out.risk,
                threshold: out.threshold,
                discrepancy: out.discrepancy,
                span_ticks: out.span_ticks,
                chunk_seq: st.chunk_seq,
                chunk_position: p,
                rewrite_in_flight: st.in_flight.is_some(),
                action: action.clone(),
            });
        }
        st.last_action = Some(action);
        st.tick += 1;
        st.record.ticks = st.tick;
        EndReason::from_status(info.status)
            .or((st.tick >= st.max_ticks).then_some(EndReason::MaxTicks))
    }

    fn finish(&mut self, st: &mut EpisodeState, end: EndReason) {
        st.record.end_reason = Some(end);
        st.record.success = end == EndReason::Success;
        self.sink.event(&LoopEvent::EpisodeEnd {
            tick: st.tick,
            reason: end,
            success: st.record.success,
        });
    }

    // ---- policy calls ---------------------------------------------------------------------

    fn call_policy(
        &mut self,
        st: &mut EpisodeState,
        obs: &E::Obs,
        request: &SampleRequest,
    ) -> Result<Chunk, ControlError> {
        let mut rng = stream_rng(st.seed, STREAM_POLICY, request.call_index);
        st.calls += 1;
        st.record.policy_calls = st.calls;
        let chunk = self
            .policy
            .commit(obs, &st.bank, request, &mut rng)
            .map_err(ControlError::Policy)?;
        if chunk.horizon() != request.horizon || chunk.action_dim() != request.action_dim {
            return Err(ControlError::WrongChunkSize {
                expected_horizon: request.horizon,
                expected_action_dim: request.action_dim,
                horizon: chunk.horizon(),
                action_dim: chunk.action_dim(),
            });
        }
        Ok(chunk)
    }

    fn base_request(&self, st: &EpisodeState, kind: RequestKind) -> SampleRequest {
        let h = self.cfg.chunk_len;
        let m = self.env.action_dim();
        SampleRequest {
            kind,
            tick: st.tick,
            call_index: st.calls,
            horizon: h,
            action_dim: m,
            reference: Vec::new(),
            reference_len: 0,
            prefix_len: 0,
            weights: vec![0.0; h * m],
            exceedance: 0.0,
            flow_steps: self.cfg.flow_steps,
        }
    }

    /// Regular commit at the episode start or a chunk boundary.
    fn commit_at_boundary(
        &mut self,
        st: &mut EpisodeState,
        obs: &E::Obs,
        kind: RequestKind,
    ) -> Result<(), ControlError> {
        let t = st.tick;
        let mut req = self.base_request(st, kind);
        match (&st.last_action, kind) {
            (Some(last), RequestKind::RegularTransition)
                if self.cfg.regular_transition_guidance =>
            {
                // Hold-last extension (off by default): the last executed action repeated
                // over H, w0 = 1, regular decay from h = 0, so a_new,0 is pulled onto the last
                // command. Off, the chunk has run to its end and W = 0 beyond the (empty)
                // remaining reference: the boundary's chunk is unguided.
                let h = self.cfg.chunk_len;
                req.reference = last.repeat(h);
                req.reference_len = h;
                req.weights = suffix_weights(
                    h,
                    self.env.channel_groups(),
                    0,
                    h,
                    1.0,
                    self.cfg.lambda_regular,
                );
            }
            (None, RequestKind::RegularTransition) => req.kind = RequestKind::Fresh,
            _ => {}
        }
        let chunk = self.call_policy(st, obs, &req)?;
        self.sink.event(&LoopEvent::ChunkCommitted {
            tick: t,
            request: req.kind,
            call_index: req.call_index,
            origin_tick: t,
            chunk: chunk.clone(),
        });
        if st.mode != ExecutionMode::OpenLoop {
            self.monitor
                .on_commit(&ChunkSwitch {
                    chunk: &chunk,
                    origin_tick: t,
                    first_position: 0,
                    effective_tick: t,
                })
                .map_err(ControlError::Monitor)?;
        }
        st.active = Some(Active {
            chunk,
            origin_tick: t,
        });
        st.chunk_seq += 1;
        st.last_switch_tick = t;
        Ok(())
    }

    /// Starts a mid-chunk replacement at the current tick (trigger rewrite or periodic replan).
    fn start_replan(
        &mut self,
        st: &mut EpisodeState,
        obs: &E::Obs,
        cause: PendingCause,
        exceedance: f32,
    ) -> Result<(), ControlError> {
        let t = st.tick;
        let (h, d_lat) = (self.cfg.chunk_len, self.cfg.d_lat_ticks as usize);
        let j = st.position(t).unwrap_or(0);
        let kind = match cause {
            PendingCause::Trigger(rule) => RequestKind::Rewrite { rule },
            _ => RequestKind::PeriodicReplan,
        };
        let mut req = self.base_request(st, kind);
        let old = &st
            .active
            .as_ref()
            .ok_or(ControlError::Internal("replan without an active chunk"))?
            .chunk;
        // A_ref,h = ā_old,t*+h = old[j + h] for 0 ≤ h < H − j.
        req.reference = old.rows_from(j).to_vec();
        req.reference_len = h - j;
        req.exceedance = exceedance;
        let groups = self.env.channel_groups();
        let r = req.reference_len;
        let (prefix, weights) = match cause {
            PendingCause::Periodic | PendingCause::Boundary => (
                d_lat,
                suffix_weights(h, groups, d_lat, r, 1.0, self.cfg.lambda_regular),
            ),
            PendingCause::Trigger(rule) => match rule {
                RewriteRule::GuidedSuffix => {
                    let w0 = entry_scale(exceedance, self.cfg.w_min, self.cfg.beta);
                    (
                        d_lat,
                        suffix_weights(h, groups, d_lat, r, w0, self.cfg.lambda_replan),
                    )
                }
                RewriteRule::FixedW { w0 } => (
                    d_lat,
                    suffix_weights(h, groups, d_lat, r, w0, self.cfg.lambda_replan),
                ),
                RewriteRule::HardPrefixFullRewrite => (d_lat, vec![0.0; h * groups.len()]),
                RewriteRule::Unconstrained => (0, vec![0.0; h * groups.len()]),
                RewriteRule::RtcInpainting => (d_lat, rtc_soft_mask(h, groups.len(), d_lat, r)),
            },
        };
        req.prefix_len = prefix;
        req.weights = weights;
        let chunk = self.call_policy(st, obs, &req)?;
        let mut lat_rng = stream_rng(st.seed, STREAM_LATENCY, req.call_index);
        let d_eff = effective_delay_ticks(self.cfg.latency, self.cfg.d_lat_ticks, &mut lat_rng);
        self.sink.event(&LoopEvent::RewriteStarted {
            tick: t,
            call_index: req.call_index,
            request: req.kind,
            d_lat_ticks: self.cfg.d_lat_ticks,
            d_eff_ticks: d_eff,
        });
        st.in_flight = Some(InFlight {
            cause,
            trigger_tick: t,
            old_position: j,
            d_lat_ticks: self.cfg.d_lat_ticks,
            d_eff_ticks: d_eff,
            replacement: Some(chunk),
            exceedance,
            call_index: req.call_index,
        });
        if d_eff == 0 {
            self.deploy(st)?;
        }
        Ok(())
    }

    fn mark_for_boundary(&mut self, st: &mut EpisodeState, exceedance: f32) {
        let t = st.tick;
        st.in_flight = Some(InFlight {
            cause: PendingCause::Boundary,
            trigger_tick: t,
            old_position: st.position(t).unwrap_or(0),
            d_lat_ticks: self.cfg.d_lat_ticks,
            d_eff_ticks: 0,
            replacement: None,
            exceedance,
            call_index: st.calls,
        });
    }

    /// Swaps in the in-flight replacement at its deployment tick.
    fn deploy(&mut self, st: &mut EpisodeState) -> Result<(), ControlError> {
        let t = st.tick;
        let Some(f) = st.in_flight.take() else {
            return Ok(());
        };
        let Some(chunk) = f.replacement else {
            return Err(ControlError::Internal("deploy without a replacement"));
        };
        let d_eff = f.d_eff_ticks as usize;
        let old = st.active.as_ref().map(|a| &a.chunk);
        let switch_jump = match (
            old.and_then(|o| o.row(f.old_position + d_eff)),
            chunk.row(d_eff),
        ) {
            (Some(a_old), Some(a_new)) => Some(
                a_new
                    .iter()
                    .zip(a_old)
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f32>()
                    .sqrt(),
            ),
            _ => None,
        };
        self.monitor
            .on_rewrite_deployed(&ChunkSwitch {
                chunk: &chunk,
                origin_tick: f.trigger_tick,
                first_position: d_eff,
                effective_tick: t,
            })
            .map_err(ControlError::Monitor)?;
        self.sink.event(&LoopEvent::RewriteDeployed {
            tick: t,
            trigger_tick: f.trigger_tick,
            d_eff_ticks: f.d_eff_ticks,
            chunk: chunk.clone(),
        });
        st.record.rewrites.push(RewriteRecord {
            cause: match f.cause {
                PendingCause::Trigger(rule) => RewriteCause::Trigger { rule },
                PendingCause::Periodic => RewriteCause::Periodic,
                PendingCause::Boundary => RewriteCause::Boundary,
            },
            trigger_tick: f.trigger_tick,
            deploy_tick: t,
            d_lat_ticks: f.d_lat_ticks,
            d_eff_ticks: f.d_eff_ticks,
            old_position: f.old_position,
            exceedance: f.exceedance,
            switch_jump,
            call_index: f.call_index,
        });
        st.active = Some(Active {
            chunk,
            origin_tick: f.trigger_tick,
        });
        st.chunk_seq += 1;
        st.last_switch_tick = t;
        st.triggers_allowed_from_tick = t + u64::from(self.cfg.s_min_ticks);
        Ok(())
    }

    fn record_boundary_replacement(&mut self, st: &mut EpisodeState, f: &InFlight) {
        let t = st.tick;
        let d_eff = (t - f.trigger_tick) as u32;
        st.record.rewrites.push(RewriteRecord {
            cause: RewriteCause::Boundary,
            trigger_tick: f.trigger_tick,
            deploy_tick: t,
            d_lat_ticks: f.d_lat_ticks,
            d_eff_ticks: d_eff,
            old_position: f.old_position,
            exceedance: f.exceedance,
            switch_jump: None,
            call_index: st.calls - 1,
        });
        if let Some(active) = &st.active {
            self.sink.event(&LoopEvent::RewriteDeployed {
                tick: t,
                trigger_tick: f.trigger_tick,
                d_eff_ticks: d_eff,
                chunk: active.chunk.clone(),
            });
        }
        st.triggers_allowed_from_tick = t + u64::from(self.cfg.s_min_ticks);
    }

    fn push_trigger(
        &mut self,
        st: &mut EpisodeState,
        out: &MonitorOutput,
        exceedance: f32,
        action: TriggerAction,
    ) {
        let t = st.tick;
        st.record.triggers.push(TriggerRecord {
            tick: t,
            risk: out.risk,
            threshold: out.threshold,
            exceedance,
            chunk_position: st.position(t).unwrap_or(0),
            action,
        });
        self.sink.event(&LoopEvent::Trigger {
            tick: t,
            risk: out.risk,
            threshold: out.threshold,
            exceedance,
            action,
        });
    }
}
