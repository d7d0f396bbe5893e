//! `hvs plant`: the simulated TDCR. Position-controlled servos follow the newest command with a
//! first-order lag ([`ServoLag`]); actuator noise and impacts are added as in the lockstep
//! simulator ([`LockstepPlant`], clocked by plant cycles); the pose is published at
//! `plant.rate_hz`. Commands that are not finite or outside the tendon limits are refused (the
//! servos keep their last setpoint), and so is a command older than `command_max_age_ms` (the
//! plant holds and flags it in its state until a fresh one comes, e.g. from a new `control`).

use std::path::Path;

use super::fault_log::{write_through, FaultLog, FaultLogFile};
use super::ports::{topic, CommandInput, CommandMsg, PlantStateMsg};
use super::runner::{self, Flow, Schedule};
use super::task::{Clock, Monotonic, Task};
use super::{RuntimeError, RuntimeSetup};
use crate::config::{ms_to_ns, period_ns};
use crate::core::command_watchdog::{CommandFreshness, CommandWatchdog};
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::plant::{Impact, LockstepPlant, ServoLag};

/// Plant cycles between two attempts to open the command blackboard before control created it.
const COMMAND_BOARD_RETRY_CYCLES: u64 = 50;

/// The plant as a task: each cycle takes the newest command and returns the pose to publish.
pub struct PlantTask {
    robot: Tdcr,
    servos: ServoLag,
    disturbances: LockstepPlant,
    impacts: Vec<Impact>,
    watchdog: CommandWatchdog,
    setpoint: TendonMm,
    /// The newest command the servos took (its cycle), and when.
    taken: (u64, u64),
    last_command_cycle: u64,
    cycles: u64,
    refused: u64,
    last_impact_ns: Option<u64>,
}

/// What one plant cycle gives: the state to publish, and whether to let go of the command
/// board (its command went stale: see [`CommandInput::release`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantStep {
    pub state: PlantStateMsg,
    pub release_board: bool,
}

impl PlantTask {
    pub fn new(rt_cfg: &RuntimeSetup) -> Self {
        let robot = Tdcr::from(&rt_cfg.config.robot);
        let pc = &rt_cfg.rt.plant;
        let start = TendonMm::from(pc.start_q_mm);
        let impacts = pc.impacts_by_cycle();
        Self {
            servos: ServoLag::new(
                start,
                pc.servo_time_constant_ms * 1e6,
                period_ns(pc.rate_hz),
            ),
            disturbances: LockstepPlant::new(
                pc.actuator_noise_sigma_mm,
                &impacts,
                robot.tendon_limit_mm,
                pc.noise_seed,
            ),
            impacts,
            robot,
            watchdog: CommandWatchdog::new(ms_to_ns(rt_cfg.rt.command_max_age_ms)),
            setpoint: start,
            taken: (0, 0),
            last_command_cycle: 0,
            cycles: 0,
            refused: 0,
            last_impact_ns: None,
        }
    }

    /// A new command is taken if it is fresh, new and within the tendon limits.
    fn take(&mut self, command: Option<CommandMsg>, freshness: CommandFreshness, now_ns: u64) {
        let Some(c) = command.filter(|_| freshness == CommandFreshness::Fresh) else {
            return;
        };
        if c.cycle == self.last_command_cycle {
            return;
        }
        self.last_command_cycle = c.cycle;
        let q = TendonMm::from(c.q_mm);
        if self.robot.within_limits(&q) {
            self.setpoint = q;
            self.taken = (c.cycle, now_ns);
        } else {
            self.refused += 1;
        }
    }

    /// What the plant did: cycles run, disturbances applied, bad commands seen.
    pub fn report(&self, command_max_age_ms: f64) -> PlantReport {
        if self.refused > 0 {
            tracing::warn!("plant: refused {} invalid command(s)", self.refused);
        }
        let stale = self.watchdog.stale_events;
        if stale > 0 {
            tracing::warn!(
                "plant: the command went stale {stale} time(s) (older than {command_max_age_ms} ms): held",
            );
        }
        PlantReport {
            cycles: self.cycles,
            log: self.fault_log(),
        }
    }

    /// The impacts applied so far.
    fn impacts_applied(&self) -> u64 {
        let cycles = self.cycles;
        (self.impacts.iter())
            .filter(|i| u64::from(i.iteration) <= cycles)
            .count() as u64
    }

    /// The impacts applied, stale commands held and commands refused so far (what the fault
    /// log's file is rewritten on).
    pub fn fault_count(&self) -> u64 {
        self.impacts_applied() + self.watchdog.stale_events + self.refused
    }

    /// The log so far.
    pub fn fault_log(&self) -> FaultLog {
        let mut log = FaultLog::new("plant");
        log.last_hit_ns = self.last_impact_ns;
        let impacts = self.impacts_applied();
        if impacts > 0 {
            log.injected.insert("impact".into(), impacts);
        }
        log.detect("stale_commands_held", self.watchdog.stale_events);
        log.detect("commands_refused", self.refused);
        log
    }
}

impl Task for PlantTask {
    /// The newest command on the board (None before control ever wrote one).
    type Input<'i> = Option<CommandMsg>;
    type Output = PlantStep;

    fn process(&mut self, clock: &impl Clock, command: Option<CommandMsg>) -> PlantStep {
        let freshness = self.watchdog.check(clock.now_ns(), command.map(|c| c.t_ns));
        self.take(command, freshness, clock.now_ns());
        let q = self.servos.step(&self.setpoint);
        self.cycles += 1;
        let cycle = u32::try_from(self.cycles).unwrap_or(u32::MAX);
        let pose = self.disturbances.pose(&q, cycle);
        if self.impacts.iter().any(|i| i.iteration == cycle) {
            self.last_impact_ns = Some(clock.now_ns());
        }
        let state = PlantStateMsg {
            t_ns: clock.now_ns(),
            q_mm: pose.q_mm.into(),
            q_rest_mm: pose.q_rest_mm.into(),
            q_servo_mm: q.into(),
            command_cycle: self.taken.0,
            t_command_taken_ns: self.taken.1,
            command_stale: u32::from(freshness == CommandFreshness::Stale),
            stale_events: self.watchdog.stale_events as u32,
            refused_commands: self.refused,
        };
        PlantStep {
            state,
            // The setpoint stays until a fresh command comes.
            release_board: freshness == CommandFreshness::Stale,
        }
    }
}

/// Runs the plant for `max_cycles` (or until SIGINT/SIGTERM); returns the cycles run and what
/// it injected and saw (written through to `fault_log`, if given).
pub fn plant(
    rt_cfg: &RuntimeSetup,
    max_cycles: Option<u64>,
    fault_log: Option<&Path>,
) -> Result<PlantReport, RuntimeError> {
    let mut log_file = FaultLogFile::at(fault_log);
    let (ports, _) = rt_cfg.join()?;
    let publ = ports.publisher(topic::PLANT)?;
    // The command blackboard appears when the control process starts; until then (and if it
    // never does) the servos hold the start pose.
    let mut input = CommandInput::new(COMMAND_BOARD_RETRY_CYCLES);
    let mut task = PlantTask::new(rt_cfg);
    let schedule = Schedule::every(period_ns(rt_cfg.rt.plant.rate_hz));
    runner::periodic(schedule, max_cycles, |tick| {
        let step = task.process(&Monotonic, input.poll(&ports, tick.cycle));
        if step.release_board {
            input.release();
        }
        publ.send(step.state)?;
        write_through(&mut log_file, task.fault_count(), || task.fault_log());
        Ok::<_, RuntimeError>(Flow::Continue)
    })?;
    let report = task.report(rt_cfg.rt.command_max_age_ms);
    if let Some(f) = log_file.as_mut() {
        f.write(&report.log)?;
    }
    Ok(report)
}

/// What a plant process did: cycles run, disturbances applied, bad commands seen.
#[derive(Debug, Clone)]
pub struct PlantReport {
    pub cycles: u64,
    pub log: FaultLog,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::task::SimClock;

    fn rt_cfg() -> RuntimeSetup {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config");
        RuntimeSetup::load(&dir.join("rt.toml")).expect("rt.toml loads")
    }

    fn command(cycle: u64, t_ns: u64, q_mm: [f64; 2]) -> Option<CommandMsg> {
        Some(CommandMsg { cycle, t_ns, q_mm })
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn the_servos_follow_a_fresh_command_and_hold_a_stale_or_invalid_one() {
        let cfg = rt_cfg();
        let mut task = PlantTask::new(&cfg);
        let start = cfg.rt.plant.start_q_mm;
        let clock = SimClock::at(1_000 * MS);
        // Fresh: taken, the servos move towards it with their lag.
        let step = task.process(&clock, command(1, clock.peek(), [0.0, 0.0]));
        assert!(!step.release_board);
        assert_eq!(step.state.command_cycle, 1);
        assert_eq!(step.state.t_command_taken_ns, clock.peek());
        assert!(step.state.q_servo_mm[0].abs() < start[0].abs());
        // After ten time constants the servos are there.
        let tau_ms = cfg.rt.plant.servo_time_constant_ms as u64;
        for k in 0..10 * tau_ms {
            clock.advance(MS);
            task.process(&clock, command(2 + k, clock.peek(), [0.0, 0.0]));
        }
        let settled = task.process(&clock, command(99_999, clock.peek(), [0.0, 0.0]));
        assert!(settled.state.q_servo_mm.iter().all(|q| q.abs() < 1e-3));
        // Beyond the tendon limit: refused, the setpoint stays.
        let wild = 2.0 * cfg.config.robot.tendon_limit_mm;
        let refused = task.process(&clock, command(100_000, clock.peek(), [wild, 0.0]));
        assert_eq!(refused.state.refused_commands, 1);
        assert!(refused.state.q_servo_mm[0].abs() < 1e-3);
        // The same command, older than command_max_age_ms: stale, held, the board released.
        let written = clock.peek();
        clock.advance(ms_to_ns(cfg.rt.command_max_age_ms) + MS);
        let stale = task.process(&clock, command(100_001, written, [1.0, 1.0]));
        assert!(stale.release_board);
        assert_eq!(
            (stale.state.command_stale, stale.state.stale_events),
            (1, 1)
        );
        assert!(stale.state.q_servo_mm[0].abs() < 1e-3, "held");
        // A fresh one again: followed, one stale event on record.
        let fresh = task.process(&clock, command(100_002, clock.peek(), [1.0, 1.0]));
        assert_eq!(
            (fresh.state.command_stale, fresh.state.stale_events),
            (0, 1)
        );
        assert!(fresh.state.q_servo_mm[0] > 0.0);
        let report = task.report(cfg.rt.command_max_age_ms);
        assert_eq!(report.log.detected["stale_commands_held"], 1);
        assert_eq!(report.log.detected["commands_refused"], 1);
    }

    #[test]
    fn impacts_land_at_their_cycle_and_the_log_names_the_last_one() {
        let mut cfg = rt_cfg();
        cfg.rt.plant.impacts = vec![crate::config::TimedImpact {
            at_s: 0.005,
            displacement_mm: [1.0, -0.5],
        }];
        let mut task = PlantTask::new(&cfg);
        let clock = SimClock::at(0);
        let start = cfg.rt.plant.start_q_mm;
        let mut poses = Vec::new();
        for _ in 0..10 {
            clock.advance(MS);
            poses.push(task.process(&clock, None).state);
        }
        let at = task.impacts[0].iteration as usize; // 1-based plant cycle
        assert!(at > 1 && at <= 10, "impact at cycle {at}");
        assert_eq!(poses[at - 2].q_rest_mm, start, "before the impact");
        let hit = poses[at - 1].q_rest_mm;
        assert!((hit[0] - start[0] - 1.0).abs() < 1e-9 && (hit[1] - start[1] + 0.5).abs() < 1e-9);
        let report = task.report(cfg.rt.command_max_age_ms);
        assert_eq!(report.log.injected["impact"], 1);
        assert_eq!(report.log.last_hit_ns, Some(at as u64 * MS));
    }
}
