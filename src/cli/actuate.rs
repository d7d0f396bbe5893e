//! `hvs actuate`: the servo bridge process.

use std::path::PathBuf;

use anyhow::{bail, Result};

use super::runtime_args::RuntimeArgs;
use hvs::io::report;

/// Runtime process: the servo bridge. Reads the command blackboard at the bus rate, one SYNC WRITE
/// of Goal Position and one SYNC READ of Present Position per bus cycle, publishes the measured
/// tendons and the servos' health (service hvs/<instance>/servo-state).
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// The bus adapter's device or the emulator's pty (default: rt.toml [dynamixel] port).
    #[arg(long)]
    pub port: Option<PathBuf>,
    /// Stop after this many bus cycles.
    #[arg(long)]
    pub cycles: Option<u64>,
    /// Write the bus timing (compute / write / read / cycle percentiles) and the fault counts
    /// as JSON here.
    #[arg(long)]
    pub timing_out: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let runtime = args.rt.load()?;
    let Some(port) = args.port.or_else(|| runtime.rt.dynamixel.port.clone()) else {
        bail!("--port: no serial port given and rt.toml's [dynamixel] names none");
    };
    let run = hvs::runtime::actuate::actuate(&runtime, &port, args.cycles)?;
    tracing::info!(
        "actuate: {} bus cycles, cycle p50 {:.0} us p99 {:.0} us, {} bus faults, {} retries, {} recoveries",
        run.cycles,
        run.cycle_us.p50,
        run.cycle_us.p99,
        run.bus_faults,
        run.retries,
        run.recoveries
    );
    if let Some(path) = args.timing_out {
        report::write_json(&path, &run)?;
    }
    Ok(())
}
