//! `hvs actuate`: the servo bridge process. Serial I/O never runs in the 1 kHz control process:
//! this one reads the command blackboard at the bus rate, runs one [`Bridge`] cycle per bus
//! period (bounded by the next period's start) and publishes the measured tendon state and the
//! servos' health on `servo-state`; the servos' own Bus Watchdog stops them if it dies.

use std::path::Path;
use std::time::{Duration, Instant};

use super::bridge::Bridge;
use super::control::LatencySummary;
use super::ports::{self, CommandInput, ServoStateMsg};
use super::rt::{self, Periodic};
use super::{Runtime, RuntimeError};
use crate::config::period_ns;
use crate::core::dynamixel::xl430 as x;
use crate::core::kinematics::{ServoMap, TendonMm};
use crate::io::dynamixel::{self as dxl, Bus, ReplyTiming, SetupParams};

/// Bus cycles between two attempts to open the command blackboard before control created it.
const COMMAND_BOARD_RETRY_CYCLES: u64 = 10;
/// Return Delay Time before start-up sets it to 0 (the factory 250 x 2 us).
const FACTORY_RETURN_DELAY_US: u64 = 500;

/// A bridge run (`bus-timing.json`): per-cycle durations over every cycle, and the fault counts.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BusRun {
    pub cycles: u64,
    pub baud: u32,
    pub bus_rate_hz: f64,
    pub compute_us: LatencySummary,
    pub write_us: LatencySummary,
    pub read_us: LatencySummary,
    pub cycle_us: LatencySummary,
    /// Cycles that ran past the next cycle's start.
    pub overruns: u64,
    pub holding_cycles: u64,
    /// Holds begun (a hold lasts from a fault to the clean cycle that ends it).
    pub holds: u64,
    pub bus_faults: u64,
    pub retries: u32,
    pub recoveries: u32,
    pub refused_commands: u32,
}

/// rt.toml's Bus Watchdog (ms, checked: a multiple of 20 up to 2540) in the register's units.
fn watchdog_units(ms: u32) -> u8 {
    (ms / x::BUS_WATCHDOG_UNIT_MS).min(u32::from(u8::MAX)) as u8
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
    let (lo, hi) = ends
        .iter()
        .flatten()
        .fold((map.zero_tick, map.zero_tick), |(lo, hi), &t| {
            (lo.min(t), hi.max(t))
        });
    let params = SetupParams {
        travel_ticks: (lo, hi),
        bus_watchdog: watchdog_units(d.bus_watchdog_ms),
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
        out[k] = bus.ask(|b| b.read(*id, x::PRESENT_POSITION))?;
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

/// Runs the bridge on `port` for `max_cycles` bus cycles (or until SIGINT/SIGTERM). On exit the
/// servos keep the last goal with torque on, unless configured off.
pub fn actuate(
    rt_cfg: &Runtime,
    port: &Path,
    max_cycles: Option<u64>,
) -> Result<BusRun, RuntimeError> {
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
    let mut bridge = Bridge::new(
        d,
        map,
        start,
        watchdog_units(d.bus_watchdog_ms),
        crate::config::ms_to_ns(rt_cfg.rt.command_max_age_ms),
    );
    let (node, _) = ports::node()?;
    let state_name = rt_cfg.service("servo-state");
    let publ = ports::publisher(
        &ports::latest_only::<ServoStateMsg>(&node, &state_name)?,
        &state_name,
    )?;
    let mut input = CommandInput::new(rt_cfg.service("command"), COMMAND_BOARD_RETRY_CYCLES);
    let mut clock = Periodic::new(rt::monotonic_ns(), period_ns(d.bus_rate_hz));
    let (mut cycles, mut overruns, mut holding_cycles, mut holds) = (0u64, 0u64, 0u64, 0u64);
    let mut last: Option<ServoStateMsg> = None;
    while ports::keep_running(&node) && max_cycles.is_none_or(|n| cycles < n) {
        let command = input.poll(&node, cycles);
        let now_ns = rt::monotonic_ns();
        let budget = Duration::from_nanos(clock.next_ns().saturating_sub(now_ns));
        let state = bridge.cycle(&mut bus, command, now_ns, Instant::now() + budget);
        ports::send(&publ, state, &state_name)?;
        if state.command_stale != 0 {
            input.release(); // see `ports::CommandInput`; the goals stay
        }
        cycles += 1;
        holding_cycles += u64::from(state.holding);
        holds += u64::from(state.holding != 0 && last.is_none_or(|l| l.holding == 0));
        overruns += u64::from(rt::monotonic_ns() > clock.next_ns());
        last = Some(state);
        rt::sleep_until_ns(clock.next_ns());
        clock.advance(rt::monotonic_ns());
    }
    if d.torque_off_on_exit {
        for id in d.ids {
            bus.write(id, x::TORQUE_ENABLE, 0)?;
        }
    }
    let s = last.unwrap_or_else(|| bridge.state());
    let t = &bridge.timing;
    Ok(BusRun {
        cycles,
        baud: d.baud,
        bus_rate_hz: d.bus_rate_hz,
        compute_us: LatencySummary::of(&t.compute),
        write_us: LatencySummary::of(&t.write),
        read_us: LatencySummary::of(&t.read),
        cycle_us: LatencySummary::of(&t.cycle),
        overruns,
        holding_cycles,
        holds,
        bus_faults: s.bus_faults,
        retries: s.retries,
        recoveries: s.recoveries,
        refused_commands: s.refused_commands,
    })
}
