//! `hvs plant`: the simulated TDCR. Position-controlled servos follow the newest command with a
//! first-order lag ([`ServoLag`]); actuator noise and impacts are added as in the lockstep
//! simulator ([`LockstepPlant`], clocked by plant cycles); the pose is published at
//! `plant.rate_hz`. Commands that are not finite or outside the tendon limits are refused (the
//! servos keep their last setpoint), and so is a command older than `command_max_age_ms` (the
//! plant holds and flags it in its state until a fresh one comes, e.g. from a new `control`).

use super::fault_log::FaultLog;
use super::ports::{self, CommandInput, PlantStateMsg};
use super::rt::{self, Periodic};
use super::{Runtime, RuntimeError};
use crate::config::{ms_to_ns, period_ns};
use crate::core::command_watchdog::{CommandFreshness, CommandWatchdog};
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::plant::{LockstepPlant, ServoLag};

/// Plant cycles between two attempts to open the command blackboard before control created it.
const COMMAND_BOARD_RETRY_CYCLES: u64 = 50;

/// Runs the plant for `max_cycles` (or until SIGINT/SIGTERM); returns the cycles run and what it injected and saw.
pub fn plant(rt_cfg: &Runtime, max_cycles: Option<u64>) -> Result<PlantReport, RuntimeError> {
    let robot = Tdcr::from(&rt_cfg.config.robot);
    let (node, _) = ports::node()?;
    let state_name = rt_cfg.service("plant");
    let command_name = rt_cfg.service("command");
    let publ = ports::publisher(
        &ports::latest_only::<PlantStateMsg>(&node, &state_name)?,
        &state_name,
    )?;
    // The command blackboard appears when the control process starts; until then (and if it
    // never does) the servos hold the start pose.
    let mut input = CommandInput::new(command_name, COMMAND_BOARD_RETRY_CYCLES);
    let mut last_cycle = 0u64;
    // The newest command the servos took, and when.
    let mut taken = (0u64, 0u64);
    let pc = &rt_cfg.rt.plant;
    let start = TendonMm::from(pc.start_q_mm);
    let mut setpoint = start;
    let period = period_ns(pc.rate_hz);
    let mut servos = ServoLag::new(start, pc.servo_time_constant_ms * 1e6, period);
    let mut disturbances = LockstepPlant::new(
        pc.actuator_noise_sigma_mm,
        &pc.impacts_by_cycle(),
        robot.tendon_limit_mm,
        pc.noise_seed,
    );
    let mut clock = Periodic::new(rt::monotonic_ns(), period);
    let mut cycles = 0u64;
    let mut refused = 0u64;
    let mut watchdog = CommandWatchdog::new(ms_to_ns(rt_cfg.rt.command_max_age_ms));
    let impact_cycles: Vec<u32> = pc.impacts_by_cycle().iter().map(|i| i.iteration).collect();
    let mut last_impact_ns = None;
    while ports::keep_running(&node) && max_cycles.is_none_or(|n| cycles < n) {
        let command = input.poll(&node, cycles);
        let freshness = watchdog.check(rt::monotonic_ns(), command.map(|c| c.t_ns));
        if freshness == CommandFreshness::Stale {
            input.release(); // the setpoint stays until a fresh command comes
        }
        if let Some(c) = command.filter(|_| freshness == CommandFreshness::Fresh) {
            if c.cycle != last_cycle {
                last_cycle = c.cycle;
                let cmd = TendonMm::from(c.q_mm);
                if robot.within_limits(&cmd) {
                    setpoint = cmd;
                    taken = (c.cycle, rt::monotonic_ns());
                } else {
                    refused += 1;
                }
            }
        }
        let q = servos.step(&setpoint);
        let cycle = u32::try_from(cycles + 1).unwrap_or(u32::MAX);
        let pose = disturbances.pose(&q, cycle);
        if impact_cycles.contains(&cycle) {
            last_impact_ns = Some(rt::monotonic_ns());
        }
        let state = PlantStateMsg {
            t_ns: rt::monotonic_ns(),
            q_mm: pose.q_mm.into(),
            q_rest_mm: pose.q_rest_mm.into(),
            q_servo_mm: q.into(),
            command_cycle: taken.0,
            t_command_taken_ns: taken.1,
            command_stale: u32::from(freshness == CommandFreshness::Stale),
            stale_events: watchdog.stale_events as u32,
            refused_commands: refused,
        };
        ports::send(&publ, state, &state_name)?;
        cycles += 1;
        rt::sleep_until_ns(clock.next_ns());
        clock.advance(rt::monotonic_ns());
    }
    if refused > 0 {
        tracing::warn!("plant: refused {refused} invalid command(s)");
    }
    if watchdog.stale_events > 0 {
        tracing::warn!(
            "plant: the command went stale {} time(s) (older than {} ms): held",
            watchdog.stale_events,
            rt_cfg.rt.command_max_age_ms
        );
    }
    let mut log = FaultLog::new("plant");
    log.last_hit_ns = last_impact_ns;
    let impacts = pc
        .impacts_by_cycle()
        .iter()
        .filter(|i| u64::from(i.iteration) <= cycles)
        .count() as u64;
    if impacts > 0 {
        log.injected.insert("impact".into(), impacts);
    }
    log.detect("stale_commands_held", watchdog.stale_events);
    log.detect("commands_refused", refused);
    Ok(PlantReport { cycles, log })
}

/// What a plant process did: cycles run, disturbances applied, bad commands seen.
#[derive(Debug, Clone)]
pub struct PlantReport {
    pub cycles: u64,
    pub log: FaultLog,
}
