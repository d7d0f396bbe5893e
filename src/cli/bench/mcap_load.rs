//! `hvs bench latency --with-mcap`: while the loop is measured, an MCAP recording is written as
//! `hvs run --mcap` writes it: `hvs capture` renders frames into the bench's instance at camera
//! rate, and in this process the supervisor's recorder ([`McapTap`], off the loop's CPU) writes
//! them with every decision the loop publishes, handed on by a telemetry thread as the
//! supervisor hands them.

use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use hvs::io::mcap::FrameSelection;
use hvs::runtime::mcap_tap::{McapTap, RowFeed, TapReport};
use hvs::runtime::ports::{self, topic};
use hvs::runtime::recorder::Recording;
use hvs::runtime::{RuntimeSetup, WAKEUP_TIMEOUT};

/// The recording beside the measured loop.
pub struct McapLoad {
    capture: Child,
    stop: Arc<AtomicBool>,
    feeder: JoinHandle<Result<(TapReport, u64)>>,
    path: PathBuf,
}

impl McapLoad {
    /// Starts `hvs capture` on `runtime`'s instance (`config` is its file) and the recorder
    /// into `path`.
    pub fn start(runtime: &RuntimeSetup, config: &Path, path: &Path) -> Result<Self> {
        let exe = std::env::current_exe().context("finding the hvs executable")?;
        let capture = std::process::Command::new(exe)
            .args(["capture", "--instance", &runtime.rt.instance])
            .arg("--config")
            .arg(config)
            .stdout(std::process::Stdio::null())
            .spawn()
            .context("starting hvs capture")?;
        let tap = McapTap::start(runtime, path, FrameSelection::Every, Default::default())?;
        let stop = Arc::new(AtomicBool::new(false));
        let (rt, flag) = (runtime.clone(), stop.clone());
        let feeder = std::thread::Builder::new()
            .name("mcap-feed".into())
            .spawn(move || feed(&rt, tap, &flag))
            .context("starting the telemetry thread")?;
        Ok(Self {
            capture,
            stop,
            feeder,
            path: path.to_path_buf(),
        })
    }

    /// Stops capture and the recorder; what the file holds, printed.
    pub fn finish(mut self) -> Result<serde_json::Value> {
        let _ = self.capture.kill();
        let _ = self.capture.wait();
        self.stop.store(true, Ordering::Relaxed);
        let (report, decisions) = (self.feeder.join())
            .map_err(|_| anyhow::anyhow!("the MCAP telemetry thread panicked"))??;
        let bytes = std::fs::metadata(&self.path).map_or(0, |m| m.len());
        println!(
            "MCAP recording beside the loop: {} frames ({} missed), {decisions} decisions, {:.1} MB",
            report.frames_seen,
            report.frames_missed,
            bytes as f64 / 1e6
        );
        let _ = std::fs::remove_file(&self.path);
        Ok(serde_json::json!({
            "frames": report.frames_seen,
            "frames_missed": report.frames_missed,
            "decisions": decisions,
            "bytes": bytes,
        }))
    }
}

/// The supervisor's part: the loop's telemetry into rows, each final row to the recorder.
fn feed(rt: &RuntimeSetup, tap: McapTap, stop: &AtomicBool) -> Result<(TapReport, u64)> {
    let instance = ports::Instance::quiet(&rt.rt.instance, rt.rt.telemetry_depth)?;
    let telemetry = instance.subscriber(topic::TELEMETRY)?;
    let wakeup = instance.listener(topic::TELEMETRY)?;
    let mut rec = Recording::new(rt.rt.plant.start_q_mm);
    let mut rows = RowFeed::default();
    while !stop.load(Ordering::Relaxed) {
        wakeup.wait(WAKEUP_TIMEOUT)?;
        while let Some(s) = telemetry.receive()? {
            rec.push(*s.payload());
        }
        rows.hand(&tap, &rec, rt.rt.target_q_mm, false);
    }
    rows.hand(&tap, &rec, rt.rt.target_q_mm, true);
    Ok((tap.finish()?, rec.rows.len() as u64))
}
