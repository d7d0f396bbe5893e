//! `hvs actuate`: the servo bridge. Serial I/O never runs in the 1 kHz control process: this
//! process reads the command blackboard at the bus rate, converts the command to ticks (refusing
//! anything outside the tendon limits, whatever upstream did), sends one SYNC WRITE of Goal
//! Position and one SYNC READ of Present Position per bus cycle, and publishes the measured
//! tendon state and the servos' health on `servo-state`. A servo's alert bit (a hardware error:
//! e.g. overload turns its torque off) or too many bus faults in a row make it hold the last
//! command and flag it; the servos' own Bus Watchdog stops them if the bridge dies.

use std::path::Path;
use std::time::Instant;

use super::ports::{self, CommandMsg, CommandReader, ServoStateMsg};
use super::rt::{self, Periodic};
use super::{Runtime, RuntimeError};
use crate::config::{period_ns, DynamixelConfig};
use crate::core::dynamixel::xl430 as x;
use crate::core::kinematics::{ServoMap, TendonMm};
use crate::io::dynamixel::{self as dxl, Bus, ReplyTiming, SetupParams};

/// Bus cycles between two attempts to open the command blackboard before control created it.
const COMMAND_BOARD_RETRY_CYCLES: u64 = 10;
/// Return Delay Time before start-up sets it to 0 (the factory 250 x 2 us).
const FACTORY_RETURN_DELAY_US: u64 = 500;

/// The bridge's state between bus cycles (inline: a cycle allocates nothing on a healthy bus).
pub struct Bridge {
    ids: [u8; 4],
    map: ServoMap,
    max_consecutive_faults: u32,
    /// The goals sent (the last command's ticks, or what is held).
    goals: [u32; 4],
    last_command_cycle: u64,
    state: ServoStateMsg,
}

impl Bridge {
    pub fn new(d: &DynamixelConfig, map: ServoMap, start_ticks: [u32; 4]) -> Self {
        Self {
            ids: d.ids,
            map,
            max_consecutive_faults: d.max_consecutive_faults,
            goals: start_ticks,
            last_command_cycle: 0,
            state: ServoStateMsg {
                cycle: 0,
                t_ns: 0,
                q_mm: map.from_ticks(&start_ticks).into(),
                present_ticks: start_ticks.map(|t| t as i32),
                hardware_error: [0; 4],
                holding: 0,
                _reserved: [0; 3],
                bus_faults: 0,
                consecutive_faults: 0,
                refused_commands: 0,
                write_us: 0,
                read_us: 0,
                cycle_us: 0,
                _reserved2: 0,
            },
        }
    }

    /// Takes a new command unless holding; one outside the tendon limits is refused.
    fn accept(&mut self, command: Option<CommandMsg>) {
        let Some(c) = command.filter(|c| c.cycle != self.last_command_cycle) else {
            return;
        };
        self.last_command_cycle = c.cycle;
        if self.state.holding != 0 {
            return;
        }
        match self.map.to_ticks(&TendonMm::from(c.q_mm)) {
            Ok(ticks) => self.goals = ticks,
            Err(_) => self.state.refused_commands = self.state.refused_commands.saturating_add(1),
        }
    }

    /// One bus cycle at `now_ns`: the goals out, the present positions in.
    pub fn cycle(
        &mut self,
        bus: &mut Bus,
        command: Option<CommandMsg>,
        now_ns: u64,
    ) -> ServoStateMsg {
        let t0 = Instant::now();
        self.accept(command);
        let goals = [0, 1, 2, 3].map(|k| (self.ids[k], self.goals[k]));
        let wrote = bus.sync_write4(x::GOAL_POSITION, &goals).is_ok();
        let t1 = Instant::now();
        let mut faults = u32::from(!wrote);
        let mut alert = false;
        match bus.sync_read(
            x::PRESENT_POSITION.address,
            x::PRESENT_POSITION.size,
            &self.ids,
        ) {
            Ok(replies) => {
                for (k, r) in replies.iter().enumerate() {
                    match r {
                        Ok(r) => {
                            let ticks =
                                i32::from_le_bytes([r.data[0], r.data[1], r.data[2], r.data[3]]);
                            self.state.present_ticks[k] = ticks;
                            alert |= r.error.alert();
                        }
                        Err(_) => faults += 1,
                    }
                }
            }
            Err(_) => faults += 1,
        }
        let t2 = Instant::now();
        if alert {
            self.read_hardware_errors(bus);
        }
        self.account(faults, alert);
        let s = &mut self.state;
        s.cycle += 1;
        s.t_ns = now_ns;
        s.q_mm = self
            .map
            .from_ticks(&s.present_ticks.map(|t| t.max(0) as u32))
            .into();
        s.write_us = (t1 - t0).as_micros() as u32;
        s.read_us = (t2 - t1).as_micros() as u32;
        s.cycle_us = t0.elapsed().as_micros() as u32;
        *s
    }

    fn read_hardware_errors(&mut self, bus: &mut Bus) {
        for k in 0..4 {
            if let Ok(v) = bus.read(self.ids[k], x::HARDWARE_ERROR_STATUS) {
                self.state.hardware_error[k] = v as u8;
            }
        }
    }

    /// Counts the cycle's faults; holds on a servo fault or too many bus faults in a row, and
    /// resumes after a clean cycle when the servos report no hardware error.
    fn account(&mut self, faults: u32, alert: bool) {
        let s = &mut self.state;
        s.bus_faults += u64::from(faults);
        s.consecutive_faults = if faults > 0 {
            s.consecutive_faults.saturating_add(1)
        } else {
            0
        };
        let servo_fault = alert || s.hardware_error.iter().any(|&e| e != 0);
        if !alert && faults == 0 {
            s.hardware_error = [0; 4];
        }
        let bus_fault = s.consecutive_faults >= self.max_consecutive_faults;
        s.holding = u8::from(servo_fault || bus_fault || (s.holding != 0 && faults > 0));
    }
}

/// Start-up of every servo (see [`dxl::set_up`]); the tendon travel from the spool mapping.
fn set_up_all(bus: &mut Bus, rt_cfg: &Runtime, map: &ServoMap) -> Result<(), RuntimeError> {
    let d = &rt_cfg.rt.dynamixel;
    let limit = map.tendon_limit_mm;
    let ends = [TendonMm::new(limit, limit), TendonMm::new(-limit, -limit)]
        .map(|q| map.to_ticks(&q))
        .into_iter()
        .collect::<Result<Vec<_>, _>>()
        .map_err(|source| RuntimeError::ServoMap {
            file: rt_cfg.file.clone(),
            source,
        })?;
    let lo = ends
        .iter()
        .flatten()
        .copied()
        .min()
        .unwrap_or(map.zero_tick);
    let hi = ends
        .iter()
        .flatten()
        .copied()
        .max()
        .unwrap_or(map.zero_tick);
    let params = SetupParams {
        travel_ticks: (lo, hi),
        bus_watchdog: (d.bus_watchdog_ms / 20) as u8,
    };
    for id in d.ids {
        dxl::set_up(bus, id, &params).map_err(|source| RuntimeError::ServoSetup {
            port: bus.path().to_path_buf(),
            source,
        })?;
    }
    bus.timing.return_delay_us = 0;
    Ok(())
}

/// The present ticks of every servo (the goals the bridge starts from: no jump).
fn present_ticks(bus: &mut Bus, ids: &[u8; 4]) -> Result<[u32; 4], RuntimeError> {
    let mut out = [0u32; 4];
    for (k, id) in ids.iter().enumerate() {
        out[k] = bus.read(*id, x::PRESENT_POSITION)?;
    }
    Ok(out)
}

fn warn_latency_timer(port: &Path) {
    match dxl::latency_timer_ms(port) {
        Some(ms) if ms > 1 => tracing::warn!(
            "actuate: {}: the USB adapter's latency_timer is {ms} ms (every reply waits for it); set it to 1 ms with the udev rule: {}",
            port.display(),
            dxl::LATENCY_UDEV_RULE
        ),
        Some(ms) => tracing::info!("actuate: {}: latency_timer {ms} ms", port.display()),
        None => {}
    }
}

/// Runs the bridge on `port` for `max_cycles` bus cycles (or until SIGINT/SIGTERM); returns the
/// cycles run. On exit the servos keep the last goal with torque on, unless configured off.
pub fn actuate(
    rt_cfg: &Runtime,
    port: &Path,
    max_cycles: Option<u64>,
) -> Result<u64, RuntimeError> {
    let d = &rt_cfg.rt.dynamixel;
    let map = ServoMap::from(&rt_cfg.config.robot);
    warn_latency_timer(port);
    let mut bus = Bus::open(
        port,
        ReplyTiming {
            baud: d.baud,
            return_delay_us: FACTORY_RETURN_DELAY_US,
            margin_us: d.reply_margin_us,
        },
    )?;
    set_up_all(&mut bus, rt_cfg, &map)?;
    let start = present_ticks(&mut bus, &d.ids)?;
    tracing::info!(
        "actuate: {} servos ready on {} at {} baud",
        d.ids.len(),
        port.display(),
        d.baud
    );
    let mut bridge = Bridge::new(d, map, start);
    let (node, _) = ports::node()?;
    let state_name = rt_cfg.service("servo-state");
    let publ = ports::publisher(
        &ports::latest_only::<ServoStateMsg>(&node, &state_name)?,
        &state_name,
    )?;
    let command_name = rt_cfg.service("command");
    let mut board: Option<CommandReader> = None;
    let mut clock = Periodic::new(rt::monotonic_ns(), period_ns(d.bus_rate_hz));
    let mut cycles = 0u64;
    while ports::keep_running(&node) && max_cycles.is_none_or(|n| cycles < n) {
        if board.is_none() && cycles.is_multiple_of(COMMAND_BOARD_RETRY_CYCLES) {
            board = CommandReader::open(&node, &command_name).ok();
        }
        let command = board.as_ref().map(CommandReader::read);
        let state = bridge.cycle(&mut bus, command, rt::monotonic_ns());
        ports::send(&publ, state, &state_name)?;
        cycles += 1;
        rt::sleep_until_ns(clock.next_ns());
        clock.advance(rt::monotonic_ns());
    }
    if d.torque_off_on_exit {
        for id in d.ids {
            bus.write(id, x::TORQUE_ENABLE, 0)?;
        }
    }
    Ok(cycles)
}
