//! `hvs control`: the real-time loop. RT set-up (mlockall, SCHED_FIFO, affinity), then every
//! period an absolute wake-up and one [`ControlLoop::cycle`] of the core's control task under the
//! monotonic clock.

use std::time::Duration;

use super::ports::{
    self, CommandMsg, CommandWriter, EstimateMsg, PlantStateMsg, ServoStateMsg, TelemetryMsg,
    ACTUATION_UNKNOWN,
};
use super::record::{self, note};
use super::rt::{self, Periodic};
use super::telemetry::{self, TelemetryThread};
use super::{Runtime, RuntimeError};
use crate::config::{ms_to_ns, period_ns, Actuator, Method, TELEMETRY_RING};
use crate::core::control::{ActuatorGuard, ControlTask, ControlTiming, Decided, Measured};
use crate::core::control_record::{Input, TaskSetup};
use crate::core::hybrid::Estimate;
use crate::core::kinematics::TendonMm;

/// Late cycles whose index and latency the control loop keeps (in preallocated space).
pub const LATE_CYCLES_KEPT: usize = 1024;

/// Histogram range of the loop's latency figures (larger values are counted as overflow).
/// Latency histograms cover 0..100 ms in 1 us bins (cyclictest is run with the same `-h`).
pub const HISTOGRAM_RANGE_US: usize = 100_000;

/// How long the control process waits for the plant's first state to start from (else rt.toml's
/// start pose).
const PLANT_STATE_WAIT: Duration = Duration::from_millis(500);

/// A cycle woken later than one period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct LateCycle {
    /// Its index among the cycles run.
    pub cycle: u64,
    /// When it was scheduled (CLOCK_MONOTONIC, ns) and how late it woke.
    pub target_ns: u64,
    pub latency_ns: u64,
}

/// Timing of a control-loop run (`control-timing.json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoopTiming {
    pub cycles: u64,
    /// Decisions taken (one telemetry row each): what the recorder reconciles its rows with.
    pub decisions: u64,
    pub period_ns: u64,
    /// Cycles woken later than one period (missed periods were skipped).
    pub overruns: u64,
    /// The first of them ([`LATE_CYCLES_KEPT`]).
    pub late_cycles_at: Vec<LateCycle>,
    pub wake_latency_us: LatencySummary,
    pub cycle_time_us: LatencySummary,
    pub rt_status: String,
    pub sched_fifo_priority: Option<i32>,
    pub bad_estimates: u64,
    /// Estimates that arrived after their frame's deadline (never applied), and those stamped
    /// with a capture time in the future (dropped).
    pub late_estimates: u64,
    pub future_estimates: u64,
    /// Decisions the actuator guard turned into a safe stop (tracking error or stale readback).
    pub guard_stops: u64,
    /// Telemetry samples the ring to the publisher thread could not take.
    pub telemetry_dropped: u64,
}

/// cyclictest-style figures of a histogram (microseconds).
#[derive(Debug, Clone, serde::Serialize)]
pub struct LatencySummary {
    pub min: f64,
    pub mean: f64,
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub overflow: u64,
}

impl LatencySummary {
    pub fn of(h: &rt::Histogram) -> Self {
        Self {
            min: h.min_ns() as f64 / 1e3,
            mean: h.mean_ns() / 1e3,
            p50: h.percentile_us(50.0),
            p99: h.percentile_us(99.0),
            p999: h.percentile_us(99.9),
            max: h.max_ns() as f64 / 1e3,
            overflow: h.overflow(),
        }
    }
}

/// When the actuator side took each decision's command: the command -> actuator stage of the
/// latency (the plant's pick-up, or the servo bridge's SYNC WRITE of the new goals).
#[derive(Debug, Clone, Copy)]
struct Actuation {
    /// The newest decision's command (its cycle and when it was written), until taken.
    pending: Option<(u64, u64)>,
    /// Command -> actuator of the newest decision taken ([`ACTUATION_UNKNOWN`] if not yet).
    newest_ns: u64,
}

impl Actuation {
    const fn new() -> Self {
        Self {
            pending: None,
            newest_ns: ACTUATION_UNKNOWN,
        }
    }

    /// The actuator side reports the newest command it took (a restarted control's numbers
    /// start again: a report from before the command was written is not it).
    fn observe(&mut self, command_cycle: u64, t_taken_ns: u64) {
        if let Some((cycle, t_command_ns)) = self.pending {
            if command_cycle >= cycle && t_taken_ns >= t_command_ns {
                self.newest_ns = t_taken_ns - t_command_ns;
                self.pending = None;
            }
        }
    }

    /// A new decision's command: returns the previous decision's figure.
    fn decided(&mut self, cycle: u64, t_command_ns: u64) -> u64 {
        self.pending = Some((cycle, t_command_ns));
        std::mem::replace(&mut self.newest_ns, ACTUATION_UNKNOWN)
    }
}

/// The control process's loop body with everything it touches allocated up front: ports,
/// control task, histograms, the telemetry ring. [`ControlLoop::cycle`] allocates nothing
/// (tests/zero_alloc.rs): commands are written in place into the command blackboard, telemetry
/// goes through a lock-free ring to a publisher thread.
pub struct ControlLoop {
    _node: ports::IpcNode,
    /// SIGINT/SIGTERM arrived before the first cycle.
    stop_requested: bool,
    sub_ibvs: ports::Subscriber<EstimateMsg>,
    sub_dlbvs: ports::Subscriber<EstimateMsg>,
    /// The servo bridge's measurements, when the actuator is a servo bus.
    sub_servo: ports::Subscriber<ServoStateMsg>,
    servo: Option<ServoStateMsg>,
    /// The simulated plant's servo readback (its guard's measurement when actuator = sim).
    sub_plant: ports::Subscriber<PlantStateMsg>,
    measured_by: Actuator,
    command: CommandWriter,
    actuation: Actuation,
    telemetry: heapless::spsc::Producer<'static, TelemetryMsg, TELEMETRY_RING>,
    /// Decisions the ring could not take (the publisher thread fell behind).
    pub telemetry_dropped: u64,
    _telemetry_thread: TelemetryThread,
    task: ControlTask,
    /// What the task was built from (for a record), and the record being written, if any.
    setup: TaskSetup,
    record: Option<record::Recorder>,
    pub period_ns: u64,
    /// Wake-up phase within the period (rt.toml `control.phase_us`).
    phase_ns: Option<u64>,
    /// Wake-up latency of every cycle (the figure cyclictest measures) and compute time.
    pub wake: rt::Histogram,
    compute: rt::Histogram,
    overruns: u64,
    late_at: heapless::Vec<LateCycle, LATE_CYCLES_KEPT>,
    bad: u64,
    cycles: u64,
    decisions: u64,
}

/// The actuator side's measurement to the task, and to the record if one is written (free
/// function: the caller holds a sample borrowed from another field).
fn measure(task: &mut ControlTask, rec: &mut Option<record::Recorder>, m: Measured) {
    note(rec, record::Event::In(Input::Measured(m)));
    task.observe(m);
}

/// How long a new control waits, beyond the actuator side's command age, for a board held by a
/// dead writer to be released.
const BOARD_RELEASE_WAIT: Duration = Duration::from_secs(2);

/// The plant's newest rest pose within `PLANT_STATE_WAIT`, else `fallback`.
fn start_pose(
    node: &ports::IpcNode,
    rt_cfg: &Runtime,
    fallback: TendonMm,
) -> Result<TendonMm, RuntimeError> {
    let name = rt_cfg.service("plant");
    let sub = ports::subscriber(&ports::latest_only::<PlantStateMsg>(node, &name)?, &name)?;
    let t_wait = rt::monotonic_ns();
    while rt::monotonic_ns() - t_wait < PLANT_STATE_WAIT.as_nanos() as u64 {
        if let Some(s) = ports::receive(&sub, &name)? {
            return Ok(TendonMm::from(s.q_rest_mm));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(fallback)
}

/// Creates the command board, or takes it over from a `control` that died (its last command
/// returned). An entry still held by the dead writer (iceoryx2 #2008) is waited out until the
/// actuator side, seeing the command go stale, releases the board and the service goes away.
fn take_command_board(
    rt_cfg: &Runtime,
    initial: CommandMsg,
) -> Result<(CommandWriter, Option<CommandMsg>), RuntimeError> {
    let (node, _) = ports::node()?;
    let name = rt_cfg.service("command");
    let wait_ns = ms_to_ns(rt_cfg.rt.command_max_age_ms) + BOARD_RELEASE_WAIT.as_nanos() as u64;
    let t0 = rt::monotonic_ns();
    loop {
        match CommandWriter::open_or_create(&node, &name, initial) {
            Err(ports::IpcError::OrphanedBoard { .. }) if rt::monotonic_ns() - t0 < wait_ns => {
                std::thread::sleep(Duration::from_millis(5));
                ports::cleanup_dead_nodes()?;
            }
            r => return Ok(r?),
        }
    }
}

impl ControlLoop {
    /// Opens the services and builds the control task, starting from the plant's newest state
    /// (waits up to 0.5 s for one, else rt.toml's start).
    pub fn new(rt_cfg: &Runtime, method: Method) -> Result<Self, RuntimeError> {
        let timing = ControlTiming {
            frame_period_ns: period_ns(rt_cfg.rt.camera_fps),
            deadline_ns: ms_to_ns(rt_cfg.rt.estimate_deadline_ms),
        };
        let (node, _) = ports::node()?;
        let (ibvs_name, dlbvs_name) = (
            rt_cfg.service("estimate-ibvs"),
            rt_cfg.service("estimate-dlbvs"),
        );
        let est_ibvs = ports::latest_only::<EstimateMsg>(&node, &ibvs_name)?;
        let est_dlbvs = ports::latest_only::<EstimateMsg>(&node, &dlbvs_name)?;
        let pose = start_pose(&node, rt_cfg, TendonMm::from(rt_cfg.rt.plant.start_q_mm))?;
        let initial = CommandMsg {
            cycle: 0,
            t_ns: rt::monotonic_ns(),
            q_mm: pose.into(),
        };
        let (mut command, taken_over) = take_command_board(rt_cfg, initial)?;
        // Taking over from a control that died: go on from its last command (where the actuator
        // side holds), not from the pose the robot has not reached yet.
        let robot = crate::core::kinematics::Tdcr::from(&rt_cfg.config.robot);
        let start = match taken_over.map(|c| TendonMm::from(c.q_mm)) {
            Some(q) if robot.within_limits(&q) => {
                tracing::info!("control: took over the command board at q = {:?} mm", q);
                q
            }
            _ => pose,
        };
        let initial = CommandMsg {
            q_mm: start.into(),
            ..initial
        };
        // One ring per control loop, alive for the process (the producer needs 'static).
        let ring: &'static mut heapless::spsc::Queue<TelemetryMsg, TELEMETRY_RING> =
            Box::leak(Box::new(heapless::spsc::Queue::new()));
        let (producer, consumer) = ring.split();
        let thread = telemetry::spawn(
            rt_cfg.service("telemetry"),
            rt_cfg.rt.telemetry_depth,
            consumer,
            rt_cfg.rt.control.cpu,
        )?;
        let plant_name = rt_cfg.service("plant");
        let sub_plant = ports::subscriber(
            &ports::latest_only::<PlantStateMsg>(&node, &plant_name)?,
            &plant_name,
        )?;
        let sub_ibvs = ports::subscriber(&est_ibvs, &ibvs_name)?;
        let sub_dlbvs = ports::subscriber(&est_dlbvs, &dlbvs_name)?;
        let servo_name = rt_cfg.service("servo-state");
        let sub_servo = ports::subscriber(
            &ports::latest_only::<ServoStateMsg>(&node, &servo_name)?,
            &servo_name,
        )?;
        let setup = TaskSetup {
            arbiter: rt_cfg.config.arbiter_config(method),
            timing,
            guard: ActuatorGuard {
                max_tracking_error_mm: rt_cfg.rt.max_tracking_error_mm,
                max_state_age_ns: rt_cfg.rt.max_actuator_state_age_ms.map(ms_to_ns),
            },
            start_q_mm: start.into(),
        };
        // Warm-up: the first call of each port operation initialises lazily (allocates); do it
        // here, before the loop, so that no cycle allocates. (The stop check initialises
        // iceoryx2's signal handler; a request already pending is kept for the first cycle.)
        let stop_requested = ports::take_stop_request();
        let _ = ports::receive(&sub_ibvs, &ibvs_name);
        let _ = ports::receive(&sub_dlbvs, &dlbvs_name);
        let _ = ports::receive(&sub_servo, &servo_name);
        let _ = ports::receive(&sub_plant, &plant_name);
        command.write(CommandMsg {
            t_ns: rt::monotonic_ns(),
            ..initial
        });
        Ok(Self {
            sub_ibvs,
            sub_dlbvs,
            sub_servo,
            servo: None,
            sub_plant,
            measured_by: rt_cfg.rt.actuator,
            command,
            actuation: Actuation::new(),
            telemetry: producer,
            telemetry_dropped: 0,
            _telemetry_thread: thread,
            _node: node,
            stop_requested,
            task: setup.task(),
            setup,
            record: None,
            period_ns: period_ns(rt_cfg.rt.control_rate_hz),
            phase_ns: rt_cfg.rt.control.phase_us.map(|us| u64::from(us) * 1_000),
            wake: rt::Histogram::new(HISTOGRAM_RANGE_US),
            compute: rt::Histogram::new(HISTOGRAM_RANGE_US),
            overruns: 0,
            late_at: heapless::Vec::new(),
            bad: 0,
            cycles: 0,
            decisions: 0,
        })
    }

    /// Records the task's inputs and outputs into a new `parent/control-N` from the next cycle
    /// on (`hvs replay` re-runs them).
    pub fn with_record(
        mut self,
        parent: &std::path::Path,
        rt_cfg: &Runtime,
        method: Method,
    ) -> Result<Self, RuntimeError> {
        let info = record::RecordInfo {
            method: method.name().to_string(),
            setup: self.setup,
            rt_config: rt_cfg.file.clone(),
            inputs: 0,
            cycles: 0,
            dropped_events: 0,
            complete: false,
        };
        self.record = Some(record::start(parent, info, rt_cfg.rt.control.cpu)?);
        Ok(self)
    }

    fn record_wake(&mut self, woke_ns: u64, latency_ns: u64) {
        self.wake.record_ns(latency_ns);
        if latency_ns > self.period_ns {
            self.overruns += 1;
            // Full after LATE_CYCLES_KEPT: the count goes on, the list stops.
            let _ = self.late_at.push(LateCycle {
                cycle: self.cycles,
                target_ns: woke_ns.saturating_sub(latency_ns),
                latency_ns,
            });
        }
    }

    /// Offers every estimate received since the last cycle to the task.
    fn receive_estimates(&mut self, now_ns: u64) -> Result<(), RuntimeError> {
        for sub in [&self.sub_ibvs, &self.sub_dlbvs] {
            while let Some(s) = ports::receive(sub, "estimates")? {
                match Estimate::try_from(s.payload()) {
                    Ok(e) => {
                        let estimate = Input::Estimate {
                            estimate: e,
                            now_ns,
                        };
                        note(&mut self.record, record::Event::In(estimate));
                        self.task.offer(e, now_ns);
                    }
                    Err(_) => self.bad += 1,
                }
            }
        }
        while let Some(s) = ports::receive(&self.sub_servo, "servo-state")? {
            let s = *s.payload();
            self.servo = Some(s);
            if self.measured_by == Actuator::Dynamixel {
                self.actuation
                    .observe(s.command_cycle, s.t_command_written_ns);
                let m = Measured {
                    q_mm: TendonMm::from(s.q_mm),
                    t_ns: s.t_ns,
                };
                measure(&mut self.task, &mut self.record, m);
            }
        }
        while let Some(p) = ports::receive(&self.sub_plant, "plant")? {
            if self.measured_by == Actuator::Sim {
                let p = p.payload();
                self.actuation
                    .observe(p.command_cycle, p.t_command_taken_ns);
                let m = Measured {
                    q_mm: TendonMm::from(p.q_servo_mm),
                    t_ns: p.t_ns,
                };
                measure(&mut self.task, &mut self.record, m);
            }
        }
        Ok(())
    }

    /// The telemetry of one decision, its command written at `t_command_ns`.
    fn telemetry_of(
        &self,
        d: &Decided,
        woke_ns: u64,
        latency_ns: u64,
        t_command_ns: u64,
        prev_actuator_ns: u64,
    ) -> TelemetryMsg {
        let applied = d.decision.applied;
        TelemetryMsg {
            seq: self.decisions,
            t_ns: woke_ns,
            frame_seq: applied.map_or(0, |e| e.frame_seq),
            t_capture_ns: applied.map_or(0, |e| e.t_capture_ns),
            t_published_ns: applied.map_or(0, |e| e.t_published_ns),
            t_received_ns: applied.map_or(0, |e| e.t_received_ns),
            t_estimate_done_ns: applied.map_or(0, |e| e.t_done_ns),
            t_command_ns,
            prev_actuator_ns,
            overruns: self.overruns,
            q_target_mm: d.decision.q_mm.into(),
            dq_mm: applied.map_or([0.0; 2], |e| e.dq_mm),
            // When holding, the SAD of the newest frame seen (NaN before any).
            sad: applied.or(self.task.newest()).map_or(f64::NAN, |e| e.sad),
            total_misses: self.task.arbiter().total_misses(),
            wake_latency_ns: latency_ns,
            cycle_time_ns: t_command_ns.saturating_sub(woke_ns),
            q_measured_mm: self.servo.map_or([f64::NAN; 2], |s| s.q_mm),
            features_found: applied.map_or(0, |e| u8::from(e.features_found)),
            preferred: d.decision.preferred as u8,
            applied: applied.map_or(0, |e| e.method as u8),
            reason: d.decision.reason.code(),
            servo_holding: self.servo.map_or(0, |s| s.holding),
            _reserved: [0; 3],
        }
    }

    /// One cycle woken at `woke_ns`, `latency_ns` after its scheduled time. Returns false when
    /// SIGINT/SIGTERM asked the process to stop.
    pub fn cycle(&mut self, woke_ns: u64, latency_ns: u64) -> Result<bool, RuntimeError> {
        self.record_wake(woke_ns, latency_ns);
        if self.stop_requested || ports::take_stop_request() {
            self.stop_requested = true;
            return Ok(false);
        }
        self.receive_estimates(woke_ns)?;
        note(
            &mut self.record,
            record::Event::In(Input::Cycle { now_ns: woke_ns }),
        );
        let out = self.task.cycle(woke_ns);
        let command_cycle = self.cycles + 1;
        let recorded = record::Event::Out {
            cycle: command_cycle,
            out,
        };
        note(&mut self.record, recorded);
        self.command.write(CommandMsg {
            cycle: command_cycle,
            t_ns: woke_ns,
            q_mm: out.command_mm.into(),
        });
        if let Some(d) = out.decided {
            let t_command_ns = rt::monotonic_ns();
            self.decisions += 1;
            let prev_actuator_ns = self.actuation.decided(command_cycle, t_command_ns);
            let msg = self.telemetry_of(&d, woke_ns, latency_ns, t_command_ns, prev_actuator_ns);
            if self.telemetry.enqueue(msg).is_err() {
                self.telemetry_dropped += 1;
            }
        }
        self.compute
            .record_ns(rt::monotonic_ns().saturating_sub(woke_ns));
        self.cycles += 1;
        Ok(true)
    }

    /// The periodic loop: an absolute wake-up every period (sleep, then spin the last
    /// `spin_ns`), one [`Self::cycle`] each, while `keep_going(cycles_run, now_ns)` and no stop
    /// request. Missed periods are skipped; the cycle after them counts as late by them.
    pub fn run_periodic(
        &mut self,
        spin_ns: u64,
        mut keep_going: impl FnMut(u64, u64) -> bool,
    ) -> Result<(), RuntimeError> {
        let mut now = rt::monotonic_ns();
        let mut clock = match self.phase_ns {
            Some(phase_ns) => Periodic::aligned(now, self.period_ns, phase_ns),
            None => Periodic::new(now, self.period_ns),
        };
        let mut n = 0u64;
        while keep_going(n, now) {
            let woke = rt::wait_until_ns(clock.next_ns(), spin_ns);
            // Late from the slot it was due at: after a stall inside a cycle the skipped
            // periods count, as the decisions they delayed do.
            if !self.cycle(woke, woke.saturating_sub(clock.due_ns()))? {
                break;
            }
            n += 1;
            // One clock read per cycle serves the schedule and the stop test.
            now = rt::monotonic_ns();
            clock.advance(now);
        }
        Ok(())
    }

    /// The loop's timing so far.
    pub fn timing(&self, status: &rt::RtStatus) -> LoopTiming {
        LoopTiming {
            cycles: self.cycles,
            decisions: self.decisions,
            period_ns: self.period_ns,
            overruns: self.overruns,
            late_cycles_at: self.late_at.to_vec(),
            wake_latency_us: LatencySummary::of(&self.wake),
            cycle_time_us: LatencySummary::of(&self.compute),
            rt_status: status.describe(),
            sched_fifo_priority: status.fifo_priority,
            bad_estimates: self.bad,
            late_estimates: self.task.late_estimates(),
            future_estimates: self.task.future_estimates(),
            guard_stops: self.task.guard_stops(),
            telemetry_dropped: self.telemetry_dropped,
        }
    }
}

/// `hvs control`: runs the loop for `max_cycles` (or until SIGINT/SIGTERM) on the scheduling of
/// rt.toml's `[control]`; returns its timing.
pub fn control(
    rt_cfg: &Runtime,
    method: Method,
    max_cycles: Option<u64>,
    record: Option<&std::path::Path>,
) -> Result<LoopTiming, RuntimeError> {
    // Real-time set-up first (mlockall can take a while): the command board, created by
    // ControlLoop::new, must not go stale before the first cycle (the actuator side would hold).
    let status = rt::setup(&rt_cfg.rt.control);
    super::log_rt_status("control", &status);
    let mut lp = ControlLoop::new(rt_cfg, method)?;
    if let Some(dir) = record {
        lp = lp.with_record(dir, rt_cfg, method)?;
    }
    let spin_ns = u64::from(rt_cfg.rt.control.spin_us) * 1_000;
    lp.run_periodic(spin_ns, |n, _| max_cycles.is_none_or(|m| n < m))?;
    Ok(lp.timing(&status))
}
