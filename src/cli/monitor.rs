//! `hvs monitor`: follow a running `hvs run` from another terminal (read-only).

use std::io::IsTerminal;

use anyhow::{bail, Result};
use hvs::runtime::monitor::{self, Display};

use super::runtime_args::RuntimeArgs;

/// Attach read-only to a running instance (as one more subscriber of its telemetry: the
/// control loop is not touched) and show its state live: `hvs run`'s status line each second,
/// or on a terminal a small view (method, SAD and |q - q*| sparklines, wake-up latency
/// histogram). Ends when the run ends; Ctrl-C detaches. Pass the run's --config (its target and
/// tolerance) and --instance.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Seconds to wait for the run's services to appear.
    #[arg(long, default_value_t = 10.0)]
    pub wait_s: f64,
    /// Status lines even on a terminal.
    #[arg(long)]
    pub plain: bool,
}

pub fn run(args: Args) -> Result<()> {
    if !(args.wait_s.is_finite() && args.wait_s >= 0.0) {
        bail!(
            "--wait-s {}: must be a non-negative number of seconds",
            args.wait_s
        );
    }
    let runtime = args.rt.load()?;
    let stdout = std::io::stdout();
    let dumb = std::env::var("TERM").is_ok_and(|t| t == "dumb");
    let display = if args.plain || dumb || !stdout.is_terminal() {
        Display::Lines
    } else {
        Display::Terminal
    };
    monitor::monitor(&runtime, args.wait_s, display, &mut stdout.lock())?;
    Ok(())
}
