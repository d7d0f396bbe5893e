//! `hvs bench servo`: the bus cycle of the servo bridge (one SYNC WRITE of Goal Position to four
//! XL430s, one SYNC READ of their Present Position) through the emulator on a pty, at each baud
//! rate, against the wire-time lower bound of the same packets (10 bits a byte, Return Delay Time
//! 0): p50 / p99 / max, their ratio to the bound, and the bus rate the p99 leaves room for.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use hvs::core::dynamixel::protocol::{self, STATUS_OVERHEAD};
use hvs::core::dynamixel::xl430 as x;
use hvs::io::dynamixel::{self as dxl, Bus, ReplyTiming, SetupParams};
use hvs::io::report;

/// Round trips before the measured ones (the pty and the emulator settle).
const WARMUP: usize = 20;
/// Reply margin of the bench's driver (us): generous, so that a slow reply is measured rather
/// than cut off.
const MARGIN_US: u64 = 50_000;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bus rates to measure.
    #[arg(long, value_delimiter = ',', default_values_t = [57_600u32, 1_000_000])]
    pub baud: Vec<u32>,
    /// Measured round trips per rate.
    #[arg(long, default_value_t = 500)]
    pub cycles: usize,
    /// The emulator's rt.toml (its servos and start pose; the baud rate is set per run).
    #[arg(long, default_value = "rt-config/rt.toml")]
    pub config: PathBuf,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// One rate's figures.
#[derive(Debug, Clone, serde::Serialize)]
struct RateStats {
    baud: u32,
    /// Bytes on the wire per cycle: the SYNC WRITE, the SYNC READ and the four status packets.
    wire_bytes: usize,
    wire_bound_us: f64,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
    p50_over_bound: f64,
    p99_over_bound: f64,
    /// The bus rate a cycle of p99 length leaves room for.
    max_bus_rate_hz: f64,
    failed_cycles: usize,
}

/// `hvs plant --serial --baud B` on a new pty, killed when dropped.
struct Emulator(Child);

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start_emulator(config: &Path, baud: u32) -> Result<(Emulator, PathBuf)> {
    let exe = std::env::current_exe().context("finding the hvs binary")?;
    let instance = format!("bench-servo-{}-{baud}", std::process::id());
    let mut child = Command::new(exe)
        .args(["plant", "--serial", "--baud", &baud.to_string()])
        .args(["--instance", &instance, "--config"])
        .arg(config)
        .stdout(Stdio::piped())
        .spawn()
        .context("starting hvs plant --serial")?;
    let mut line = String::new();
    BufReader::new(child.stdout.take().context("the emulator's stdout")?).read_line(&mut line)?;
    let emulator = Emulator(child);
    let Some(path) = line.trim().strip_prefix("serial bus: ") else {
        bail!("hvs plant --serial printed {line:?}, not its serial bus");
    };
    Ok((emulator, PathBuf::from(path)))
}

/// Wire bytes of one bus cycle of `ids` (the packets the driver builds, and the replies).
fn cycle_bytes(ids: &[u8; 4]) -> Result<usize> {
    let mut buf = [0u8; 256];
    let p = x::GOAL_POSITION;
    let entries = ids.map(|id| (id, 2048u32.to_le_bytes()));
    let write = protocol::sync_write(&mut buf, p.address, &entries)?;
    let read = protocol::sync_read(&mut buf, x::PRESENT_POSITION.address, 4, ids)?;
    Ok(write + read + ids.len() * (STATUS_OVERHEAD + usize::from(x::PRESENT_POSITION.size)))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = ((p / 100.0) * sorted.len() as f64).ceil().max(1.0) as usize;
    sorted[rank.min(sorted.len()) - 1]
}

fn measure(config: &Path, baud: u32, cycles: usize) -> Result<RateStats> {
    let (_emulator, port) = start_emulator(config, baud)?;
    let timing = ReplyTiming {
        baud,
        return_delay_us: 500,
        margin_us: MARGIN_US,
    };
    let mut bus = Bus::open(&port, timing)?;
    let ids = [1u8, 2, 3, 4];
    let setup = SetupParams {
        travel_ticks: (0, 0),
        bus_watchdog: 0,
    };
    let mut goals = [(0u8, 0u32); 4];
    for (k, id) in ids.iter().enumerate() {
        dxl::set_up(&mut bus, *id, &setup)?;
        goals[k] = (*id, bus.read(*id, x::PRESENT_POSITION)?);
    }
    bus.timing.return_delay_us = 0;
    let (mut rtt_us, mut failed) = (Vec::with_capacity(cycles), 0);
    for i in 0..WARMUP + cycles {
        let t0 = Instant::now();
        bus.sync_write4(x::GOAL_POSITION, &goals)?;
        let replies = bus.sync_read(x::PRESENT_POSITION.address, 4, &ids)?;
        let dt = t0.elapsed();
        if replies.iter().any(Result::is_err) {
            failed += 1;
        } else if i >= WARMUP {
            rtt_us.push(dt.as_secs_f64() * 1e6);
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    if rtt_us.is_empty() {
        bail!("{}: no complete bus cycle at {baud} baud", port.display());
    }
    rtt_us.sort_by(f64::total_cmp);
    let wire_bytes = cycle_bytes(&ids)?;
    let bound = wire_bytes as f64 * 10.0 * 1e6 / f64::from(baud);
    let (p50, p99) = (percentile(&rtt_us, 50.0), percentile(&rtt_us, 99.0));
    Ok(RateStats {
        baud,
        wire_bytes,
        wire_bound_us: bound,
        p50_us: p50,
        p99_us: p99,
        max_us: *rtt_us.last().expect("not empty"),
        p50_over_bound: p50 / bound,
        p99_over_bound: p99 / bound,
        max_bus_rate_hz: 1e6 / p99,
        failed_cycles: failed,
    })
}

pub fn run(args: Args) -> Result<()> {
    if !args.config.exists() {
        bail!(
            "--config {}: not found (run from the repository's top folder, or name an rt.toml)",
            args.config.display()
        );
    }
    let mut all = Vec::new();
    println!("bus cycle: SYNC WRITE (Goal Position) + SYNC READ (Present Position) of 4 XL430, emulated on a pty");
    println!("    baud  bytes  wire bound   p50 us   p99 us   max us  p50/bound  p99/bound  bus rate <=  failed");
    for &baud in &args.baud {
        let s = measure(&args.config, baud, args.cycles)?;
        println!(
            "{:>8}  {:>5}  {:>8.0} us  {:>7.0}  {:>7.0}  {:>7.0}  {:>8.2}x  {:>8.2}x  {:>8.0} Hz  {:>6}",
            s.baud,
            s.wire_bytes,
            s.wire_bound_us,
            s.p50_us,
            s.p99_us,
            s.max_us,
            s.p50_over_bound,
            s.p99_over_bound,
            s.max_bus_rate_hz,
            s.failed_cycles
        );
        all.push(s);
    }
    if let Some(dir) = args.out {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        report::write_json(&dir.join("bench-servo.json"), &all)?;
    }
    Ok(())
}
