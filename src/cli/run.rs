//! `hvs run`: the real-time deployment, its processes launched and supervised.

use std::path::PathBuf;

use anyhow::{bail, Result};

use super::runtime_args::RuntimeArgs;
use hvs::config::Method;
use hvs::io::mcap::FrameSelection;
use hvs::io::report;
use hvs::runtime::supervisor::Recordings;

/// Launch and supervise plant, capture, the estimators and control as separate processes;
/// record telemetry; stop after --duration-s or on SIGINT/SIGTERM.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    #[arg(long, default_value = "hvs")]
    pub method: Method,
    #[arg(long, default_value_t = 15.0)]
    pub duration_s: f64,
    /// Output folder (default runs/rt-<method>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Record every input of the control process (estimates with their arrival cycle, clock
    /// readings, actuator readbacks) and its commands and decisions into DIR (`hvs replay DIR`).
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Record the camera's frames (with their poses), every decision, its latency stages, the
    /// status each second and the faults into an MCAP file (default: run.mcap in the output
    /// folder), written by a thread of the supervisor off the control loop's CPU.
    #[arg(long, num_args = 0..=1, value_name = "FILE")]
    pub mcap: Option<Option<PathBuf>>,
    /// With --mcap: which frames to keep, `every`, `none` or every Nth (e.g. 10).
    #[arg(long, default_value = "every", value_parser = FrameSelection::parse, requires = "mcap")]
    pub mcap_frames: FrameSelection,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        rt,
        method,
        duration_s,
        out,
        record,
        mcap,
        mcap_frames,
    } = args;
    if !(duration_s.is_finite() && duration_s > 0.0) {
        bail!("--duration-s {duration_s}: must be a positive number of seconds");
    }
    let runtime = rt.load()?;
    let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/rt-{}", method.name())));
    let recordings = Recordings {
        record,
        mcap: mcap.map(|file| (file.unwrap_or_else(|| out.join("run.mcap")), mcap_frames)),
    };
    let r =
        hvs::runtime::supervisor::run_recording(&runtime, method, duration_s, &out, &recordings)?;
    println!(
        "hvs run ({}): {} decisions in {:.1} s, telemetry lost {}, estimator restarts {}, final |q - q*|_inf {:.4} mm: {}",
        r.method,
        r.decisions,
        r.duration_s,
        r.telemetry_lost,
        r.estimator_restarts,
        r.metrics.final_q_error_mm,
        if r.metrics.task_completed { "completed" } else { "NOT completed" }
    );
    for (m, p50, p99) in &r.capture_to_command_ms {
        println!("capture -> command ({m}): p50 {p50:.2} ms, p99 {p99:.2} ms");
    }
    if !r.latency_stages_us.is_empty() {
        println!("latency by stage (applied decisions):");
        print!("{}", report::stages::stage_table_text(&r.latency_stages_us));
    }
    println!("outputs in {}", out.display());
    Ok(())
}
