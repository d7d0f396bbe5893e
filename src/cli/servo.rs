//! `hvs servo scan|ping|read|write|move|reboot`: the wiring check a lab runs first, straight on
//! the bus (stop `hvs actuate` before: one process owns the port).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use hvs::core::dynamixel::protocol::{HardwareError, MAX_ID};
use hvs::core::dynamixel::xl430::{self as x, Register};
use hvs::io::dynamixel::{Bus, BusError, ReplyTiming};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The bus adapter's device (e.g. /dev/ttyUSB0) or the emulator's pty.
    #[arg(long, global = true, default_value = "/dev/ttyUSB0")]
    port: PathBuf,
    /// Bus rate (the XL430's factory setting is 57600).
    #[arg(long, global = true, default_value_t = 57_600)]
    baud: u32,
    /// Added to each reply's wire time for its timeout (the USB latency timer first of all).
    #[arg(long, global = true, default_value_t = 20_000)]
    margin_us: u64,
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Subcommand, Debug)]
enum Command {
    /// Ping every ID (or FIRST..=LAST) and show each servo that answers.
    Scan {
        #[arg(long, default_value_t = 0)]
        first: u8,
        #[arg(long, default_value_t = MAX_ID)]
        last: u8,
    },
    /// Ping servos and show them.
    Ping { ids: Vec<u8> },
    /// Read a register by name (e.g. present_position, hardware_error_status).
    Read { id: u8, register: String },
    /// Write a register by name (EEPROM registers only with torque off).
    Write {
        id: u8,
        register: String,
        value: u32,
    },
    /// Turn torque on and move to a goal (ticks) within the servo's position limits; waits until
    /// it is there.
    Move {
        id: u8,
        ticks: u32,
        /// Give up after this long.
        #[arg(long, default_value_t = 3_000)]
        timeout_ms: u64,
    },
    /// Reboot servos (clears a hardware error; torque comes back off).
    Reboot { ids: Vec<u8> },
}

pub fn run(args: Args) -> Result<()> {
    let timing = ReplyTiming {
        baud: args.baud,
        // Unknown until read: the factory Return Delay Time (250 x 2 us).
        return_delay_us: 500,
        margin_us: args.margin_us,
    };
    let mut bus = Bus::open(&args.port, timing)?;
    match args.command {
        Command::Scan { first, last } => scan(&mut bus, first, last.min(MAX_ID)),
        Command::Ping { ids } => {
            println!("{HEADER}");
            for id in ids {
                println!("{}", status(&mut bus, id)?);
            }
            Ok(())
        }
        Command::Read { id, register } => {
            let reg = named(&register)?;
            let v = bus.ask(|b| b.read(id, reg))?;
            println!("servo {id}: {} = {}", reg.name, shown(reg, v));
            Ok(())
        }
        Command::Write {
            id,
            register,
            value,
        } => {
            let reg = named(&register)?;
            bus.ask(|b| b.write(id, reg, value)).with_context(|| {
                if reg.eeprom() {
                    format!("{} is in EEPROM: write it with torque off", reg.name)
                } else {
                    format!("writing {} = {value}", reg.name)
                }
            })?;
            println!("servo {id}: {} = {value}", reg.name);
            Ok(())
        }
        Command::Move {
            id,
            ticks,
            timeout_ms,
        } => move_to(&mut bus, id, ticks, Duration::from_millis(timeout_ms)),
        Command::Reboot { ids } => {
            for id in ids {
                bus.ask(|b| b.reboot(id))?;
                println!("servo {id}: rebooted (torque off)");
            }
            Ok(())
        }
    }
}

fn named(name: &str) -> Result<Register> {
    x::register(name).with_context(|| {
        let known: Vec<String> = x::REGISTERS
            .iter()
            .map(|r| r.name.to_lowercase().replace(' ', "_"))
            .collect();
        format!("no register `{name}` (known: {})", known.join(", "))
    })
}

/// A register's value as people read it (signed where the e-Manual says so).
fn shown(reg: Register, v: u32) -> String {
    match reg {
        r if r == x::PRESENT_POSITION || r == x::PRESENT_VELOCITY || r == x::GOAL_VELOCITY => {
            (v as i32).to_string()
        }
        r if r == x::PRESENT_LOAD => format!("{} (0.1 %)", v as u16 as i16),
        r if r == x::HARDWARE_ERROR_STATUS => format!("{v:#04x} ({})", errors(v as u8)),
        r if r == x::PRESENT_TEMPERATURE => format!("{v} C"),
        r if r == x::PRESENT_INPUT_VOLTAGE => format!("{:.1} V", f64::from(v) / 10.0),
        r if r == x::BUS_WATCHDOG && v == u32::from(x::BUS_WATCHDOG_FIRED) => {
            "-1 (fired: goals refused until it is written 0)".into()
        }
        _ => v.to_string(),
    }
}

fn errors(e: u8) -> String {
    let names: Vec<&str> = HardwareError(e).names().collect();
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}

const HEADER: &str =
    "  ID  model        fw  mode               position  temp  torque  hardware error";

/// One line per servo: ID, model, firmware, mode, position, temperature, torque, errors.
fn status(bus: &mut Bus, id: u8) -> Result<String, BusError> {
    let (model, fw) = bus.ask(|b| b.ping(id))?;
    let model = match model {
        x::MODEL_XL430_W250 => "XL430-W250".to_string(),
        m => format!("model {m}"),
    };
    let mode = match bus.ask(|b| b.read(id, x::OPERATING_MODE))? {
        0 => "current".to_string(),
        1 => "velocity".into(),
        3 => "position".into(),
        4 => "extended position".into(),
        16 => "PWM".into(),
        m => format!("mode {m}"),
    };
    let position = bus.ask(|b| b.read(id, x::PRESENT_POSITION))? as i32;
    let temp = bus.ask(|b| b.read(id, x::PRESENT_TEMPERATURE))?;
    let torque = if bus.ask(|b| b.read(id, x::TORQUE_ENABLE))? == 1 {
        "on"
    } else {
        "off"
    };
    let error = bus.ask(|b| b.read(id, x::HARDWARE_ERROR_STATUS))? as u8;
    Ok(format!(
        "{id:>4}  {model:<11}  {fw:>2}  {mode:<17}  {position:>8}  {temp:>2} C  {torque:<6}  {}",
        errors(error)
    ))
}

fn scan(bus: &mut Bus, first: u8, last: u8) -> Result<()> {
    let mut found = 0;
    println!("{HEADER}");
    for id in first..=last {
        match bus.ping(id) {
            Ok(_) => {
                println!("{}", status(bus, id)?);
                found += 1;
            }
            Err(e) if e.is_transient() => {}
            Err(e) => return Err(e.into()),
        }
    }
    let port = bus.path().display().to_string();
    let baud = bus.timing.baud;
    if found == 0 {
        bail!("{port}: no servo answered at {baud} baud (IDs {first}..={last}): check power, wiring and the baud rate (factory 57600)");
    }
    println!("{found} servo(s) on {port} at {baud} baud");
    Ok(())
}

fn move_to(bus: &mut Bus, id: u8, ticks: u32, timeout: Duration) -> Result<()> {
    let min = bus.ask(|b| b.read(id, x::MIN_POSITION_LIMIT))?;
    let max = bus.ask(|b| b.read(id, x::MAX_POSITION_LIMIT))?;
    if !(min..=max).contains(&ticks) {
        bail!("servo {id}: goal {ticks} is outside its position limits {min}..={max}");
    }
    bus.ask(|b| b.write(id, x::TORQUE_ENABLE, 1))?;
    bus.ask(|b| b.write(id, x::GOAL_POSITION, ticks))?;
    let t0 = Instant::now();
    loop {
        let present = bus.ask(|b| b.read(id, x::PRESENT_POSITION))? as i32;
        if present.abs_diff(ticks as i32) <= 1 {
            println!(
                "servo {id}: at {present} (goal {ticks}) after {} ms",
                t0.elapsed().as_millis()
            );
            return Ok(());
        }
        if t0.elapsed() > timeout {
            bail!(
                "servo {id}: at {present} after {} ms, goal {ticks} not reached (load on the tendon? hardware error: {})",
                timeout.as_millis(),
                errors(bus.ask(|b| b.read(id, x::HARDWARE_ERROR_STATUS))? as u8)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}
