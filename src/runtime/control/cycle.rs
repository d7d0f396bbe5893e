//! The control process's logic as a task, with nothing of iceoryx2 in it: the core's
//! [`ControlTask`] (Algorithm 1, the freshness arbiter, the deadline, the interpolation) and the
//! loop's own bookkeeping (wake-up and compute histograms, overruns, the command -> actuator
//! figure, the telemetry of each decision). Its shell ([`super::ControlLoop`]) hands it what
//! the ports received and writes out what a cycle gives. A cycle allocates nothing.

use super::record_writer::{self, note, Event};
use crate::config::Actuator;
use crate::core::control::{ControlTask, Decided, Measured};
use crate::core::control_record::Input;
use crate::core::histogram::{Histogram, LatencySummary};
use crate::core::kinematics::TendonMm;
use crate::io::report::runtime::{LateCycle, LoopTiming};
use crate::runtime::ports::{
    CommandMsg, EstimateMsg, PlantStateMsg, ServoStateMsg, TelemetryMsg, ACTUATION_UNKNOWN,
};
use crate::runtime::task::{Clock, Task};

/// Late cycles whose index and latency the control loop keeps (in preallocated space).
pub const LATE_CYCLES_KEPT: usize = 1024;

/// Histogram range of the loop's latency figures (larger values are counted as overflow).
/// Latency histograms cover 0..100 ms in 1 us bins (cyclictest is run with the same `-h`).
pub const HISTOGRAM_RANGE_US: usize = 100_000;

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

/// One control cycle's activation: when it woke and how late.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    pub woke_ns: u64,
    pub late_ns: u64,
}

/// Where a cycle's command goes (the command blackboard, written in place).
pub trait CommandSink {
    fn write(&mut self, command: CommandMsg);
}

/// The control process's task.
pub struct ControlCycle {
    task: ControlTask,
    /// Which side's readback the actuator guard measures by.
    measured_by: Actuator,
    /// The servo bridge's newest state (its readback and holding flag go into the telemetry).
    servo: Option<ServoStateMsg>,
    actuation: Actuation,
    /// The record being written, if any (its ring only enqueues).
    pub(super) record: Option<record_writer::Recorder>,
    period_ns: u64,
    /// Wake-up latency of every cycle (the figure cyclictest measures) and compute time.
    pub wake: Histogram,
    compute: Histogram,
    overruns: u64,
    late_at: heapless::Vec<LateCycle, LATE_CYCLES_KEPT>,
    bad: u64,
    cycles: u64,
    decisions: u64,
}

impl ControlCycle {
    pub fn new(task: ControlTask, measured_by: Actuator, period_ns: u64) -> Self {
        Self {
            task,
            measured_by,
            servo: None,
            actuation: Actuation::new(),
            record: None,
            period_ns,
            wake: Histogram::new(HISTOGRAM_RANGE_US),
            compute: Histogram::new(HISTOGRAM_RANGE_US),
            overruns: 0,
            late_at: heapless::Vec::new(),
            bad: 0,
            cycles: 0,
            decisions: 0,
        }
    }

    /// An estimate received at `now_ns`; one that does not decode (unknown method) is counted.
    pub fn offer(&mut self, msg: &EstimateMsg, now_ns: u64) {
        match crate::core::hybrid::Estimate::try_from(msg) {
            Ok(estimate) => {
                note(
                    &mut self.record,
                    Event::In(Input::Estimate { estimate, now_ns }),
                );
                self.task.offer(estimate, now_ns);
            }
            Err(_) => self.bad += 1,
        }
    }

    /// The servo bridge's state: the guard's measurement when the actuator is the servo bus.
    pub fn observe_servo(&mut self, s: ServoStateMsg) {
        self.servo = Some(s);
        if self.measured_by == Actuator::Dynamixel {
            self.actuation
                .observe(s.command_cycle, s.t_command_written_ns);
            self.measure(Measured {
                q_mm: TendonMm::from(s.q_mm),
                t_ns: s.t_ns,
            });
        }
    }

    /// The simulated plant's state: the guard's measurement when the actuator is simulated.
    pub fn observe_plant(&mut self, p: &PlantStateMsg) {
        if self.measured_by == Actuator::Sim {
            self.actuation
                .observe(p.command_cycle, p.t_command_taken_ns);
            self.measure(Measured {
                q_mm: TendonMm::from(p.q_servo_mm),
                t_ns: p.t_ns,
            });
        }
    }

    fn measure(&mut self, m: Measured) {
        note(&mut self.record, Event::In(Input::Measured(m)));
        self.task.observe(m);
    }

    fn record_wake(&mut self, w: Wake) {
        self.wake.record_ns(w.late_ns);
        if w.late_ns > self.period_ns {
            self.overruns += 1;
            // Full after LATE_CYCLES_KEPT: the count goes on, the list stops.
            let _ = self.late_at.push(LateCycle {
                cycle: self.cycles,
                target_ns: w.woke_ns.saturating_sub(w.late_ns),
                latency_ns: w.late_ns,
            });
        }
    }

    /// The telemetry of one decision, its command written at `t_command_ns`.
    fn telemetry_of(
        &self,
        d: &Decided,
        w: Wake,
        t_command_ns: u64,
        prev_actuator_ns: u64,
    ) -> TelemetryMsg {
        let applied = d.decision.applied;
        TelemetryMsg {
            seq: self.decisions,
            t_ns: w.woke_ns,
            frame_seq: applied.map_or(0, |e| e.frame_seq),
            t_capture_ns: applied.map_or(0, |e| e.t_capture_ns),
            t_published_ns: applied.map_or(0, |e| e.t_published_ns),
            t_received_ns: applied.map_or(0, |e| e.t_received_ns),
            t_estimate_done_ns: applied.map_or(0, |e| e.t_done_ns),
            t_command_ns,
            prev_actuator_ns,
            overruns: self.overruns,
            q_before_mm: d.setpoint_before_mm.into(),
            dq_mm: (d.decision.q_mm - d.setpoint_before_mm).into(),
            // When holding, the SAD of the newest frame seen (NaN before any).
            sad: applied.or(self.task.newest()).map_or(f64::NAN, |e| e.sad),
            total_misses: self.task.arbiter().total_misses(),
            wake_latency_ns: w.late_ns,
            cycle_time_ns: t_command_ns.saturating_sub(w.woke_ns),
            q_measured_mm: self.servo.map_or([f64::NAN; 2], |s| s.q_mm),
            noise_sigma_mm: d.decision.bands.sigma_mm,
            band_factor: d.decision.bands.factor,
            features_found: applied.map_or(0, |e| u8::from(e.features_found)),
            preferred: d.decision.preferred as u8,
            applied: applied.map_or(0, |e| e.method as u8),
            reason: d.decision.reason.code(),
            servo_holding: self.servo.map_or(0, |s| s.holding),
            _reserved: [0; 3],
        }
    }

    /// The loop's timing so far.
    pub fn timing(
        &self,
        rt_status: String,
        sched_fifo_priority: Option<i32>,
        telemetry_dropped: u64,
    ) -> LoopTiming {
        LoopTiming {
            cycles: self.cycles,
            decisions: self.decisions,
            period_ns: self.period_ns,
            overruns: self.overruns,
            late_cycles_at: self.late_at.to_vec(),
            wake_latency_us: LatencySummary::of(&self.wake),
            cycle_time_us: LatencySummary::of(&self.compute),
            rt_status,
            sched_fifo_priority,
            bad_estimates: self.bad,
            late_estimates: self.task.late_estimates(),
            future_estimates: self.task.future_estimates(),
            guard_stops: self.task.guard_stops(),
            telemetry_dropped,
        }
    }
}

impl Task for ControlCycle {
    /// When the cycle woke (the task's time for the whole cycle) and where its command goes.
    type Input<'i> = (Wake, &'i mut dyn CommandSink);
    /// The decision's telemetry, when the cycle decided.
    type Output = Option<TelemetryMsg>;

    /// One cycle: the command is written, then the clock read gives its time (the decide stage
    /// ends there), and the compute time runs to the clock's reading after that.
    fn process(&mut self, clock: &impl Clock, (w, sink): Self::Input<'_>) -> Option<TelemetryMsg> {
        self.record_wake(w);
        note(
            &mut self.record,
            Event::In(Input::Cycle { now_ns: w.woke_ns }),
        );
        let out = self.task.cycle(w.woke_ns);
        let cycle = self.cycles + 1;
        note(&mut self.record, Event::Out { cycle, out });
        sink.write(CommandMsg {
            cycle,
            t_ns: w.woke_ns,
            q_mm: out.command_mm.into(),
        });
        let telemetry = out.decided.map(|d| {
            let t_command_ns = clock.now_ns();
            self.decisions += 1;
            let prev_actuator_ns = self.actuation.decided(cycle, t_command_ns);
            self.telemetry_of(&d, w, t_command_ns, prev_actuator_ns)
        });
        self.compute
            .record_ns(clock.now_ns().saturating_sub(w.woke_ns));
        self.cycles += 1;
        telemetry
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Method;
    use crate::core::hybrid::{Estimate, MethodId};
    use crate::runtime::task::SimClock;
    use crate::runtime::RuntimeSetup;

    const MS: u64 = 1_000_000;

    /// The commands a cycle wrote.
    #[derive(Default)]
    struct Board(Vec<CommandMsg>);

    impl CommandSink for Board {
        fn write(&mut self, c: CommandMsg) {
            self.0.push(c);
        }
    }

    fn control_cycle() -> ControlCycle {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config");
        let cfg = RuntimeSetup::load(&dir.join("rt.toml")).expect("rt.toml loads");
        let timing = crate::core::control::ControlTiming {
            frame_period_ns: 33 * MS,
            deadline_ns: 30 * MS,
        };
        let task = ControlTask::new(
            cfg.config.arbiter_config(Method::Hvs),
            timing,
            TendonMm::from(cfg.rt.plant.start_q_mm),
        );
        ControlCycle::new(task, Actuator::Sim, MS)
    }

    fn ibvs(seq: u64, t_capture_ns: u64, dq_mm: [f64; 2]) -> EstimateMsg {
        EstimateMsg::from(&Estimate {
            method: MethodId::Ibvs,
            epoch: 1,
            frame_seq: seq,
            t_capture_ns,
            t_published_ns: t_capture_ns + MS,
            t_received_ns: t_capture_ns + 2 * MS,
            t_done_ns: t_capture_ns + 4 * MS,
            unit_step_mm: dq_mm,
            dq_mm,
            sad: 0.01,
            features_found: true,
            valid: true,
        })
    }

    #[test]
    fn a_decision_writes_its_command_then_stamps_its_telemetry_from_the_clock() {
        let mut c = control_cycle();
        let mut board = Board::default();
        let clock = SimClock::ticking(10 * MS, 10_000);
        c.offer(&ibvs(1, 0, [-0.2, 0.1]), 5 * MS);
        let w = Wake {
            woke_ns: 10 * MS,
            late_ns: 3_000,
        };
        let t = c.process(&clock, (w, &mut board)).expect("decided");
        assert_eq!(board.0.len(), 1, "a command every cycle");
        assert_eq!((board.0[0].cycle, board.0[0].t_ns), (1, 10 * MS));
        assert_eq!((t.seq, t.frame_seq, t.t_capture_ns), (1, 1, 0));
        assert_eq!(t.t_estimate_done_ns, 4 * MS);
        // The step applied: the setpoint after less the one before (rounding apart).
        let start = [10.0, -8.0];
        assert_eq!(t.q_before_mm, start, "rt.toml's start");
        assert!((t.dq_mm[0] + 0.2).abs() < 1e-12 && (t.dq_mm[1] - 0.1).abs() < 1e-12);
        // The command's time is the clock's first reading in the cycle, after the write.
        assert_eq!(t.t_command_ns, 10 * MS);
        assert_eq!((t.wake_latency_ns, t.cycle_time_ns), (3_000, 0));
        assert_eq!(t.prev_actuator_ns, ACTUATION_UNKNOWN, "no decision before");
        assert_eq!(t.applied, MethodId::Ibvs as u8);
        // The plant takes the command 2 ms later: the next decision reports it.
        c.observe_plant(&PlantStateMsg {
            t_ns: 12 * MS,
            command_cycle: 1,
            t_command_taken_ns: 12 * MS,
            q_servo_mm: c.task.setpoint_mm().into(),
            ..PlantStateMsg::default()
        });
        c.offer(&ibvs(2, 33 * MS, [-0.1, 0.05]), 38 * MS);
        let clock = SimClock::at(43 * MS);
        let w = Wake {
            woke_ns: 43 * MS,
            late_ns: 0,
        };
        let t = c.process(&clock, (w, &mut board)).expect("decided");
        assert_eq!((t.seq, t.frame_seq), (2, 2));
        assert_eq!(t.prev_actuator_ns, 2 * MS);
    }

    #[test]
    fn late_wake_ups_bad_estimates_and_quiet_cycles_are_counted() {
        let mut c = control_cycle();
        let mut board = Board::default();
        let clock = SimClock::at(0);
        // No estimate: a command, no decision.
        let quiet = Wake {
            woke_ns: MS,
            late_ns: 10_000,
        };
        assert!(c.process(&clock, (quiet, &mut board)).is_none());
        // Woken two periods late: an overrun, its slot kept.
        let late = Wake {
            woke_ns: 5 * MS,
            late_ns: 2 * MS,
        };
        assert!(c.process(&clock, (late, &mut board)).is_none());
        // An estimate of an unknown method does not decode: counted, never offered.
        let mut bad = ibvs(1, 0, [0.0; 2]);
        bad.method = 9;
        c.offer(&bad, 5 * MS);
        let timing = c.timing(String::new(), None, 0);
        assert_eq!(
            (timing.cycles, timing.decisions, timing.overruns),
            (2, 0, 1)
        );
        assert_eq!(timing.bad_estimates, 1);
        assert_eq!(
            timing.late_cycles_at,
            [LateCycle {
                cycle: 1,
                target_ns: 3 * MS,
                latency_ns: 2 * MS
            }]
        );
        assert_eq!(board.0.len(), 2);
        assert!(board.0.iter().all(|b| b.q_mm == board.0[0].q_mm), "holding");
    }
}
