//! `hvs actuate`: the servo bridge process. Serial I/O never runs in the 1 kHz control process:
//! this one reads the command blackboard at the bus rate, runs one [`Bridge`] cycle per bus
//! period (bounded by the next period's start) and publishes the measured tendon state and the
//! servos' health on `servo-state`; the servos' own Bus Watchdog stops them if it dies.

use std::path::Path;
use std::time::{Duration, Instant};

use super::bridge::Bridge;
use super::ports::{topic, CommandInput, CommandMsg, ServoStateMsg};
use super::runner::{self, Flow, Schedule};
use super::task::{Clock, Monotonic, Task};
use super::{RuntimeError, RuntimeSetup};
use crate::config::period_ns;
use crate::core::dynamixel::xl430 as x;
use crate::core::histogram::LatencySummary;
use crate::core::kinematics::{ServoMap, TendonMm};
use crate::io::dynamixel::{self as dxl, Bus, ReplyTiming, SetupParams};

/// Bus cycles between two attempts to open the command blackboard before control created it.
const COMMAND_BOARD_RETRY_CYCLES: u64 = 10;
/// Return Delay Time before start-up sets it to 0 (the factory 250 x 2 us).
const FACTORY_RETURN_DELAY_US: u64 = 500;

/// A bridge run (`bus-timing.json`): per-cycle durations over every cycle, and the fault counts.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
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
fn set_up_all(bus: &mut Bus, rt_cfg: &RuntimeSetup, map: &ServoMap) -> Result<(), RuntimeError> {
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

/// The servo bridge as a task: each bus cycle drives the newest command onto the bus and returns
/// the measured state to publish.
pub struct ActuateTask {
    bridge: Bridge,
    bus: Bus,
    cycles: u64,
    overruns: u64,
    holding_cycles: u64,
    holds: u64,
    last: Option<ServoStateMsg>,
}

/// One bus cycle's input: the newest command (None before control ever wrote one), and when the
/// next cycle is due (the bus cycle ends before it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusTick {
    pub command: Option<CommandMsg>,
    pub next_ns: u64,
}

/// What one bus cycle gives: the state to publish, and whether to let go of the command board
/// (its command went stale: see `ports::CommandInput`; the goals stay).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusStep {
    pub state: ServoStateMsg,
    pub release_board: bool,
}

impl ActuateTask {
    /// Opens `port`, sets every servo up and starts from their present positions (no jump).
    pub fn open(rt_cfg: &RuntimeSetup, port: &Path) -> Result<Self, RuntimeError> {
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
        let bridge = Bridge::new(
            d,
            map,
            start,
            watchdog_units(d.bus_watchdog_ms),
            crate::config::ms_to_ns(rt_cfg.rt.command_max_age_ms),
        );
        Ok(Self {
            bridge,
            bus,
            cycles: 0,
            overruns: 0,
            holding_cycles: 0,
            holds: 0,
            last: None,
        })
    }

    /// Ends the run (torque off if configured) and reports it.
    pub fn finish(mut self, rt_cfg: &RuntimeSetup) -> Result<BusRun, RuntimeError> {
        let d = &rt_cfg.rt.dynamixel;
        if d.torque_off_on_exit {
            for id in d.ids {
                self.bus.write(id, x::TORQUE_ENABLE, 0)?;
            }
        }
        let s = self.last.unwrap_or_else(|| self.bridge.state());
        let t = &self.bridge.timing;
        Ok(BusRun {
            cycles: self.cycles,
            baud: d.baud,
            bus_rate_hz: d.bus_rate_hz,
            compute_us: LatencySummary::of(&t.compute),
            write_us: LatencySummary::of(&t.write),
            read_us: LatencySummary::of(&t.read),
            cycle_us: LatencySummary::of(&t.cycle),
            overruns: self.overruns,
            holding_cycles: self.holding_cycles,
            holds: self.holds,
            bus_faults: s.bus_faults,
            retries: s.retries,
            recoveries: s.recoveries,
            refused_commands: s.refused_commands,
        })
    }
}

impl Task for ActuateTask {
    type Input<'i> = BusTick;
    type Output = BusStep;

    fn process(&mut self, clock: &impl Clock, tick: BusTick) -> BusStep {
        let now_ns = clock.now_ns();
        let budget = Duration::from_nanos(tick.next_ns.saturating_sub(now_ns));
        let state = self
            .bridge
            .cycle(&mut self.bus, tick.command, now_ns, Instant::now() + budget);
        self.cycles += 1;
        self.holding_cycles += u64::from(state.holding);
        self.holds += u64::from(state.holding != 0 && self.last.is_none_or(|l| l.holding == 0));
        self.overruns += u64::from(clock.now_ns() > tick.next_ns);
        self.last = Some(state);
        BusStep {
            state,
            release_board: state.command_stale != 0,
        }
    }
}

/// Runs the bridge on `port` for `max_cycles` bus cycles (or until SIGINT/SIGTERM). On exit the
/// servos keep the last goal with torque on, unless configured off.
pub fn actuate(
    rt_cfg: &RuntimeSetup,
    port: &Path,
    max_cycles: Option<u64>,
) -> Result<BusRun, RuntimeError> {
    let mut task = ActuateTask::open(rt_cfg, port)?;
    let (ports, _) = rt_cfg.join()?;
    let publ = ports.publisher(topic::SERVO_STATE)?;
    let mut input = CommandInput::new(COMMAND_BOARD_RETRY_CYCLES);
    let schedule = Schedule::every(period_ns(rt_cfg.rt.dynamixel.bus_rate_hz));
    runner::periodic(schedule, max_cycles, |tick| {
        let command = input.poll(&ports, tick.cycle);
        let step = task.process(
            &Monotonic,
            BusTick {
                command,
                next_ns: tick.next_ns,
            },
        );
        publ.send(step.state)?;
        if step.release_board {
            input.release();
        }
        Ok::<_, RuntimeError>(Flow::Continue)
    })?;
    task.finish(rt_cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::serial_line::SerialLine;
    use crate::runtime::servo_plant::ServoPlantTask;
    use crate::runtime::task::SimClock;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    const MS: u64 = 1_000_000;

    fn rt_cfg() -> RuntimeSetup {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config");
        RuntimeSetup::load(&dir.join("rt-dynamixel.toml")).expect("rt-dynamixel.toml loads")
    }

    /// The emulated servos on a real pseudo-terminal, answered on a thread until dropped.
    struct Servos {
        path: std::path::PathBuf,
        stop: Arc<AtomicBool>,
        thread: Option<std::thread::JoinHandle<()>>,
    }

    impl Servos {
        fn start(cfg: &RuntimeSetup) -> Self {
            let line = SerialLine::pty().unwrap();
            let path = line.path().to_path_buf();
            let mut task =
                ServoPlantTask::new(cfg, Vec::new(), crate::runtime::rt::monotonic_ns()).unwrap();
            let stop = Arc::new(AtomicBool::new(false));
            let flag = stop.clone();
            let thread = std::thread::spawn(move || {
                let mut chunk = [0u8; 512];
                let mut got = 0;
                while !flag.load(Ordering::Relaxed) {
                    let step = task.process(&Monotonic, &chunk[..got]);
                    for reply in &step.write {
                        line.write_all(reply).unwrap();
                    }
                    let wait = step
                        .next_due_ns
                        .saturating_sub(crate::runtime::rt::monotonic_ns());
                    got = line
                        .read(
                            &mut chunk,
                            Duration::from_nanos(wait).min(Duration::from_millis(5)),
                        )
                        .unwrap();
                }
            });
            Self {
                path,
                stop,
                thread: Some(thread),
            }
        }
    }

    impl Drop for Servos {
        fn drop(&mut self) {
            self.stop.store(true, Ordering::Relaxed);
            if let Some(t) = self.thread.take() {
                let _ = t.join();
            }
        }
    }

    #[test]
    fn the_bridge_follows_a_fresh_command_holds_a_stale_one_and_counts_its_overruns() {
        let cfg = rt_cfg();
        let servos = Servos::start(&cfg);
        let mut task = ActuateTask::open(&cfg, &servos.path).unwrap();
        let clock = SimClock::at(1_000 * MS);
        let bus_period = period_ns(cfg.rt.dynamixel.bus_rate_hz);
        let tick = |command, now: u64| BusTick {
            command,
            next_ns: now + bus_period,
        };
        let fresh = CommandMsg {
            cycle: 7,
            t_ns: clock.peek(),
            q_mm: [9.0, -7.0],
        };
        let step = task.process(&clock, tick(Some(fresh), clock.peek()));
        assert!(!step.release_board);
        assert_eq!((step.state.holding, step.state.command_stale), (0, 0));
        assert_eq!(step.state.command_cycle, 7, "its goals went out");
        // The same command, older than command_max_age_ms: held and flagged, the board let go.
        clock.advance(crate::config::ms_to_ns(cfg.rt.command_max_age_ms) + MS);
        let stale = task.process(&clock, tick(Some(fresh), clock.peek()));
        assert!(stale.release_board);
        assert_eq!(stale.state.command_stale, 1);
        assert_eq!(stale.state.bus_faults, 0, "a healthy bus");
        // A cycle still running when the next one was due (the clock moves 1 ms while it
        // runs; the next cycle is due 1 ns after it started): an overrun.
        let clock = SimClock::ticking(clock.peek() + MS, MS);
        let fresh = CommandMsg {
            cycle: 8,
            t_ns: clock.peek(),
            ..fresh
        };
        let late = BusTick {
            command: Some(fresh),
            next_ns: clock.peek() + 1,
        };
        let step = task.process(&clock, late);
        assert_eq!(step.state.command_stale, 0, "fresh again");
        let run = task.finish(&cfg).unwrap();
        assert_eq!((run.cycles, run.overruns), (3, 1));
    }
}
