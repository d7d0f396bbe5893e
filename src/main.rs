//! The `hvs` command line: parses the arguments and dispatches to `cli::<subcommand>::run`.

use clap::{Parser, Subcommand};

mod cli;

/// Hybrid visual servoing of a tendon-driven continuum robot.
#[derive(Parser)]
#[command(name = "hvs", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Lockstep simulation of a scenario: render -> estimate -> apply, one iteration at a time.
    /// Writes telemetry.csv, timing.csv, summary.json and plot.png per run.
    Sim(cli::sim::Args),
    /// Render the tip camera's view at a tendon configuration to a PNG.
    Render(cli::render::Args),
    /// Generate (or resume) the DLBVS training set: the paper's spiral plus random-target samples,
    /// with moving-light shadows and black occlusions (format: see src/sim/dataset.rs).
    Dataset(cli::dataset::Args),
    /// Check a DLBVS model: load it through tract, run the exporter's reference pairs, compare
    /// with onnxruntime and torch, and compare the pre-processing. Fails above the tolerance.
    ModelCheck(cli::model_check::Args),
    /// Benchmarks. `hvs bench dlbvs`: tract inference per frame (one thread) against
    /// onnxruntime on the same ONNX in the same run (needs tools/requirements.txt installed).
    Bench(cli::bench::Args),
    /// Table 2 (Markdown) and the paper-style figure of each scenario from saved runs: every
    /// folder at or below RUN that holds a summary.json and telemetry.csv.
    Report(cli::report::Args),
    /// Seeded random starts and start/target pairs run with every method of the scenario;
    /// completion rate per method (sweep.md, sweep.json; no per-run files).
    Sweep(cli::sweep::Args),
    /// Runtime process: the camera. By default renders the view at the newest plant state
    /// (service hvs/<instance>/plant) straight into shared memory and publishes it
    /// (hvs/<instance>/frames) at camera_fps. Stops on SIGINT/SIGTERM, after --frames, or at the
    /// end of a replay.
    Capture(cli::capture::Args),
    /// Runtime process: the simulated TDCR (servo lag), commands in, plant state out.
    Plant(cli::plant::Args),
    /// Runtime process: the servo bridge between the command blackboard and the DYNAMIXEL bus.
    Actuate(cli::actuate::Args),
    /// Runtime process: one estimator on every new frame (read in place), estimates out.
    Infer(cli::infer::Args),
    /// Runtime process: the real-time control loop (SCHED_FIFO from rt.toml when permitted).
    Control(cli::control::Args),
    /// Launch and supervise plant, capture, the estimators and control as separate processes;
    /// record telemetry; stop after --duration-s or on SIGINT/SIGTERM.
    Run(cli::run::Args),
    /// Follow a running `hvs run` from another terminal, read-only: its status each second (or
    /// a live terminal view); ends with the run.
    Monitor(cli::monitor::Args),
    /// Re-execute a recorded control task (`hvs run --record DIR`) from its inputs and check
    /// its commands and decisions are byte-identical; --config for a what-if report.
    Replay(cli::replay::Args),
    /// Measure the largest SAD at which IBVS alone still converges and propose Algorithm 1's
    /// threshold (`[hybrid] sad_threshold` in controller.toml); procedure in src/sim/calibrate.rs.
    Calibrate(cli::calibrate::Args),
    /// Fault plans (rt-config/faults/*.toml) through the lockstep simulator, each run checked
    /// against the invariants from its telemetry: `run PLAN` or `matrix` (writes matrix.md).
    Faults(cli::faults::Args),
    /// Back-to-back `hvs run`s of real-process fault plans drawn at random (seeded), measuring
    /// every process (RSS, fds, threads) and the iceoryx2 resources left after each run; fails
    /// when anything grows without bound, a decision is lost or an invariant breaks.
    Soak(cli::soak::Args),
    /// Check this PC for real-time readiness (PREEMPT_RT, SCHED_FIFO, memory locking, isolated
    /// CPUs, governor, devices, ...): PASS / WARN / FAIL per check with the fix; exit status 0
    /// when nothing FAILs. docs/deploy.md walks through the fixes.
    Doctor(cli::doctor::Args),
    /// The DYNAMIXEL bus by hand, for the wiring check: scan, ping, read, write, move, reboot
    /// (ID, model, firmware, mode, position, temperature, torque, hardware errors).
    Servo(cli::servo::Args),
    /// Measure the basin of IBVS alone (largest start distance that still converges).
    Basin(cli::basin::Args),
    /// A calibrated camera's geometry from its calibration file (ROS camera_info or OpenCV
    /// YAML): `project` points to pixels, `unproject` pixels to rays (stdin to stdout).
    Camera(cli::camera::Args),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Sim(a) => cli::sim::run(a),
        Command::Render(a) => cli::render::run(a),
        Command::Dataset(a) => cli::dataset::run(a),
        Command::ModelCheck(a) => cli::model_check::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Report(a) => cli::report::run(a),
        Command::Sweep(a) => cli::sweep::run(a),
        Command::Capture(a) => cli::capture::run(a),
        Command::Plant(a) => cli::plant::run(a),
        Command::Actuate(a) => cli::actuate::run(a),
        Command::Infer(a) => cli::infer::run(a),
        Command::Control(a) => cli::control::run(a),
        Command::Run(a) => cli::run::run(a),
        Command::Monitor(a) => cli::monitor::run(a),
        Command::Replay(a) => cli::replay::run(a),
        Command::Calibrate(a) => cli::calibrate::run(a),
        Command::Camera(a) => cli::camera::run(a),
        Command::Basin(a) => cli::basin::run(a),
        Command::Servo(a) => cli::servo::run(a),
        Command::Faults(a) => cli::faults::run(a),
        Command::Soak(a) => cli::soak::run(a),
        Command::Doctor(a) => cli::doctor::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
