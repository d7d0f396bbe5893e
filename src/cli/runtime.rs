//! The runtime's processes (`hvs plant`, `capture`, `infer`, `control`) and their supervisor
//! (`hvs run`).

use std::path::PathBuf;

use anyhow::{bail, Result};

use hvs::config::Method;
use hvs::core::hybrid::MethodId;
use hvs::io::report;
use hvs::runtime::capture::CaptureSource;

/// The runtime processes' common arguments: which rt.toml, and which instance of it.
#[derive(clap::Args, Debug)]
pub struct RuntimeArgs {
    #[arg(long, default_value = "rt-config/rt.toml")]
    pub config: PathBuf,
    /// Override the instance name of rt.toml (the prefix of its shared-memory services).
    #[arg(long)]
    pub instance: Option<String>,
}

impl RuntimeArgs {
    pub fn load(self) -> Result<hvs::runtime::RuntimeSetup> {
        let mut runtime = hvs::runtime::RuntimeSetup::load(&self.config)?;
        if let Some(name) = self.instance {
            if !hvs::config::valid_name(&name) {
                bail!("--instance {name:?}: use [A-Za-z0-9_-]");
            }
            runtime.rt.instance = name;
        }
        Ok(runtime)
    }
}

/// Runtime process: the camera. By default renders the view at the newest plant state
/// (service hvs/<instance>/plant) straight into shared memory and publishes it
/// (hvs/<instance>/frames) at camera_fps. Stops on SIGINT/SIGTERM, after --frames, or at the
/// end of a replay.
#[derive(clap::Args, Debug)]
pub struct CaptureArgs {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Publish a recording made with --record instead of rendering.
    #[arg(long, conflicts_with = "v4l2")]
    pub replay: Option<PathBuf>,
    /// Capture from this V4L2 device (e.g. /dev/video0); needs a build with --features v4l2.
    #[arg(long)]
    pub v4l2: Option<PathBuf>,
    /// Also append every published frame to this recording (replay it with --replay).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// On exit, write the faults injected (rt.toml's fault plan) to this JSON file.
    #[arg(long)]
    pub fault_log: Option<PathBuf>,
}

/// Runtime process: the simulated TDCR (servo lag), commands in, plant state out.
#[derive(clap::Args, Debug)]
pub struct PlantArgs {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Emulate rt.toml's [dynamixel] servos behind a serial line: a new pseudo-terminal (its path
    /// is printed as `serial bus: /dev/pts/N`), or the device given; the servo positions drive
    /// the simulated robot.
    #[arg(long, num_args = 0..=1, value_name = "PATH")]
    pub serial: Option<Option<PathBuf>>,
    /// With --serial: inject a fault into the emulated servos' replies, KIND@ID:AFTER+COUNT
    /// (KIND drop, crc, delay, hwerror or disconnect; ID a servo or *; COUNT replies after the
    /// first AFTER), e.g. `drop@2:100+5`. Repeatable.
    #[arg(long = "fault", requires = "serial")]
    pub faults: Vec<hvs::core::dynamixel::faults::Fault>,
    /// With --serial: emulate the bus at this rate instead of rt.toml's [dynamixel] baud.
    #[arg(long, requires = "serial")]
    pub baud: Option<u32>,
    /// On exit, write the disturbances and faults injected and the stale or refused commands
    /// seen to this JSON file.
    #[arg(long)]
    pub fault_log: Option<PathBuf>,
}

/// Runtime process: one estimator on every new frame (read in place), estimates out.
#[derive(clap::Args, Debug)]
pub struct InferArgs {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// ibvs or dlbvs.
    #[arg(long)]
    pub method: Method,
    /// On exit, write the faults injected and the frames refused to this JSON file.
    #[arg(long)]
    pub fault_log: Option<PathBuf>,
}

/// Runtime process: the real-time control loop (SCHED_FIFO from rt.toml when permitted).
#[derive(clap::Args, Debug)]
pub struct ControlArgs {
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

/// Launch and supervise plant, capture, the estimators and control as separate processes;
/// record telemetry; stop after --duration-s or on SIGINT/SIGTERM.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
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
}

/// Runtime process: the servo bridge. Reads the command blackboard at the bus rate, one SYNC WRITE
/// of Goal Position and one SYNC READ of Present Position per bus cycle, publishes the measured
/// tendons and the servos' health (service hvs/<instance>/servo-state).
#[derive(clap::Args, Debug)]
pub struct ActuateArgs {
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

pub fn actuate(args: ActuateArgs) -> Result<()> {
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

pub fn plant(args: PlantArgs) -> Result<()> {
    let mut runtime = args.rt.load()?;
    if let Some(baud) = args.baud {
        if hvs::core::dynamixel::xl430::baud_code(baud).is_none() {
            bail!("--baud {baud}: not a rate of the XL430 (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000, 4500000)");
        }
        runtime.rt.dynamixel.baud = baud;
    }
    let r = match args.serial {
        None => hvs::runtime::plant::plant(&runtime, None)?,
        Some(device) => {
            hvs::runtime::servo_plant::plant_serial(&runtime, device.as_deref(), args.faults, None)?
        }
    };
    if let Some(path) = args.fault_log {
        report::write_json(&path, &r.log)?;
    }
    Ok(())
}

pub fn infer(args: InferArgs) -> Result<()> {
    let runtime = args.rt.load()?;
    let id = match args.method {
        Method::Ibvs => MethodId::Ibvs,
        Method::Dlbvs => MethodId::Dlbvs,
        Method::Hvs => bail!("--method: infer runs one estimator (ibvs or dlbvs)"),
    };
    let r = hvs::runtime::infer::infer(&runtime, id, None)?;
    if let Some(path) = args.fault_log {
        report::write_json(&path, &r.log)?;
    }
    Ok(())
}

pub fn control(args: ControlArgs) -> Result<()> {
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

pub fn run(args: RunArgs) -> Result<()> {
    let RunArgs {
        rt,
        method,
        duration_s,
        out,
        record,
    } = args;
    if !(duration_s.is_finite() && duration_s > 0.0) {
        bail!("--duration-s {duration_s}: must be a positive number of seconds");
    }
    let runtime = rt.load()?;
    let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/rt-{}", method.name())));
    let r = hvs::runtime::supervisor::run_recording(
        &runtime,
        method,
        duration_s,
        &out,
        record.as_deref(),
    )?;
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

pub fn capture(args: CaptureArgs) -> Result<()> {
    let CaptureArgs {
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
    let r = hvs::runtime::capture::capture(&runtime, &source, record.as_deref(), frames)?;
    tracing::info!("capture: published {} frames", r.published);
    if let Some(path) = fault_log {
        report::write_json(&path, &r.log)?;
    }
    Ok(())
}
