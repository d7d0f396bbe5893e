//! `hvs control`: the real-time control loop process.

use std::path::PathBuf;

use anyhow::Result;

use super::runtime_args::RuntimeArgs;
use hvs::config::Method;
use hvs::io::report;

/// Runtime process: the real-time control loop (SCHED_FIFO from rt.toml when permitted).
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// hvs, ibvs or dlbvs (the arbiter's policy).
    #[arg(long, default_value = "hvs")]
    pub method: Method,
    /// Stop after this many cycles.
    #[arg(long)]
    pub cycles: Option<u64>,
    /// Write the loop's timing (latency histogram figures, overruns) as JSON here.
    #[arg(long)]
    pub timing_out: Option<PathBuf>,
    /// Record the control task's inputs and outputs into DIR/control-N (`hvs replay DIR`).
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let runtime = args.rt.load()?;
    let timing =
        hvs::runtime::control::control(&runtime, args.method, args.cycles, args.record.as_deref())?;
    tracing::info!(
        "control: {} cycles, wake-up p50 {} us p99 {} us max {:.0} us, {} overruns",
        timing.cycles,
        timing.wake_latency_us.p50,
        timing.wake_latency_us.p99,
        timing.wake_latency_us.max,
        timing.overruns
    );
    if let Some(path) = args.timing_out {
        report::write_json(&path, &timing)?;
    }
    Ok(())
}
