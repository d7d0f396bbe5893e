//! The `hvs` command line.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use hvs::config::{Config, Method, Scenario};
use hvs::core::camera::PinholeCamera;
use hvs::core::kinematics::{Tdcr, TendonMm};
use hvs::core::render::{self, Light, Renderer, Scene};
use hvs::io::report;
use hvs::io::report::percentile;
use hvs::sim::{basin, lockstep as sim};

mod cli;
use cli::bench::latency as bench_latency;

const DEFAULT_SCENARIO: &str = "rt-config/scenarios/simulation.toml";
const BASIN_SCENARIO: &str = "rt-config/scenarios/ibvs-basin.toml";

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
    Sim {
        /// Scenario file (rt-config/scenarios/*.toml).
        #[arg(long, default_value = DEFAULT_SCENARIO)]
        scenario: PathBuf,
        /// Output folder (default: runs/<scenario name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Run only these methods of the scenario (comma-separated: hvs,dlbvs,ibvs).
        #[arg(long, value_delimiter = ',')]
        methods: Option<Vec<Method>>,
        /// Worker threads (runs are independent; 1 keeps the measured iteration times clean).
        #[arg(long, default_value_t = 1)]
        jobs: usize,
    },
    /// Render the tip camera's view at a tendon configuration to a PNG.
    Render {
        /// Tendon displacements q1,q2 in mm.
        #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
        q: (f64, f64),
        /// Configuration directory (robot/camera/scene/controller.toml).
        #[arg(long, default_value = "rt-config")]
        config_dir: PathBuf,
        /// Light position x,y,z in mm (base frame); default from scene.toml.
        #[arg(long, value_parser = parse_triple, allow_hyphen_values = true)]
        light: Option<(f64, f64, f64)>,
        /// Point-light intensity (0 = off); default from scene.toml.
        #[arg(long)]
        light_intensity: Option<f64>,
        /// Ambient level; default from scene.toml.
        #[arg(long)]
        ambient: Option<f64>,
        #[arg(long, default_value = "view.png")]
        out: PathBuf,
    },
    /// Generate (or resume) the DLBVS training set: the paper's spiral plus random-target samples,
    /// with moving-light shadows and black occlusions (format: see src/dataset.rs).
    Dataset {
        /// Dataset configuration.
        #[arg(long, default_value = "rt-config/dataset.toml")]
        config: PathBuf,
        /// Directory of robot/camera/scene/controller.toml (default: the config's directory).
        #[arg(long)]
        config_dir: Option<PathBuf>,
        /// Output folder; an unfinished dataset there is resumed.
        #[arg(long)]
        out: PathBuf,
    },
    /// Check a DLBVS model: load it through tract, run the exporter's reference pairs, compare
    /// with onnxruntime and torch, and compare the pre-processing. Fails above the tolerance.
    ModelCheck {
        /// Model card (JSON) next to the ONNX file.
        #[arg(long, default_value = "models/dlbvs.json")]
        card: PathBuf,
        /// Largest allowed |tract - onnxruntime|.
        #[arg(long, default_value_t = 1e-4)]
        tolerance: f32,
    },
    /// Benchmarks. `hvs bench dlbvs`: tract inference per frame (one thread) against
    /// onnxruntime on the same ONNX in the same run (needs tools/requirements.txt installed).
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Table 2 (Markdown) and the paper-style figure of each scenario from saved runs: every
    /// folder at or below RUN that holds a summary.json and telemetry.csv.
    Report {
        /// Run folders or folders of runs (e.g. runs/scenario2-table2).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// The paper's Table 2, printed beside ours.
        #[arg(long, default_value = "rt-config/paper-table2.toml")]
        paper: PathBuf,
        /// Output folder for report.md and one figure per scenario.
        #[arg(long, default_value = "runs/report")]
        out: PathBuf,
    },
    /// Seeded random starts and start/target pairs run with every method of the scenario;
    /// completion rate per method (sweep.md, sweep.json; no per-run files).
    Sweep {
        #[arg(long, default_value = "rt-config/scenarios/sweep.toml")]
        scenario: PathBuf,
        /// Override the number of random starts (random_starts.count).
        #[arg(long)]
        starts: Option<u32>,
        /// Override the number of random start/target pairs (random_pairs.count).
        #[arg(long)]
        pairs: Option<u32>,
        /// Run only these methods (comma-separated).
        #[arg(long, value_delimiter = ',')]
        methods: Option<Vec<Method>>,
        #[arg(long, default_value_t = default_jobs())]
        jobs: usize,
        /// Output folder (default: runs/<scenario name>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Runtime process: the camera. By default renders the view at the newest plant state
    /// (iceoryx2 service hvs/<instance>/plant) straight into shared memory and publishes it
    /// (hvs/<instance>/frames) at camera_fps. Stops on SIGINT/SIGTERM, after --frames, or at the
    /// end of a replay.
    Capture {
        #[command(flatten)]
        rt: RuntimeArgs,
        /// Stop after this many frames.
        #[arg(long)]
        frames: Option<u64>,
        /// Publish a recording made with --record instead of rendering.
        #[arg(long, conflicts_with = "v4l2")]
        replay: Option<PathBuf>,
        /// Capture from this V4L2 device (e.g. /dev/video0); needs a build with --features v4l2.
        #[arg(long)]
        v4l2: Option<PathBuf>,
        /// Also append every published frame to this recording (replay it with --replay).
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Runtime process: the simulated TDCR (servo lag), commands in, plant state out.
    Plant {
        #[command(flatten)]
        rt: RuntimeArgs,
    },
    /// Runtime process: one estimator on every new frame (read in place), estimates out.
    Infer {
        #[command(flatten)]
        rt: RuntimeArgs,
        /// ibvs or dlbvs.
        #[arg(long)]
        method: Method,
    },
    /// Runtime process: the real-time control loop (SCHED_FIFO from rt.toml when permitted).
    Control {
        #[command(flatten)]
        rt: RuntimeArgs,
        /// hvs, ibvs or dlbvs (the arbiter's policy).
        #[arg(long, default_value = "hvs")]
        method: Method,
        /// Stop after this many cycles.
        #[arg(long)]
        cycles: Option<u64>,
        /// Write the loop's timing (latency histogram figures, overruns) as JSON here.
        #[arg(long)]
        timing_out: Option<PathBuf>,
    },
    /// Launch and supervise plant, capture, the estimators and control as separate processes;
    /// record telemetry; stop after --duration-s or on SIGINT/SIGTERM.
    Run {
        #[command(flatten)]
        rt: RuntimeArgs,
        #[arg(long, default_value = "hvs")]
        method: Method,
        #[arg(long, default_value_t = 15.0)]
        duration_s: f64,
        /// Output folder (default runs/rt-<method>).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Measure the largest SAD at which IBVS alone still converges and propose Algorithm 1's
    /// threshold (`[hybrid] sad_threshold` in controller.toml); procedure in src/calibrate.rs.
    Calibrate {
        #[arg(long, default_value = "rt-config/calibrate.toml")]
        config: PathBuf,
        /// Worker threads.
        #[arg(long, default_value_t = default_jobs())]
        jobs: usize,
        /// Write the report (every start) as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Measure the basin of IBVS alone (largest start distance that still converges).
    Basin {
        #[arg(long, default_value = BASIN_SCENARIO)]
        scenario: PathBuf,
        /// Method whose basin is measured.
        #[arg(long, default_value = "ibvs")]
        method: Method,
        /// Number of start directions around the target.
        #[arg(long, default_value_t = 16)]
        directions: usize,
        /// Radius step in mm.
        #[arg(long, default_value_t = 0.25)]
        step_mm: f64,
        /// Largest radius tried in mm.
        #[arg(long, default_value_t = 6.0)]
        max_mm: f64,
        /// Write the report as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// One-way frame hop between two processes: iceoryx2 (read in place) against a Unix stream
    /// socket (copied), for 1 KB, 150 KB and 1 MB payloads: p50/p99 and the ratio.
    Ipc {
        /// Messages per transport and size (one per millisecond).
        #[arg(long, default_value_t = 2000)]
        count: usize,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The receiving process of `hvs bench ipc` (started by it).
    #[command(hide = true)]
    IpcPeer {
        #[arg(long)]
        transport: String,
        #[arg(long)]
        size: usize,
        #[arg(long)]
        count: usize,
        /// iceoryx2 service name or socket path.
        #[arg(long)]
        at: String,
    },
    /// Control-loop wake-up latency at control_rate_hz against cyclictest (rt-tests, installed
    /// with apt if missing) running at the same time on the same CPU, one FIFO priority above
    /// ours, idle and with the other core loaded (stress-ng): p50/p99/p99.9/max, late cycles and
    /// the ratio, each late wake-up paired in time with the other's, and an A/A control (a second
    /// cyclictest in our place); then the end-to-end latency capture -> command per method from
    /// a real `hvs run`.
    Latency {
        #[arg(long, default_value = "rt-config/rt.toml")]
        config: PathBuf,
        /// Seconds per phase (idle, loaded); ours and cyclictest run side by side, so the VM's
        /// stalls hit both alike.
        #[arg(long, default_value_t = 60.0)]
        duration_s: f64,
        /// Seconds of `hvs run` (HVS, all processes) for the end-to-end latency; 0 skips it.
        #[arg(long, default_value_t = 15.0)]
        end_to_end_s: f64,
        /// Write the figures (and the environment) as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Skip the A/A control: after each phase, a second cyclictest in our loop's place
        /// (its priority and phase) beside the first, which shows how far two identical
        /// samplers of the same machine differ in late cycles.
        #[arg(long)]
        no_aa: bool,
    },
    /// DLBVS inference latency: tract p50/p99 per frame vs onnxruntime (1 thread each).
    Dlbvs {
        #[arg(long, default_value = "models/dlbvs.json")]
        card: PathBuf,
        #[arg(long, default_value_t = 1000)]
        runs: usize,
        /// Python interpreter that has onnxruntime.
        #[arg(long, default_value = "python3")]
        python: String,
    },
}

fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let v = parse_list(s, 2)?;
    Ok((v[0], v[1]))
}

fn parse_triple(s: &str) -> Result<(f64, f64, f64), String> {
    let v = parse_list(s, 3)?;
    Ok((v[0], v[1], v[2]))
}

fn parse_list(s: &str, n: usize) -> Result<Vec<f64>, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("`{x}`: {e}")))
        .collect::<Result<_, _>>()?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        return Err(format!(
            "expected {n} comma-separated finite numbers, got `{s}`"
        ));
    }
    Ok(v)
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Sim {
            scenario,
            out,
            methods,
            jobs,
        } => cmd_sim(&scenario, out, methods, jobs),
        Command::Render {
            q,
            config_dir,
            light,
            light_intensity,
            ambient,
            out,
        } => cmd_render(q, &config_dir, light, light_intensity, ambient, &out),
        Command::Dataset {
            config,
            config_dir,
            out,
        } => cmd_dataset(&config, config_dir, &out),
        Command::ModelCheck { card, tolerance } => cmd_model_check(&card, tolerance),
        Command::Bench {
            what: BenchCommand::Dlbvs { card, runs, python },
        } => cmd_bench_dlbvs(&card, runs, &python),
        Command::Bench {
            what: BenchCommand::Ipc { count, out },
        } => cmd_bench_ipc(count, out),
        Command::Bench {
            what:
                BenchCommand::IpcPeer {
                    transport,
                    size,
                    count,
                    at,
                },
        } => cmd_bench_ipc_peer(&transport, size, count, &at),
        Command::Bench {
            what:
                BenchCommand::Latency {
                    config,
                    duration_s,
                    end_to_end_s,
                    out,
                    no_aa,
                },
        } => bench_latency::cmd_bench_latency(&config, duration_s, end_to_end_s, out, !no_aa),
        Command::Calibrate { config, jobs, out } => cmd_calibrate(&config, jobs, out),
        Command::Plant { rt } => {
            let runtime = rt.load()?;
            hvs::runtime::plant(&runtime, None)?;
            Ok(())
        }
        Command::Infer { rt, method } => {
            let runtime = rt.load()?;
            let id = match method {
                Method::Ibvs => hvs::core::hybrid::MethodId::Ibvs,
                Method::Dlbvs => hvs::core::hybrid::MethodId::Dlbvs,
                Method::Hvs => bail!("--method: infer runs one estimator (ibvs or dlbvs)"),
            };
            hvs::runtime::infer(&runtime, id, None)?;
            Ok(())
        }
        Command::Control {
            rt,
            method,
            cycles,
            timing_out,
        } => {
            let runtime = rt.load()?;
            let timing = hvs::runtime::control(&runtime, method, cycles)?;
            tracing::info!(
                "control: {} cycles, wake-up p50 {} us p99 {} us max {:.0} us, {} overruns",
                timing.cycles,
                timing.wake_latency_us.p50,
                timing.wake_latency_us.p99,
                timing.wake_latency_us.max,
                timing.overruns
            );
            if let Some(path) = timing_out {
                report::write_json(&path, &timing)?;
            }
            Ok(())
        }
        Command::Run {
            rt,
            method,
            duration_s,
            out,
        } => {
            if !(duration_s.is_finite() && duration_s > 0.0) {
                bail!("--duration-s {duration_s}: must be a positive number of seconds");
            }
            let runtime = rt.load()?;
            let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/rt-{}", method.name())));
            let r = hvs::runtime::run(&runtime, method, duration_s, &out)?;
            println!(
                "hvs run ({}): {} decisions in {:.1} s, telemetry lost {}, estimator restarts {}, final |q - q*|_inf {:.4} mm: {}",
                r.method,
                r.decisions,
                r.duration_s,
                r.telemetry_lost,
                r.estimator_restarts,
                r.final_q_error_mm,
                if r.task_completed { "completed" } else { "NOT completed" }
            );
            for (m, p50, p99) in &r.capture_to_command_ms {
                println!("capture -> command ({m}): p50 {p50:.2} ms, p99 {p99:.2} ms");
            }
            println!("outputs in {}", out.display());
            Ok(())
        }
        Command::Capture {
            rt,
            frames,
            replay,
            v4l2,
            record,
        } => {
            let runtime = rt.load()?;
            let source = match (replay, v4l2) {
                (Some(file), _) => hvs::runtime::CaptureSource::Replay(file),
                (None, Some(device)) => hvs::runtime::CaptureSource::V4l2(device),
                (None, None) => hvs::runtime::CaptureSource::Render,
            };
            let n = hvs::runtime::capture(&runtime, &source, record.as_deref(), frames)?;
            tracing::info!("capture: published {n} frames");
            Ok(())
        }
        Command::Report { runs, paper, out } => cmd_report(&runs, &paper, &out),
        Command::Sweep {
            scenario,
            starts,
            pairs,
            methods,
            jobs,
            out,
        } => cmd_sweep(&scenario, starts, pairs, methods, jobs, out),
        Command::Basin {
            scenario,
            method,
            directions,
            step_mm,
            max_mm,
            out,
        } => cmd_basin(&scenario, method, directions, step_mm, max_mm, out),
    }
}

fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// The methods to run: the scenario's, or the subset asked for on the command line.
fn selected_methods(scenario: &Scenario, only: Option<Vec<Method>>) -> Result<Vec<Method>> {
    let all = &scenario.spec.methods;
    match only {
        None => Ok(all.clone()),
        Some(only) => {
            if let Some(m) = only.iter().find(|m| !all.contains(m)) {
                bail!(
                    "--methods {}: {} does not run it (methods = {:?})",
                    m.name(),
                    scenario.file.display(),
                    all.iter().map(|m| m.name()).collect::<Vec<_>>()
                );
            }
            Ok(only)
        }
    }
}

/// Folder of one run: `<out>[/<method>][/run-NNN]` (levels only where there are several).
fn run_dir(out: &Path, method: Method, methods: usize, index: usize, runs: usize) -> PathBuf {
    let mut dir = out.to_path_buf();
    if methods > 1 {
        dir.push(method.name());
    }
    if runs > 1 {
        dir.push(format!("run-{index:03}"));
    }
    dir
}

fn cmd_sim(
    scenario_path: &Path,
    out: Option<PathBuf>,
    only: Option<Vec<Method>>,
    jobs: usize,
) -> Result<()> {
    let scenario = Scenario::load(scenario_path)?;
    let methods = selected_methods(&scenario, only)?;
    let runs = sim::run_specs(&scenario);
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&scenario.spec.name));
    let total = u64::from(scenario.spec.iterations) * (runs.len() * methods.len()) as u64;
    let bar = progress_bar(total, &scenario.spec.name);
    let mut summaries = Vec::with_capacity(runs.len() * methods.len());
    for &method in &methods {
        let results = sim::run_many(&scenario, method, &runs, jobs, &|| bar.inc(1))?;
        for result in &results {
            let dir = run_dir(&out, method, methods.len(), result.spec.index, runs.len());
            summaries.push(report::write_run(&dir, &scenario, result)?);
        }
    }
    bar.finish_and_clear();
    if summaries.len() > 1 {
        report::write_json(&out.join("scenario-summary.json"), &summaries)?;
    }
    print_summary(&scenario, &summaries, &out);
    Ok(())
}

fn fmt_opt(v: Option<usize>) -> String {
    v.map_or_else(|| "never".to_string(), |v| v.to_string())
}

fn print_summary(scenario: &Scenario, summaries: &[report::Summary], out: &Path) {
    println!(
        "scenario {} ({}), {} iterations, {} run(s)",
        scenario.spec.name,
        scenario.file.display(),
        scenario.spec.iterations,
        summaries.len()
    );
    println!(
        "{:>6} {:>4} {:>17} {:>9} {:>10} {:>10} {:>9} {:>12} {:>10} {:>9}",
        "method",
        "run",
        "start q (mm)",
        "complete",
        "conv. it.",
        "tol. it.",
        "final SAD",
        "|q-q*| (mm)",
        "it. (ms)",
        "switches"
    );
    for s in summaries.iter().take(40) {
        println!(
            "{:>6} {:>4} {:>17} {:>9} {:>10} {:>10} {:>9.4} {:>12.4} {:>10.2} {:>9}",
            s.method,
            s.run,
            format!("({:.2}, {:.2})", s.start_q_mm[0], s.start_q_mm[1]),
            if s.metrics.task_completed {
                "yes"
            } else {
                "NO"
            },
            fmt_opt(s.metrics.convergence_iteration),
            fmt_opt(s.metrics.tolerance_iteration),
            s.metrics.final_sad,
            s.metrics.final_q_error_mm,
            s.mean_iteration_time_s * 1e3,
            s.switches
        );
    }
    if summaries.len() > 40 {
        println!(
            "... {} more runs in {}",
            summaries.len() - 40,
            out.display()
        );
    }
    let done = summaries
        .iter()
        .filter(|s| s.metrics.task_completed)
        .count();
    println!(
        "completed {done}/{} (|q - q*|_inf < {} mm at the end); outputs in {}",
        summaries.len(),
        scenario.config.controller.metrics.completion_tolerance_mm,
        out.display()
    );
}

fn cmd_render(
    q: (f64, f64),
    config_dir: &Path,
    light_pos: Option<(f64, f64, f64)>,
    intensity: Option<f64>,
    ambient: Option<f64>,
    out: &Path,
) -> Result<()> {
    let cfg = Config::load_dir(config_dir)?;
    let robot = Tdcr::from_config(&cfg.robot);
    let q = TendonMm::new(q.0, q.1);
    if !robot.within_limits(&q) {
        bail!(
            "--q {q:?} mm is outside the tendon limits of +-{} mm (robot.toml tendon_limit_mm)",
            robot.tendon_limit_mm
        );
    }
    let mut light = Light::from(&cfg.scene.light);
    if let Some((x, y, z)) = light_pos {
        light.position_mm = nalgebra::Vector3::new(x, y, z);
    }
    if let Some(i) = intensity {
        if !(0.0..=4.0).contains(&i) {
            bail!("--light-intensity {i} is out of range (allowed 0 ..= 4)");
        }
        light.intensity = i;
    }
    if let Some(a) = ambient {
        if !(0.0..=2.0).contains(&a) {
            bail!("--ambient {a} is out of range (allowed 0 ..= 2)");
        }
        light.ambient = a;
    }
    let camera = PinholeCamera::from_config(&cfg.camera);
    let mut renderer = Renderer::new(Scene::from_config(&cfg.scene, robot.length_mm), camera);
    let mut rgb = vec![0; renderer.frame_len()];
    renderer.render(&robot.camera_pose(&q), &light, &mut rgb);
    render::save_png(out, &camera, &rgb).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} ({}x{})",
        out.display(),
        camera.width_px,
        camera.height_px
    );
    Ok(())
}

fn cmd_basin(
    scenario_path: &Path,
    method: Method,
    directions: usize,
    step_mm: f64,
    max_mm: f64,
    out: Option<PathBuf>,
) -> Result<()> {
    let valid = step_mm.is_finite() && max_mm.is_finite() && step_mm > 0.0 && max_mm >= step_mm;
    if directions == 0 || !valid {
        bail!("need --directions >= 1 and 0 < --step-mm <= --max-mm");
    }
    let scenario = Scenario::load(scenario_path)?;
    let steps = (max_mm / step_mm).floor() as u64;
    let bar = progress_bar(directions as u64 * steps, "basin (runs, upper bound)");
    let report = basin::measure(&scenario, method, directions, step_mm, max_mm, || {
        bar.inc(1)
    })?;
    bar.finish_and_clear();
    for d in &report.directions {
        println!(
            "direction {:>6.1} deg: converges up to {:.2} mm{}",
            d.angle_deg,
            d.converged_radius_mm,
            d.failed_radius_mm.map_or_else(
                || format!(" (no failure up to {max_mm} mm)"),
                |f| format!(", fails at {f:.2} mm")
            )
        );
    }
    println!(
        "{} basin around q* = {:?} mm: {:.2} mm ({} directions, step {} mm, {} iterations, tolerance {} mm)",
        method.name(),
        report.target_q_mm,
        report.basin_radius_mm,
        directions,
        step_mm,
        report.iterations,
        report.tolerance_mm
    );
    if let Some(path) = out {
        report::write_json(&path, &report)?;
    }
    Ok(())
}

/// The runtime processes' common arguments: which rt.toml, and which instance of it.
#[derive(clap::Args, Debug)]
struct RuntimeArgs {
    #[arg(long, default_value = "rt-config/rt.toml")]
    config: PathBuf,
    /// Override the instance name of rt.toml (the prefix of its iceoryx2 services).
    #[arg(long)]
    instance: Option<String>,
}

impl RuntimeArgs {
    fn load(self) -> Result<hvs::runtime::Runtime> {
        let mut runtime = hvs::runtime::Runtime::load(&self.config)?;
        if let Some(name) = self.instance {
            if !hvs::config::valid_name(&name) {
                bail!("--instance {name:?}: use [A-Za-z0-9_-]");
            }
            runtime.rt.instance = name;
        }
        Ok(runtime)
    }
}

fn cmd_report(roots: &[PathBuf], paper_path: &Path, out: &Path) -> Result<()> {
    let mut runs = Vec::new();
    for root in roots {
        let found = report::find_runs(root)?;
        if found.is_empty() {
            bail!(
                "{}: no run folders (summary.json + telemetry.csv) found",
                root.display()
            );
        }
        for dir in found {
            runs.push(report::read_run(&dir)?);
        }
    }
    let paper: report::PaperTable = hvs::config::load_toml(paper_path)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let summaries: Vec<report::Summary> = runs.iter().map(|r| r.summary.clone()).collect();
    let mut md = String::from(
        "# Table 2

",
    );
    md.push_str(&report::table2_markdown(&summaries, Some(&paper)));
    md.push_str(
        "
# Figures

",
    );
    let mut scenarios: Vec<&str> = Vec::new();
    for r in &runs {
        if !scenarios.contains(&r.summary.scenario.as_str()) {
            scenarios.push(&r.summary.scenario);
        }
    }
    for name in scenarios {
        let group: Vec<report::PlotRun> = runs
            .iter()
            .filter(|r| r.summary.scenario == name)
            .map(|r| report::PlotRun {
                label: format!("{} run {}", r.summary.method.to_uppercase(), r.summary.run),
                target_q_mm: r.summary.target_q_mm,
                rows: r.rows.clone(),
            })
            .collect();
        let file = format!("{name}.png");
        report::plot_runs(&out.join(&file), name, &group)?;
        md.push_str(&format!("![{name}]({file})\n\n"));
    }
    let path = out.join("report.md");
    std::fs::write(&path, &md).with_context(|| format!("writing {}", path.display()))?;
    print!("{}", report::table2_markdown(&summaries, Some(&paper)));
    println!(
        "\nwrote {} and {} figure(s)",
        path.display(),
        md.matches("![").count()
    );
    Ok(())
}

fn cmd_sweep(
    scenario_path: &Path,
    starts: Option<u32>,
    pairs: Option<u32>,
    only: Option<Vec<Method>>,
    jobs: usize,
    out: Option<PathBuf>,
) -> Result<()> {
    let mut scenario = Scenario::load(scenario_path)?;
    for (what, n, slot) in [
        (
            "--starts",
            starts,
            scenario.spec.random_starts.as_mut().map(|r| &mut r.count),
        ),
        (
            "--pairs",
            pairs,
            scenario.spec.random_pairs.as_mut().map(|r| &mut r.count),
        ),
    ] {
        match (n, slot) {
            (Some(n), Some(count)) => *count = n,
            (Some(_), None) => bail!(
                "{what}: {} has no {} section to resize",
                scenario_path.display(),
                if what == "--starts" {
                    "random_starts"
                } else {
                    "random_pairs"
                }
            ),
            _ => {}
        }
    }
    let methods = selected_methods(&scenario, only)?;
    let specs = sim::run_specs(&scenario);
    if specs.is_empty() {
        bail!("{}: the sweep has no runs", scenario_path.display());
    }
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&scenario.spec.name));
    let total = u64::from(scenario.spec.iterations) * (specs.len() * methods.len()) as u64;
    let bar = progress_bar(total, &scenario.spec.name);
    let mut summaries = Vec::new();
    for &method in &methods {
        for result in sim::run_many(&scenario, method, &specs, jobs, &|| bar.inc(1))? {
            summaries.push(report::Summary::new(&scenario, &result));
        }
    }
    bar.finish_and_clear();
    let rows = report::sweep_rows(&summaries);
    let tolerance = scenario.config.controller.metrics.completion_tolerance_mm;
    let md = format!(
        "# Sweep `{}`\n\n{} runs per method, seed {}, {} iterations each.\n\n{}",
        scenario.spec.name,
        specs.len(),
        scenario.spec.seed,
        scenario.spec.iterations,
        report::sweep_markdown(&rows, tolerance)
    );
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let md_path = out.join("sweep.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    report::write_json(
        &out.join("sweep.json"),
        &serde_json::json!({ "groups": rows, "runs": summaries }),
    )?;
    print!("{md}");
    println!("outputs in {}", out.display());
    Ok(())
}

fn cmd_calibrate(config: &Path, jobs: usize, out: Option<PathBuf>) -> Result<()> {
    let cfg: hvs::config::CalibrationConfig = hvs::config::load_validated(config)?;
    let scenario_path = config
        .parent()
        .unwrap_or(Path::new("."))
        .join(&cfg.scenario);
    let scenario = Scenario::load(&scenario_path)?;
    let radii = (cfg.max_radius_mm / cfg.step_mm + 1e-9).floor() as u64;
    let bar = progress_bar(
        u64::from(cfg.directions) * radii * u64::from(scenario.spec.iterations),
        "calibrate (IBVS runs)",
    );
    let report = hvs::sim::calibrate::calibrate(&scenario, &cfg, jobs, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let found = report
        .starts
        .iter()
        .filter(|s| s.start_features_found)
        .count();
    let converged = report.starts.iter().filter(|s| s.converged).count();
    println!(
        "{} IBVS starts ({} directions, radii {}..={} mm step {} mm, {} iterations): {} show the features, {} converge (|q - q*|_inf < {} mm)",
        report.starts.len(),
        cfg.directions,
        cfg.step_mm,
        cfg.max_radius_mm,
        cfg.step_mm,
        report.iterations,
        found,
        converged,
        report.tolerance_mm
    );
    match report.smallest_failing_sad {
        Some(f) => println!("smallest start SAD of a failed IBVS run: {f:.4}"),
        None => println!("no IBVS run failed within {} mm", cfg.max_radius_mm),
    }
    println!(
        "largest start SAD of a converged run below it: {:.4}",
        report.largest_converged_sad
    );
    let current = scenario.config.controller.hybrid.sad_threshold;
    println!(
        "proposed threshold ({} x): sad_threshold = {:.4}   (controller.toml [hybrid] now has {current})",
        report.margin, report.proposed_threshold
    );
    if let Some(path) = out {
        report::write_json(&path, &report)?;
    }
    Ok(())
}

fn cmd_dataset(config: &Path, config_dir: Option<PathBuf>, out: &Path) -> Result<()> {
    let ds: hvs::config::DatasetConfig = hvs::config::load_validated(config)?;
    let dir = config_dir.unwrap_or_else(|| config.parent().unwrap_or(Path::new(".")).to_path_buf());
    let cfg = Config::load_dir(&dir)?;
    let robot = Tdcr::from_config(&cfg.robot);
    let camera = PinholeCamera::from_config(&cfg.camera);
    let mut renderer = Renderer::new(Scene::from_config(&cfg.scene, robot.length_mm), camera);
    let plan = hvs::sim::dataset::Plan::new(ds, camera.width_px, camera.height_px);
    let bar = progress_bar(plan.count(), "dataset");
    let rendered = hvs::sim::dataset::generate(
        out,
        &plan,
        &mut renderer,
        &robot,
        &Light::from(&cfg.scene.light),
        |done, _| bar.set_position(done),
    )?;
    bar.finish_and_clear();
    println!(
        "dataset {}: {} samples ({} rendered now, {} resumed), {} targets, {}x{} RGB",
        out.display(),
        plan.count(),
        rendered,
        plan.count() - rendered,
        plan.targets_mm.len(),
        camera.width_px,
        camera.height_px
    );
    Ok(())
}

fn cmd_model_check(card: &Path, tolerance: f32) -> Result<()> {
    let c = hvs::core::dlbvs::load_card(card)?;
    let mut model = hvs::core::dlbvs::DlbvsModel::load(card, c.image_width_px, c.image_height_px)?;
    let p = hvs::core::dlbvs::check_parity(&mut model, card)?;
    println!(
        "{}: {} reference pairs; max |tract - onnxruntime| = {:.3e}, max |tract - torch| = {:.3e}, \
max |pre-processing difference| = {:.3e}",
        model.path.display(),
        p.pairs,
        p.max_diff_onnxruntime,
        p.max_diff_torch,
        p.max_diff_input
    );
    if p.pairs == 0 || p.max_diff_onnxruntime > tolerance || p.max_diff_input > 1e-6 {
        bail!("parity check failed (tolerance {tolerance:e}, pre-processing 1e-6)");
    }
    Ok(())
}

const HOP_SIZES: [usize; 3] = [1024, 150 * 1024, 1024 * 1024];

fn cmd_bench_ipc_peer(transport: &str, size: usize, count: usize, at: &str) -> Result<()> {
    use hvs::runtime::ports::hop;
    let timeout = std::time::Duration::from_secs(60);
    let lat = match transport {
        "iceoryx2" => match size {
            1024 => hop::receive_iceoryx2::<1024>(at, count, timeout)?,
            153_600 => hop::receive_iceoryx2::<153_600>(at, count, timeout)?,
            1_048_576 => hop::receive_iceoryx2::<1_048_576>(at, count, timeout)?,
            other => bail!("--size {other}: one of {HOP_SIZES:?}"),
        },
        "socket" => {
            let mut s = std::os::unix::net::UnixStream::connect(at)
                .with_context(|| format!("connecting to {at}"))?;
            hop::receive_socket(&mut s, size, count)?
        }
        other => bail!("--transport {other}: iceoryx2 or socket"),
    };
    println!(
        "{}",
        serde_json::to_string(&hop::stats(transport, size, lat))?
    );
    Ok(())
}

fn cmd_bench_ipc(count: usize, out: Option<PathBuf>) -> Result<()> {
    use hvs::runtime::ports::hop;
    let exe = std::env::current_exe()?;
    let gap = std::time::Duration::from_millis(1);
    let peer = |transport: &str, size: usize, at: &str| {
        std::process::Command::new(&exe)
            .args(["bench", "ipc-peer", "--transport", transport, "--at", at])
            .args(["--size", &size.to_string(), "--count", &count.to_string()])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .context("starting the receiving process")
    };
    let collect = |child: std::process::Child| -> Result<hop::HopStats> {
        let out = child.wait_with_output()?;
        if !out.status.success() {
            bail!("receiving process failed ({})", out.status);
        }
        Ok(serde_json::from_slice(&out.stdout)?)
    };
    let mut rows = Vec::new();
    for size in HOP_SIZES {
        let name = format!("hvs/bench-{}/hop-{size}", std::process::id());
        let child = peer("iceoryx2", size, &name)?;
        std::thread::sleep(std::time::Duration::from_millis(500));
        // The receiver counts only the last `count`; the first ones warm up the connection.
        let n = count + hop::WARMUP;
        match size {
            1024 => hop::send_iceoryx2::<1024>(&name, n, gap)?,
            153_600 => hop::send_iceoryx2::<153_600>(&name, n, gap)?,
            _ => hop::send_iceoryx2::<1_048_576>(&name, n, gap)?,
        }
        let ice = collect(child)?;
        let path =
            std::env::temp_dir().join(format!("hvs-bench-{}-{size}.sock", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let listener = std::os::unix::net::UnixListener::bind(&path)?;
        let child = peer("socket", size, &path.display().to_string())?;
        let (mut stream, _) = listener.accept()?;
        hop::send_socket(&mut stream, size, count, gap)?;
        let sock = collect(child)?;
        let _ = std::fs::remove_file(&path);
        println!(
            "{:>8} B  iceoryx2 p50 {:>7.1} us p99 {:>7.1} us | Unix socket p50 {:>7.1} us p99 {:>7.1} us | socket / iceoryx2: p50 {:.1}x, p99 {:.1}x",
            size, ice.p50_us, ice.p99_us, sock.p50_us, sock.p99_us,
            sock.p50_us / ice.p50_us, sock.p99_us / ice.p99_us
        );
        rows.push(serde_json::json!({ "iceoryx2": ice, "socket": sock }));
    }
    if let Some(path) = out {
        report::write_json(&path, &rows)?;
    }
    Ok(())
}

fn cmd_bench_dlbvs(card: &Path, runs: usize, python: &str) -> Result<()> {
    let c = hvs::core::dlbvs::load_card(card)?;
    let mut model = hvs::core::dlbvs::DlbvsModel::load(card, c.image_width_px, c.image_height_px)?;
    let n = (c.image_width_px * c.image_height_px * 3) as usize;
    let a: Vec<u8> = (0..n).map(|i| (i * 7 % 251) as u8).collect();
    let b: Vec<u8> = (0..n).map(|i| (i * 13 % 253) as u8).collect();
    for _ in 0..50 {
        model.infer(&a, &b)?;
    }
    let mut pre_us = Vec::with_capacity(runs);
    let mut t_us = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = std::time::Instant::now();
        model.load_input(&a, &b)?;
        let t1 = std::time::Instant::now();
        std::hint::black_box(model.run_loaded()?);
        pre_us.push((t1 - t0).as_secs_f64() * 1e6);
        t_us.push(t1.elapsed().as_secs_f64() * 1e6);
    }
    t_us.sort_by(f64::total_cmp);
    pre_us.sort_by(f64::total_cmp);
    let (p50, p99) = (percentile(&t_us, 50.0), percentile(&t_us, 99.0));
    println!(
        "pre-processing (the current 224x224 image -> input tensor; the target stays cached), {runs} runs: p50 {:.0} us, p99 {:.0} us",
        percentile(&pre_us, 50.0),
        percentile(&pre_us, 99.0)
    );
    println!(
        "tract 0.23 (inference only), {runs} runs: p50 {:.0} us, p99 {:.0} us, max {:.0} us",
        p50,
        p99,
        t_us.last().copied().unwrap_or(f64::NAN)
    );
    let shape = c.input_shape().map(|v| v.to_string()).join(",");
    let out = std::process::Command::new(python)
        .args(["-m", "hvs_tools.bench_ort", "--onnx"])
        .arg(std::fs::canonicalize(&model.path)?)
        .args(["--shape", &shape, "--runs", &runs.to_string()])
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools"))
        .output()
        .with_context(|| format!("running {python} -m hvs_tools.bench_ort"))?;
    if !out.status.success() {
        bail!(
            "onnxruntime baseline failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let ort: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let (o50, o99) = (
        ort["p50_us"].as_f64().unwrap_or(f64::NAN),
        ort["p99_us"].as_f64().unwrap_or(f64::NAN),
    );
    println!(
        "{} (inference only), {runs} runs: p50 {o50:.0} us, p99 {o99:.0} us",
        ort["runtime"].as_str().unwrap_or("onnxruntime")
    );
    println!(
        "ratio tract / onnxruntime: p50 {:.2}x, p99 {:.2}x",
        p50 / o50,
        p99 / o99
    );
    Ok(())
}
