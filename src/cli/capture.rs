//! `hvs capture`: the camera process.

use std::path::PathBuf;

use anyhow::Result;

use super::runtime_args::RuntimeArgs;
use hvs::runtime::capture::CaptureSource;

/// Runtime process: the camera. By default renders the view at the newest plant state
/// (service hvs/<instance>/plant) straight into shared memory and publishes it
/// (hvs/<instance>/frames) at camera_fps. Stops on SIGINT/SIGTERM, after --frames, or at the
/// end of a replay.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Publish a recording made with --record instead of rendering.
    #[arg(long, conflicts_with = "v4l2")]
    pub replay: Option<PathBuf>,
    /// Capture from this V4L2 device (e.g. /dev/video0); needs the cargo feature v4l2 (on by default).
    #[arg(long)]
    pub v4l2: Option<PathBuf>,
    /// Also append every published frame to this recording (replay it with --replay).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// On exit, write the faults injected (rt.toml's fault plan) to this JSON file.
    #[arg(long)]
    pub fault_log: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        rt,
        frames,
        replay,
        v4l2,
        record,
        fault_log,
    } = args;
    let runtime = rt.load()?;
    let source = match (replay, v4l2) {
        (Some(file), _) => CaptureSource::Replay(file),
        (None, Some(device)) => CaptureSource::V4l2(device),
        (None, None) => CaptureSource::Render,
    };
    let r = hvs::runtime::capture::capture(
        &runtime,
        &source,
        record.as_deref(),
        frames,
        fault_log.as_deref(),
    )?;
    tracing::info!("capture: published {} frames", r.published);
    Ok(())
}
