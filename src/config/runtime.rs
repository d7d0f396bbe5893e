//! `rt-config/rt.toml` (and `rt-scenario3.toml`): the real-time runtime's rates, deadline,
//! simulated plant and the scheduling of each process.

use std::path::PathBuf;

use serde::Deserialize;

use crate::core::dynamixel::faults::Fault;

use super::{Checker, ConfigError, Validate};

/// Capacity of the ring between the control loop and its telemetry publisher thread (one slot
/// stays free in heapless's SPSC queue); `telemetry_depth` may not exceed it.
pub const TELEMETRY_RING: usize = 1024;

/// `rt-config/rt.toml`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    pub instance: String,
    pub config_dir: PathBuf,
    pub camera_fps: f64,
    pub control_rate_hz: f64,
    /// The target configuration q* (its view is rendered once by each estimator at start-up).
    pub target_q_mm: [f64; 2],
    /// Latest time after a frame's capture at which the controller still waits for Algorithm
    /// 1's choice before it falls back or holds.
    pub estimate_deadline_ms: f64,
    /// Telemetry samples of slack between the control loop and the recorder.
    pub telemetry_depth: usize,
    /// The plant and the servo bridge hold and flag when the newest command is older than this
    /// (control died or hangs); a new `control` takes over from the last command.
    #[serde(default = "default_command_max_age_ms")]
    pub command_max_age_ms: f64,
    /// Control's actuator guard: a safe stop while |command - measured tendons|inf exceeds
    /// this (a plant or servos that do not follow), or while the newest measurement is older
    /// than `max_actuator_state_age_ms`. Absent: not checked.
    #[serde(default)]
    pub max_tracking_error_mm: Option<f64>,
    #[serde(default)]
    pub max_actuator_state_age_ms: Option<f64>,
    pub plant: PlantConfig,
    /// What the commands drive: the simulated plant, or the servo bus through `hvs actuate`.
    #[serde(default)]
    pub actuator: Actuator,
    /// The servo bus (`hvs plant --serial` emulates it; `hvs actuate` drives it).
    #[serde(default)]
    pub dynamixel: DynamixelConfig,
    /// `hvs run`'s restarts of crashed estimators.
    #[serde(default)]
    pub supervisor: SupervisorConfig,
    pub capture: SchedConfig,
    pub infer: SchedConfig,
    pub control: SchedConfig,
    /// An estimator refuses a frame whose pixels equal the previous frame's while the robot has
    /// moved more than this (|dq|inf, mm) since: a frozen camera. Absent: not checked.
    #[serde(default)]
    pub frozen_frame_motion_mm: Option<f64>,
    /// Fault injection (fault plans, `hvs faults run --mode rt`): faults on the frames, seeded
    /// by `fault_seed` (capture and estimators inject them), and on the processes (the
    /// supervisor). Empty in a deployment.
    #[serde(default)]
    pub frame_faults: Vec<super::FrameFaultConfig>,
    #[serde(default)]
    pub fault_seed: u64,
    #[serde(default)]
    pub process_faults: Vec<super::ProcessFaultConfig>,
    /// Manual camera settings for a V4L2 camera (`[v4l2]`; none: as the driver has them).
    #[serde(default)]
    pub v4l2: super::V4l2Settings,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    pub start_q_mm: [f64; 2],
    pub rate_hz: f64,
    /// First-order lag of the position-controlled servos.
    pub servo_time_constant_ms: f64,
    /// White actuator noise on q (standard deviation per tendon, drawn every plant cycle;
    /// Scenario 3 uses 0.03 mm).
    #[serde(default)]
    pub actuator_noise_sigma_mm: f64,
    /// Seed of the noise stream.
    #[serde(default)]
    pub noise_seed: u64,
    /// Physical impacts: sudden displacements of the robot that persist (Scenario 3).
    #[serde(default)]
    pub impacts: Vec<TimedImpact>,
}

/// How `hvs run` restarts a crashed estimator: after `restart_delay_ms`, doubling with each
/// crash in quick succession up to `restart_delay_max_ms`; after `max_quick_restarts` crashes in
/// a row the run ends (a crash loop); a run of `healthy_after_s` resets the count.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisorConfig {
    pub restart_delay_ms: f64,
    pub restart_delay_max_ms: f64,
    pub max_quick_restarts: u32,
    pub healthy_after_s: f64,
    /// An estimator that has published nothing for this long (after `startup_grace_s` from its
    /// start) is hung: it is killed and restarted like a crashed one. 0: not watched.
    pub hang_after_ms: f64,
    pub startup_grace_s: f64,
    /// `hvs run` prints a status line this often (0: never).
    pub status_every_s: f64,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            restart_delay_ms: 100.0,
            restart_delay_max_ms: 2_000.0,
            max_quick_restarts: 5,
            healthy_after_s: 10.0,
            hang_after_ms: 1_000.0,
            startup_grace_s: 10.0,
            status_every_s: 1.0,
        }
    }
}

fn check_supervisor(c: &Checker<'_>, s: &SupervisorConfig) -> Result<(), ConfigError> {
    c.range("supervisor.status_every_s", s.status_every_s, 0.0, 3_600.0)?;
    c.range(
        "supervisor.restart_delay_ms",
        s.restart_delay_ms,
        0.0,
        60_000.0,
    )?;
    c.range(
        "supervisor.restart_delay_max_ms",
        s.restart_delay_max_ms,
        s.restart_delay_ms,
        600_000.0,
    )?;
    c.range_u64(
        "supervisor.max_quick_restarts",
        s.max_quick_restarts.into(),
        0,
        1_000,
    )?;
    c.range(
        "supervisor.healthy_after_s",
        s.healthy_after_s,
        0.0,
        86_400.0,
    )
}

/// What the control loop's commands drive.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Actuator {
    /// The simulated plant (`hvs plant`), through shared memory.
    #[default]
    Sim,
    /// XL430 servos on a DYNAMIXEL bus, through `hvs actuate`.
    Dynamixel,
}

/// The DYNAMIXEL bus: four XL430 servos, two antagonistic pairs (tendons at 0, 90, 180, 270
/// degrees: ids\[0] and ids\[2] pull q1 against each other, ids\[1] and ids\[3] q2).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DynamixelConfig {
    pub ids: [u8; 4],
    /// Bus rate (57600 is the servos' factory setting; 1,000,000 is recommended).
    pub baud: u32,
    /// The adapter's device (e.g. `/dev/ttyUSB0`); absent: `hvs run` starts the emulator
    /// (`hvs plant --serial`) and uses its pseudo-terminal.
    pub port: Option<PathBuf>,
    /// Bus cycles per second (one SYNC WRITE and one SYNC READ each); at 57600 baud a cycle of
    /// four servos takes about 20 ms of wire time, at 1 Mbaud about 1.1 ms.
    pub bus_rate_hz: f64,
    /// Added to each reply's wire time for its timeout: the USB adapter's latency timer and
    /// the scheduling of the reading process.
    pub reply_margin_us: u64,
    /// The servos' own Bus Watchdog (multiples of 20 ms): they stop when the bus is silent this
    /// long, e.g. when `hvs actuate` dies.
    pub bus_watchdog_ms: u32,
    /// Bus cycles in a row with a lost or corrupt reply before the bridge holds and flags it.
    pub max_consecutive_faults: u32,
    /// Turn the servos' torque off when `hvs actuate` stops (default: they hold the last
    /// command with torque on).
    pub torque_off_on_exit: bool,
    /// Single READs per bus cycle that retry a lost or corrupt SYNC READ reply, each only if it
    /// fits in what is left of the cycle.
    pub max_retries: u32,
    /// A servo in hardware error (its torque went off) is rebooted this long after the error was
    /// seen and re-armed at its present position; absent: it stays off and the bridge holds until
    /// it is restarted (an operator looks at the tendon first).
    pub reboot_after_hardware_error_ms: Option<u64>,
    /// Faults the emulator (`hvs plant --serial`) injects, `KIND@ID:AFTER+COUNT` as its
    /// `--fault` option takes them (fault-injection runs of `hvs run`).
    pub emulator_faults: Vec<String>,
}

impl DynamixelConfig {
    /// The emulator's fault plan (checked when the file was loaded).
    pub fn faults(&self) -> Vec<Fault> {
        self.emulator_faults
            .iter()
            .filter_map(|f| f.parse().ok())
            .collect()
    }
}

impl Default for DynamixelConfig {
    fn default() -> Self {
        Self {
            ids: [1, 2, 3, 4],
            baud: 57_600,
            port: None,
            bus_rate_hz: 40.0,
            reply_margin_us: 5_000,
            bus_watchdog_ms: 100,
            max_consecutive_faults: 3,
            torque_off_on_exit: false,
            max_retries: 1,
            reboot_after_hardware_error_ms: None,
            emulator_faults: Vec::new(),
        }
    }
}

fn check_dynamixel(c: &Checker<'_>, d: &DynamixelConfig) -> Result<(), ConfigError> {
    for (i, &id) in d.ids.iter().enumerate() {
        if id > crate::core::dynamixel::protocol::MAX_ID || d.ids[..i].contains(&id) {
            return Err(c.error(
                &format!("dynamixel.ids[{i}]"),
                id,
                "a distinct servo ID 0 ..= 252",
            ));
        }
    }
    c.range("dynamixel.bus_rate_hz", d.bus_rate_hz, 1.0, 1_000.0)?;
    c.range_u64("dynamixel.reply_margin_us", d.reply_margin_us, 0, 1_000_000)?;
    c.range_u64(
        "dynamixel.max_consecutive_faults",
        d.max_consecutive_faults.into(),
        1,
        1_000,
    )?;
    if !d.bus_watchdog_ms.is_multiple_of(20) || d.bus_watchdog_ms > 20 * 127 {
        return Err(c.error(
            "dynamixel.bus_watchdog_ms",
            d.bus_watchdog_ms,
            "a multiple of 20 ms up to 2540 ms (0: off)",
        ));
    }
    c.range_u64("dynamixel.max_retries", d.max_retries.into(), 0, 4)?;
    if let Some(ms) = d.reboot_after_hardware_error_ms {
        c.range_u64("dynamixel.reboot_after_hardware_error_ms", ms, 0, 3_600_000)?;
    }
    for (i, f) in d.emulator_faults.iter().enumerate() {
        if let Err(e) = f.parse::<Fault>() {
            return Err(c.error(&format!("dynamixel.emulator_faults[{i}]"), f, e.to_string()));
        }
    }
    if crate::core::dynamixel::xl430::baud_code(d.baud).is_none() {
        return Err(c.error(
            "dynamixel.baud",
            d.baud,
            "a rate of the XL430: 9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000, 4500000",
        ));
    }
    Ok(())
}

/// An impact `at_s` seconds after the plant process started.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TimedImpact {
    pub at_s: f64,
    pub displacement_mm: [f64; 2],
}

impl PlantConfig {
    /// The impacts keyed by plant cycle (1-based), the clock of [`crate::core::plant::LockstepPlant`].
    pub fn impacts_by_cycle(&self) -> Vec<crate::core::plant::Impact> {
        self.impacts
            .iter()
            .map(|i| crate::core::plant::Impact {
                iteration: ((i.at_s * self.rate_hz).round() as u32).max(1),
                displacement_mm: i.displacement_mm,
            })
            .collect()
    }
}

fn check_sched(c: &Checker<'_>, section: &str, s: &SchedConfig) -> Result<(), ConfigError> {
    if !(0..=99).contains(&s.fifo_priority) {
        return Err(c.error(
            &format!("{section}.fifo_priority"),
            s.fifo_priority,
            "0 ..= 99",
        ));
    }
    if let Some(cpu) = s.cpu {
        c.range_u64(&format!("{section}.cpu"), cpu as u64, 0, 1023)?;
    }
    Ok(())
}

fn default_command_max_age_ms() -> f64 {
    50.0
}

impl Validate for RuntimeConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.name("instance", &self.instance)?;
        check_rates(c, self)?;
        check_plant(c, self)?;
        c.range_u64(
            "telemetry_depth",
            self.telemetry_depth as u64,
            1,
            TELEMETRY_RING as u64,
        )?;
        if let Some(e) = self.max_tracking_error_mm {
            c.range_open_min("max_tracking_error_mm", e, 0.0, 100.0)?;
        }
        if let Some(a) = self.max_actuator_state_age_ms {
            c.range_open_min("max_actuator_state_age_ms", a, 0.0, 60_000.0)?;
        }
        if let Some(m) = self.frozen_frame_motion_mm {
            c.range_open_min("frozen_frame_motion_mm", m, 0.0, 100.0)?;
        }
        super::faults::check_frame_faults(c, &self.frame_faults)?;
        super::faults::check_process_faults(c, &self.process_faults)?;
        check_dynamixel(c, &self.dynamixel)?;
        check_supervisor(c, &self.supervisor)?;
        check_sched(c, "capture", &self.capture)?;
        check_sched(c, "infer", &self.infer)?;
        check_sched(c, "control", &self.control)?;
        super::v4l2::check_v4l2(c, &self.v4l2)
    }
}

/// The camera, loop and plant rates, the estimate deadline and the command's age: each within
/// what a lab would use and consistent with the others.
fn check_rates(c: &Checker<'_>, r: &RuntimeConfig) -> Result<(), ConfigError> {
    // Lower bounds a lab would not go under: a camera below 1 fps cannot servo, and loops
    // below 10 Hz are not real-time control.
    c.range("camera_fps", r.camera_fps, 1.0, 1000.0)?;
    c.range("control_rate_hz", r.control_rate_hz, 10.0, 20_000.0)?;
    c.range("plant.rate_hz", r.plant.rate_hz, 10.0, 20_000.0)?;
    if r.control_rate_hz < r.camera_fps {
        return Err(c.error(
            "control_rate_hz",
            r.control_rate_hz,
            format!(
                "at least camera_fps ({}): one decision per frame",
                r.camera_fps
            ),
        ));
    }
    // The estimates of a frame must be due before the next frame is.
    let frame_ms = 1e3 / r.camera_fps;
    c.range_open_min(
        "estimate_deadline_ms",
        r.estimate_deadline_ms,
        0.0,
        frame_ms,
    )
    .map_err(|_| {
        c.error(
            "estimate_deadline_ms",
            r.estimate_deadline_ms,
            format!(
                "more than 0 and at most the frame period ({frame_ms:.1} ms at camera_fps {})",
                r.camera_fps
            ),
        )
    })?;
    let period_us = 1e6 / r.control_rate_hz;
    if !(r.command_max_age_ms * 1e3 > 2.0 * period_us && r.command_max_age_ms <= 10_000.0) {
        return Err(c.error(
            "command_max_age_ms",
            r.command_max_age_ms,
            format!(
                "more than two control periods ({:.3} ms) and at most 10000 ms",
                2.0 * period_us / 1e3
            ),
        ));
    }
    for (field, value) in [
        ("control.spin_us", Some(r.control.spin_us)),
        ("control.phase_us", r.control.phase_us),
    ] {
        if let Some(v) = value.filter(|&v| f64::from(v) >= period_us) {
            return Err(c.error(
                field,
                v,
                format!("less than the control period ({period_us:.0} us)"),
            ));
        }
    }
    Ok(())
}

/// The simulated plant: its servo lag, start, noise and impacts.
fn check_plant(c: &Checker<'_>, r: &RuntimeConfig) -> Result<(), ConfigError> {
    c.range(
        "plant.servo_time_constant_ms",
        r.plant.servo_time_constant_ms,
        0.0,
        10_000.0,
    )?;
    for k in 0..2 {
        c.range(
            &format!("plant.start_q_mm[{k}]"),
            r.plant.start_q_mm[k],
            -100.0,
            100.0,
        )?;
    }
    c.range(
        "plant.actuator_noise_sigma_mm",
        r.plant.actuator_noise_sigma_mm,
        0.0,
        1.0,
    )?;
    for (i, imp) in r.plant.impacts.iter().enumerate() {
        // u32 plant cycles at rate_hz: a day is far inside.
        c.range(&format!("plant.impacts[{i}].at_s"), imp.at_s, 0.0, 86_400.0)?;
        for k in 0..2 {
            c.range(
                &format!("plant.impacts[{i}].displacement_mm[{k}]"),
                imp.displacement_mm[k],
                -100.0,
                100.0,
            )?;
        }
    }
    Ok(())
}

/// How a process asks to be scheduled (one section of rt.toml).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SchedConfig {
    /// SCHED_FIFO priority 1..=99; 0 = leave the default scheduler.
    pub fifo_priority: i32,
    /// CPU to pin to; None = any.
    pub cpu: Option<usize>,
    /// Lock current and future memory (mlockall) so the loop never page-faults.
    pub lock_memory: bool,
    /// Ask the kernel (PM QoS, `/dev/cpu_dma_latency` = 0) to keep the CPUs out of deep idle
    /// states for the life of the process, as cyclictest does by default.
    #[serde(default)]
    pub zero_dma_latency: bool,
    /// Sleep until this long before each wake-up time, then spin on the clock to it (0 = sleep
    /// all the way). Trades CPU time (spin_us / period) for the timer's wake-up latency; on a
    /// VM it also keeps the vCPU from halting right before the deadline.
    #[serde(default)]
    pub spin_us: u32,
    /// Wake at whole multiples of the period plus this phase on CLOCK_MONOTONIC (None = one
    /// period after start-up). A fixed phase keeps the loop in step with other periodic work on
    /// the same clock, e.g. a bus cycle, or cyclictest `--secaligned` in `hvs bench latency`.
    #[serde(default)]
    pub phase_us: Option<u32>,
}
