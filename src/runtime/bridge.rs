//! The servo bridge's bus cycle (run by `hvs actuate`): the newest command to ticks (refusing
//! anything outside the tendon limits, whatever upstream did), one SYNC WRITE of Goal Position,
//! one SYNC READ of Present Position with bounded retries inside the cycle's budget, and the
//! servos' health. A servo's alert bit (a hardware error: e.g. overload turns its torque off) or
//! too many cycles in a row with a servo unread hold the last command and flag it. Recovery: a
//! servo whose Bus Watchdog fired while the bus was cut is re-armed once the bus answers again;
//! one in hardware error is rebooted and re-armed at its present position if rt.toml allows it.

use std::time::Instant;

use super::ports::{CommandMsg, ServoStateMsg};
use crate::config::DynamixelConfig;
use crate::core::command_watchdog::{CommandFreshness, CommandWatchdog};
use crate::core::dynamixel::xl430 as x;
use crate::core::histogram::Histogram;
use crate::core::kinematics::{ServoMap, TendonMm};
use crate::io::dynamixel::{Bus, BusError, Reply};

/// Range of the bus-timing histograms (us): a cycle at 57600 baud takes ~20 ms.
const TIMING_RANGE_US: usize = 100_000;
/// Length of a READ instruction packet (the retry's request).
const READ_REQUEST_BYTES: usize = 14;

/// Per-cycle durations of the bridge, every cycle of a run (preallocated).
pub struct BusTiming {
    pub compute: Histogram,
    pub write: Histogram,
    pub read: Histogram,
    pub cycle: Histogram,
}

impl BusTiming {
    fn new() -> Self {
        Self {
            compute: Histogram::new(TIMING_RANGE_US),
            write: Histogram::new(TIMING_RANGE_US),
            read: Histogram::new(TIMING_RANGE_US),
            cycle: Histogram::new(TIMING_RANGE_US),
        }
    }
}

/// Where a servo stands in its recovery from a hardware error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Recovery {
    Healthy,
    /// Hardware error first seen at this time (ns); `reboot_sent`: a REBOOT went out whose reply
    /// was lost or garbled (it may have taken effect all the same).
    Faulted {
        since_ns: u64,
        reboot_sent: bool,
    },
    /// Rebooted: its watchdog, goal and torque are to be set again.
    Rebooted,
}

/// The bridge's state between bus cycles (inline: a cycle allocates nothing on a healthy bus).
pub struct Bridge {
    ids: [u8; 4],
    map: ServoMap,
    max_consecutive_faults: u32,
    max_retries: u32,
    bus_watchdog: u8,
    reboot_after_ns: Option<u64>,
    /// The goals sent (the last command's ticks, or what is held).
    goals: [u32; 4],
    last_command_cycle: u64,
    /// The command the goals came from (its `cycle`; 0: the start pose).
    goals_cycle: u64,
    recovery: [Recovery; 4],
    /// The hold came from bus faults (the bus may have been cut: check the watchdogs).
    bus_hold: bool,
    watchdog: CommandWatchdog,
    pub timing: BusTiming,
    state: ServoStateMsg,
}

impl Bridge {
    /// `bus_watchdog` in the register's 20 ms units; a command older than `command_max_age_ns`
    /// is not followed (held and flagged).
    pub fn new(
        d: &DynamixelConfig,
        map: ServoMap,
        start_ticks: [u32; 4],
        bus_watchdog: u8,
        command_max_age_ns: u64,
    ) -> Self {
        Self {
            ids: d.ids,
            map,
            max_consecutive_faults: d.max_consecutive_faults,
            max_retries: d.max_retries,
            bus_watchdog,
            reboot_after_ns: d.reboot_after_hardware_error_ms.map(|ms| ms * 1_000_000),
            goals: start_ticks,
            last_command_cycle: 0,
            goals_cycle: 0,
            recovery: [Recovery::Healthy; 4],
            bus_hold: false,
            watchdog: CommandWatchdog::new(command_max_age_ns),
            timing: BusTiming::new(),
            state: ServoStateMsg {
                cycle: 0,
                t_ns: 0,
                q_mm: map.from_ticks(&start_ticks).into(),
                present_ticks: start_ticks.map(|t| t as i32),
                command_cycle: 0,
                t_command_written_ns: 0,
                hardware_error: [0; 4],
                holding: 0,
                command_stale: 0,
                _reserved: [0; 2],
                bus_faults: 0,
                consecutive_faults: 0,
                refused_commands: 0,
                retries: 0,
                recoveries: 0,
                compute_us: 0,
                write_us: 0,
                read_us: 0,
                cycle_us: 0,
            },
        }
    }

    /// The state the last cycle published.
    pub fn state(&self) -> ServoStateMsg {
        self.state
    }

    /// Takes a new command unless holding; one outside the tendon limits is refused, and one
    /// older than the limit is not followed (the goals stay).
    fn accept(&mut self, command: Option<CommandMsg>, now_ns: u64) {
        let freshness = self.watchdog.check(now_ns, command.map(|c| c.t_ns));
        self.state.command_stale = u8::from(freshness == CommandFreshness::Stale);
        if freshness != CommandFreshness::Fresh {
            return;
        }
        let Some(c) = command.filter(|c| c.cycle != self.last_command_cycle) else {
            return;
        };
        self.last_command_cycle = c.cycle;
        if self.state.holding != 0 {
            return;
        }
        match self.map.to_ticks(&TendonMm::from(c.q_mm)) {
            Ok(ticks) => {
                self.goals = ticks;
                self.goals_cycle = c.cycle;
            }
            Err(_) => self.state.refused_commands = self.state.refused_commands.saturating_add(1),
        }
    }

    /// One bus cycle at `now_ns` that must end by `deadline` (the next cycle's start): the
    /// goals out, the present positions in, then recovery work if a servo needs it.
    pub fn cycle(
        &mut self,
        bus: &mut Bus,
        command: Option<CommandMsg>,
        now_ns: u64,
        deadline: Instant,
    ) -> ServoStateMsg {
        let t0 = Instant::now();
        bus.set_deadline(Some(deadline));
        self.accept(command, now_ns);
        let t1 = Instant::now();
        let goals = [0, 1, 2, 3].map(|k| (self.ids[k], self.goals[k]));
        let write_fault = u32::from(bus.sync_write4(x::GOAL_POSITION, &goals).is_err());
        let t2 = Instant::now();
        if write_fault == 0 && self.goals_cycle != self.state.command_cycle {
            // New goals written: the end of their command's command -> actuator stage.
            self.state.command_cycle = self.goals_cycle;
            self.state.t_command_written_ns = now_ns + (t2 - t0).as_nanos() as u64;
        }
        let (faults, unread, alert) = self.read_present(bus);
        let t3 = Instant::now();
        if alert {
            self.read_hardware_errors(bus);
        }
        bus.set_deadline(None);
        self.account(faults + write_fault, unread + write_fault > 0, alert);
        self.recover(bus, now_ns);
        let s = &mut self.state;
        s.cycle += 1;
        s.t_ns = now_ns;
        s.q_mm = self
            .map
            .from_ticks(&s.present_ticks.map(|t| t.max(0) as u32))
            .into();
        let us = |a: Instant, b: Instant| (b - a).as_micros() as u32;
        let t4 = Instant::now();
        (s.compute_us, s.write_us, s.read_us, s.cycle_us) =
            (us(t0, t1), us(t1, t2), us(t2, t3), us(t0, t4));
        let ns = |a: Instant, b: Instant| (b - a).as_nanos() as u64;
        self.timing.compute.record_ns(ns(t0, t1));
        self.timing.write.record_ns(ns(t1, t2));
        self.timing.read.record_ns(ns(t2, t3));
        self.timing.cycle.record_ns(ns(t0, t4));
        *s
    }

    /// The SYNC READ of Present Position, then single READs of the servos it left unread while
    /// they fit in the cycle: (lost or corrupt replies, servos left unread, any alert bit).
    fn read_present(&mut self, bus: &mut Bus) -> (u32, u32, bool) {
        let mut unread = [true; 4];
        let mut alert = false;
        let p = x::PRESENT_POSITION;
        if let Ok(replies) = bus.sync_read(p.address, p.size, &self.ids) {
            for (k, r) in replies.iter().enumerate() {
                if let Ok(r) = r {
                    alert |= self.take_present(k, r);
                    unread[k] = false;
                }
            }
        }
        let mut faults = unread.iter().filter(|&&u| u).count() as u32;
        let mut retries = 0;
        let ids = self.ids;
        for (k, &id) in ids.iter().enumerate() {
            if !unread[k] || retries >= self.max_retries || !bus.fits(READ_REQUEST_BYTES, 4) {
                continue;
            }
            retries += 1;
            match bus.read_reply(id, p) {
                Ok(r) => {
                    alert |= self.take_present(k, &r);
                    unread[k] = false;
                }
                Err(_) => faults += 1,
            }
        }
        self.state.retries = self.state.retries.saturating_add(retries);
        let still = unread.iter().filter(|&&u| u).count() as u32;
        (faults, still, alert)
    }

    /// Keeps a servo's Present Position; its alert bit.
    fn take_present(&mut self, k: usize, r: &Reply) -> bool {
        self.state.present_ticks[k] =
            i32::from_le_bytes([r.data[0], r.data[1], r.data[2], r.data[3]]);
        r.error.alert()
    }

    fn read_hardware_errors(&mut self, bus: &mut Bus) {
        for k in 0..4 {
            if let Ok(v) = bus.read(self.ids[k], x::HARDWARE_ERROR_STATUS) {
                self.state.hardware_error[k] = v as u8;
            }
        }
    }

    /// Counts the cycle's faults; holds on a servo fault or too many cycles in a row with a
    /// servo unread, and resumes after a clean cycle when no servo reports a hardware error.
    fn account(&mut self, faults: u32, unread: bool, alert: bool) {
        let s = &mut self.state;
        s.bus_faults += u64::from(faults);
        s.consecutive_faults = if unread {
            s.consecutive_faults.saturating_add(1)
        } else {
            0
        };
        if !alert && !unread {
            s.hardware_error = [0; 4];
        }
        let recovering = self.recovery.contains(&Recovery::Rebooted);
        let servo_fault = alert || s.hardware_error.iter().any(|&e| e != 0) || recovering;
        let bus_fault = s.consecutive_faults >= self.max_consecutive_faults;
        self.bus_hold |= bus_fault;
        let stale = s.command_stale != 0;
        s.holding = u8::from(servo_fault || bus_fault || stale || (s.holding != 0 && unread));
    }

    /// Recovery work (outside the cycle's budget: it runs only after a fault).
    fn recover(&mut self, bus: &mut Bus, now_ns: u64) {
        if self.bus_hold && self.state.consecutive_faults == 0 {
            self.bus_hold = false;
            self.rearm_fired_watchdogs(bus);
        }
        for k in 0..4 {
            let faulted = self.state.hardware_error[k] != 0;
            self.recovery[k] = match (self.recovery[k], faulted, self.reboot_after_ns) {
                (Recovery::Healthy, true, _) => Recovery::Faulted {
                    since_ns: now_ns,
                    reboot_sent: false,
                },
                (Recovery::Faulted { since_ns, .. }, true, Some(after))
                    if now_ns.saturating_sub(since_ns) >= after =>
                {
                    self.reboot(bus, k)
                }
                // The error is gone after a REBOOT whose reply was lost: it took effect, so the
                // servo has its torque off and its watchdog disarmed, as after any reboot.
                (
                    Recovery::Faulted {
                        reboot_sent: true, ..
                    },
                    false,
                    _,
                ) => self.rearm(bus, k),
                (Recovery::Faulted { .. }, false, _) => Recovery::Healthy,
                (Recovery::Rebooted, _, _) => self.rearm(bus, k),
                (r, _, _) => r,
            };
        }
    }

    /// Servos whose Bus Watchdog fired (the bus was silent longer than it) refuse goals until it
    /// is cleared: clear and arm it again (they still hold their position).
    fn rearm_fired_watchdogs(&mut self, bus: &mut Bus) {
        for k in 0..4 {
            let id = self.ids[k];
            let fired = u32::from(x::BUS_WATCHDOG_FIRED);
            if !matches!(bus.read(id, x::BUS_WATCHDOG), Ok(v) if v == fired) {
                continue;
            }
            let armed = bus
                .write(id, x::BUS_WATCHDOG, 0)
                .and_then(|()| bus.write(id, x::BUS_WATCHDOG, u32::from(self.bus_watchdog)));
            match armed {
                Ok(()) => {
                    self.state.recoveries = self.state.recoveries.saturating_add(1);
                    tracing::warn!(
                        "actuate: servo {id}: Bus Watchdog had fired; cleared and re-armed"
                    );
                }
                Err(e) => {
                    tracing::warn!("actuate: servo {id}: cannot re-arm its Bus Watchdog: {e}")
                }
            }
        }
    }

    /// REBOOT of a servo in hardware error (clears it; torque stays off until re-armed).
    fn reboot(&mut self, bus: &mut Bus, k: usize) -> Recovery {
        let id = self.ids[k];
        let code = self.state.hardware_error[k];
        match bus.reboot(id) {
            Ok(()) => {
                tracing::warn!("actuate: servo {id}: hardware error {code:#04x}; rebooted");
                Recovery::Rebooted
            }
            Err(e) => {
                tracing::warn!(
                    "actuate: servo {id}: reboot after hardware error {code:#04x} failed: {e}"
                );
                Recovery::Faulted {
                    since_ns: 0,
                    reboot_sent: true,
                }
            }
        }
    }

    /// After a reboot: the watchdog armed, the goal at the present position (no jump), torque on;
    /// tried every cycle until it works.
    fn rearm(&mut self, bus: &mut Bus, k: usize) -> Recovery {
        let id = self.ids[k];
        let armed = (|| -> Result<u32, BusError> {
            bus.write(id, x::BUS_WATCHDOG, u32::from(self.bus_watchdog))?;
            let present = bus.read(id, x::PRESENT_POSITION)?;
            bus.write(id, x::GOAL_POSITION, present)?;
            bus.write(id, x::TORQUE_ENABLE, 1)?;
            Ok(present)
        })();
        match armed {
            Ok(present) => {
                self.goals[k] = present;
                self.state.hardware_error[k] = 0;
                self.state.recoveries = self.state.recoveries.saturating_add(1);
                tracing::warn!("actuate: servo {id}: re-armed at tick {present}, torque on");
                Recovery::Healthy
            }
            Err(e) => {
                tracing::warn!("actuate: servo {id}: re-arming after reboot: {e}");
                Recovery::Rebooted
            }
        }
    }
}
