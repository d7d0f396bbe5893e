//! The processes of the real-time deployment, the imperative shell around the same core the
//! lockstep simulator calls: one file per process (`capture`, `infer`, `control`, `plant`,
//! `servo_plant`, `actuate`), the supervisor (`hvs run`) and its recorder. Each process's logic
//! is a [`task::Task`] (the clock and its inputs passed in, its outputs returned), unit-tested
//! under a simulated clock; a [`runner`] runs it (periodic, on frames, on the serial line) on
//! the monotonic clock ([`rt`]) with the services of its instance ([`ports`], the only user of
//! iceoryx2), and stops it cleanly on SIGINT/SIGTERM.

pub mod actuate;
pub mod bridge;
pub mod capture;
pub mod control;
pub mod fault_log;
mod hang_watch;
pub mod infer;
pub mod instance_lock;
pub mod mcap_tap;

pub mod monitor;
pub mod monitor_view;
pub mod plant;
pub mod ports;
pub mod process_faults;

pub mod recorder;
pub mod restart;
pub mod rt;
pub mod runner;
pub mod servo_plant;
pub mod status;
pub mod supervisor;
pub mod task;

use std::path::{Path, PathBuf};
use std::time::Duration;

use self::ports::IpcError;
use crate::config::{self, Checker, Config, ConfigError, RuntimeConfig};
use crate::core::features::NotDetected;
use crate::io::frame_recording::ReplayError;
use crate::io::model::ModelError;
use crate::io::report::ReportError;
use crate::io::v4l2::V4l2Error;

/// Errors of the runtime processes; each keeps its cause.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Camera(#[from] V4l2Error),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error(transparent)]
    Mcap(#[from] crate::io::mcap::McapError),
    #[error(transparent)]
    Line(#[from] crate::io::serial_line::LineError),
    #[error(transparent)]
    Bus(#[from] crate::io::dynamixel::BusError),
    #[error("{port}: servo start-up")]
    ServoSetup {
        port: PathBuf,
        #[source]
        source: crate::io::dynamixel::SetupError,
    },
    #[error("hvs plant --serial did not print its serial line (it printed {line:?})")]
    NoSerialLine { line: String },
    #[error("{file}: the start pose has no servo positions")]
    ServoMap {
        file: PathBuf,
        #[source]
        source: crate::core::kinematics::ServoMapError,
    },
    #[error("{file}: the target view at q* = {target_q_mm:?} mm does not show the feature block")]
    TargetFeatures {
        file: PathBuf,
        target_q_mm: [f64; 2],
        #[source]
        reason: NotDetected,
    },
    #[error("{path}: frames of {got_w} x {got_h} px, but camera.toml has {want_w} x {want_h} px")]
    ReplaySize {
        path: PathBuf,
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error("{device}: streams {got_w} x {got_h} px, but camera.toml's calibration is of a {want_w} x {want_h} px sensor (sensor_px)")]
    SensorSize {
        device: PathBuf,
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error(
        "{device}: this hvs was built without V4L2 support (it is on by default; rebuild without --no-default-features)"
    )]
    NoV4l2 { device: PathBuf },
    #[error("{path}: cannot {op}")]
    Io {
        path: PathBuf,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("instance `{instance}` is already running (process {holder_pid} holds {lock}); stop it or pass another --instance")]
    InstanceBusy {
        instance: String,
        lock: std::path::PathBuf,
        holder_pid: String,
    },
    #[error("no run of instance `{instance}` to monitor: its telemetry service did not appear within {waited_s} s (start `hvs run`, or pass its --instance and --config)")]
    NothingToMonitor { instance: String, waited_s: f64 },
    /// SIGINT or SIGTERM came while the services were being opened (iceoryx2 then gives up the
    /// open with an interrupt); nothing had started.
    #[error("stopped by SIGINT/SIGTERM while opening the services, before any process started")]
    StoppedWhileStarting {
        #[source]
        source: Box<RuntimeError>,
    },
    #[error("cannot start `{command}`")]
    Spawn {
        command: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot start the {name} thread")]
    Thread {
        name: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("the {name} thread stopped before it was ready")]
    ThreadDied { name: &'static str },
    #[error("run stopped: {child} exited ({status})")]
    ChildExited {
        child: &'static str,
        status: std::process::ExitStatus,
    },
    #[error("{child} crashed {crashes_in_a_row} times in a row (last: {status}); not restarted again (rt.toml [supervisor])")]
    CrashLoop {
        child: &'static str,
        crashes_in_a_row: u32,
        status: std::process::ExitStatus,
    },
}

/// What a runtime process is set up from: rt.toml (`rt`), loaded and range-checked, with the
/// robot, camera, scene and controller files of the folder it names (`config`), cross-checked
/// (start pose and target within the tendon limits, frames that fit the frame service).
#[derive(Debug, Clone)]
pub struct RuntimeSetup {
    pub file: PathBuf,
    pub rt: RuntimeConfig,
    pub config: Config,
}

impl RuntimeSetup {
    pub fn load(file: &Path) -> Result<Self, RuntimeError> {
        let rt: RuntimeConfig = config::load_validated(file)?;
        let dir = file.parent().unwrap_or(Path::new(".")).join(&rt.config_dir);
        let config = Config::load_dir(&dir)?;
        let limit = config.robot.tendon_limit_mm;
        let checker = Checker { file };
        for k in 0..2 {
            checker.range(
                &format!("plant.start_q_mm[{k}]"),
                rt.plant.start_q_mm[k],
                -limit,
                limit,
            )?;
            checker.range(
                &format!("target_q_mm[{k}]"),
                rt.target_q_mm[k],
                -limit,
                limit,
            )?;
        }
        ports::check_frame_size(config.camera.width_px, config.camera.height_px)?;
        Ok(Self {
            file: file.to_path_buf(),
            rt,
            config,
        })
    }

    /// This process's node on the instance's services (after removing dead nodes' resources;
    /// returns how many there were).
    pub fn join(&self) -> Result<(ports::Instance, usize), ports::IpcError> {
        ports::Instance::join(&self.rt.instance, self.rt.telemetry_depth)
    }

    /// The instance's services as `opening` says (an observer creates nothing).
    pub fn reach(&self, opening: ports::Opening) -> Result<ports::Instance, ports::IpcError> {
        ports::Instance::reach(&self.rt.instance, self.rt.telemetry_depth, opening)
    }
}

/// Longest a waiting consumer sleeps on its wake-up event before it checks for a stop request.
pub const WAKEUP_TIMEOUT: Duration = Duration::from_millis(50);

/// Logs how the scheduling set-up went: info when everything asked for was granted, a warning
/// (once) when the process runs best-effort.
fn log_rt_status(process: &str, status: &rt::RtStatus) {
    if status.best_effort.is_empty() {
        tracing::info!("{process}: {}", status.describe());
    } else {
        tracing::warn!("{process}: {}", status.describe());
    }
}

/// An error and its causes on one line (`a: b: c`), for log messages.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        out.push_str(": ");
        out.push_str(&c.to_string());
        cause = c.source();
    }
    out
}
