//! `hvs control`: the real-time loop. RT set-up (mlockall, SCHED_FIFO, affinity), then every
//! period an absolute wake-up ([`runner::periodic`]) and one cycle of the control task
//! ([`ControlCycle`], the core's control task and the loop's bookkeeping) under the monotonic
//! clock. The shell here opens the ports, hands the task what they received and writes out what
//! it gives: the command in place on the command blackboard, the telemetry through a lock-free
//! ring to a publisher thread. A cycle allocates nothing (tests/it/zero_alloc.rs).

mod cycle;
mod record_writer;
mod telemetry_thread;

use std::time::Duration;

pub use self::cycle::{CommandSink, ControlCycle, Wake, HISTOGRAM_RANGE_US, LATE_CYCLES_KEPT};
use self::telemetry_thread::TelemetryThread;
use super::ports::{
    self, topic, CommandMsg, CommandWriter, EstimateMsg, PlantStateMsg, ServoStateMsg, TelemetryMsg,
};
use super::rt;
use super::runner::{self, Flow, Schedule, Until};
use super::task::{Monotonic, Task};
use super::{RuntimeError, RuntimeSetup};
use crate::config::{ms_to_ns, period_ns, Method, TELEMETRY_RING};
use crate::core::control::{ActuatorGuard, ControlTiming};
use crate::core::control_record::TaskSetup;
use crate::core::kinematics::TendonMm;
pub use crate::io::report::runtime::{LateCycle, LoopTiming};

/// How long the control process waits for the plant's first state to start from (else rt.toml's
/// start pose).
const PLANT_STATE_WAIT: Duration = Duration::from_millis(500);

impl CommandSink for CommandWriter {
    fn write(&mut self, command: CommandMsg) {
        CommandWriter::write(self, command);
    }
}

/// The control process: its ports, the telemetry ring and thread, and the task. Everything is
/// allocated up front; [`ControlLoop::cycle`] allocates nothing.
pub struct ControlLoop {
    _instance: ports::Instance,
    /// SIGINT/SIGTERM arrived before the first cycle.
    stop_requested: bool,
    sub_ibvs: ports::Sub<EstimateMsg>,
    sub_dlbvs: ports::Sub<EstimateMsg>,
    /// The servo bridge's measurements, when the actuator is a servo bus.
    sub_servo: ports::Sub<ServoStateMsg>,
    /// The simulated plant's servo readback (its guard's measurement when actuator = sim).
    sub_plant: ports::Sub<PlantStateMsg>,
    command: CommandWriter,
    telemetry: heapless::spsc::Producer<'static, TelemetryMsg, TELEMETRY_RING>,
    /// Decisions the ring could not take (the publisher thread fell behind).
    pub telemetry_dropped: u64,
    _telemetry_thread: TelemetryThread,
    pub task: ControlCycle,
    /// What the task was built from (for a record).
    setup: TaskSetup,
    schedule: Schedule,
}

/// How long a new control waits, beyond the actuator side's command age, for a board held by a
/// dead writer to be released.
const BOARD_RELEASE_WAIT: Duration = Duration::from_secs(2);

/// The plant's newest rest pose within `PLANT_STATE_WAIT`, else `fallback`.
fn start_pose(
    sub: &ports::Sub<PlantStateMsg>,
    fallback: TendonMm,
) -> Result<TendonMm, RuntimeError> {
    let t_wait = rt::monotonic_ns();
    while rt::monotonic_ns() - t_wait < PLANT_STATE_WAIT.as_nanos() as u64 {
        if let Some(s) = sub.receive()? {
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
    rt_cfg: &RuntimeSetup,
    initial: CommandMsg,
) -> Result<(CommandWriter, Option<CommandMsg>), RuntimeError> {
    let (instance, _) = rt_cfg.join()?;
    let wait_ns = ms_to_ns(rt_cfg.rt.command_max_age_ms) + BOARD_RELEASE_WAIT.as_nanos() as u64;
    let t0 = rt::monotonic_ns();
    loop {
        match CommandWriter::open_or_create(&instance, initial) {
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
    pub fn new(rt_cfg: &RuntimeSetup, method: Method) -> Result<Self, RuntimeError> {
        let timing = ControlTiming {
            frame_period_ns: period_ns(rt_cfg.rt.camera_fps),
            deadline_ns: ms_to_ns(rt_cfg.rt.estimate_deadline_ms),
        };
        let (instance, _) = rt_cfg.join()?;
        let sub_ibvs = instance.subscriber(topic::ESTIMATE_IBVS)?;
        let sub_dlbvs = instance.subscriber(topic::ESTIMATE_DLBVS)?;
        let sub_plant = instance.subscriber(topic::PLANT)?;
        let pose = start_pose(&sub_plant, TendonMm::from(rt_cfg.rt.plant.start_q_mm))?;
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
        let thread = telemetry_thread::spawn(
            rt_cfg.rt.instance.clone(),
            rt_cfg.rt.telemetry_depth,
            consumer,
            rt_cfg.rt.control.cpu,
        )?;
        let sub_servo = instance.subscriber(topic::SERVO_STATE)?;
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
        let _ = sub_ibvs.receive();
        let _ = sub_dlbvs.receive();
        let _ = sub_servo.receive();
        let _ = sub_plant.receive();
        command.write(CommandMsg {
            t_ns: rt::monotonic_ns(),
            ..initial
        });
        let period_ns = period_ns(rt_cfg.rt.control_rate_hz);
        Ok(Self {
            sub_ibvs,
            sub_dlbvs,
            sub_servo,
            sub_plant,
            command,
            telemetry: producer,
            telemetry_dropped: 0,
            _telemetry_thread: thread,
            _instance: instance,
            stop_requested,
            task: ControlCycle::new(setup.task(), rt_cfg.rt.actuator, period_ns),
            setup,
            schedule: Schedule {
                period_ns,
                spin_ns: u64::from(rt_cfg.rt.control.spin_us) * 1_000,
                phase_ns: rt_cfg.rt.control.phase_us.map(|us| u64::from(us) * 1_000),
            },
        })
    }

    /// Records the task's inputs and outputs into a new `parent/control-N` from the next cycle
    /// on (`hvs replay` re-runs them).
    pub fn with_record(
        mut self,
        parent: &std::path::Path,
        rt_cfg: &RuntimeSetup,
        method: Method,
    ) -> Result<Self, RuntimeError> {
        let info = record_writer::RecordInfo {
            method: method.name().to_string(),
            setup: self.setup,
            rt_config: rt_cfg.file.clone(),
            inputs: 0,
            cycles: 0,
            dropped_events: 0,
            complete: false,
        };
        self.task.record = Some(record_writer::start(parent, info, rt_cfg.rt.control.cpu)?);
        Ok(self)
    }

    /// Whether SIGINT/SIGTERM came while the loop was being set up.
    pub fn stop_requested(&self) -> bool {
        self.stop_requested
    }

    /// Hands the task every estimate and measurement received since the last cycle.
    fn receive(&mut self, now_ns: u64) -> Result<(), RuntimeError> {
        for sub in [&self.sub_ibvs, &self.sub_dlbvs] {
            while let Some(s) = sub.receive()? {
                self.task.offer(s.payload(), now_ns);
            }
        }
        while let Some(s) = self.sub_servo.receive()? {
            self.task.observe_servo(*s.payload());
        }
        while let Some(p) = self.sub_plant.receive()? {
            self.task.observe_plant(p.payload());
        }
        Ok(())
    }

    /// One cycle woken at `woke_ns`, `late_ns` after its scheduled time: what the ports
    /// received to the task, its command to the board, its telemetry to the ring.
    pub fn cycle(&mut self, woke_ns: u64, late_ns: u64) -> Result<(), RuntimeError> {
        self.receive(woke_ns)?;
        let wake = Wake { woke_ns, late_ns };
        let telemetry = self.task.process(
            &Monotonic,
            (wake, &mut self.command as &mut dyn CommandSink),
        );
        if let Some(msg) = telemetry {
            if self.telemetry.enqueue(msg).is_err() {
                self.telemetry_dropped += 1;
            }
        }
        Ok(())
    }

    /// The periodic loop on rt.toml's `[control]` schedule until `until` or SIGINT/SIGTERM.
    pub fn run(&mut self, until: impl Into<Until>) -> Result<(), RuntimeError> {
        if self.stop_requested {
            return Ok(());
        }
        runner::periodic(self.schedule, until, |tick| {
            self.cycle(tick.woke_ns, tick.late_ns)?;
            Ok::<_, RuntimeError>(Flow::Continue)
        })?;
        Ok(())
    }

    /// The loop's timing so far.
    pub fn timing(&self, status: &rt::RtStatus) -> LoopTiming {
        self.task.timing(
            status.describe(),
            status.fifo_priority,
            self.telemetry_dropped,
        )
    }
}

/// `hvs control`: runs the loop for `max_cycles` (or until SIGINT/SIGTERM) on the scheduling of
/// rt.toml's `[control]`; returns its timing.
pub fn control(
    rt_cfg: &RuntimeSetup,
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
    lp.run(max_cycles)?;
    Ok(lp.timing(&status))
}
