//! The `hvs` command line.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use hvs::camera::PinholeCamera;
use hvs::config::{Config, Method, Scenario};
use hvs::kinematics::{Tdcr, TendonMm};
use hvs::render::{self, Light, Renderer, Scene};
use hvs::report::percentile;
use hvs::{basin, report, sim};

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
    /// the ratio; then the end-to-end latency capture -> command per method from a real `hvs run`.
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
        } => cmd_bench_latency(&config, duration_s, end_to_end_s, out, !no_aa),
        Command::Calibrate { config, jobs, out } => cmd_calibrate(&config, jobs, out),
        Command::Plant { rt } => {
            let runtime = rt.load()?;
            hvs::runtime::plant(&runtime, None)?;
            Ok(())
        }
        Command::Infer { rt, method } => {
            let runtime = rt.load()?;
            let id = match method {
                Method::Ibvs => hvs::hybrid::MethodId::Ibvs,
                Method::Dlbvs => hvs::hybrid::MethodId::Dlbvs,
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
    let cfg: hvs::calibrate::CalibrationConfig = hvs::config::load_validated(config)?;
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
    let report = hvs::calibrate::calibrate(&scenario, &cfg, jobs, &|| bar.inc(1))?;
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
    let ds: hvs::dataset::DatasetConfig = hvs::config::load_validated(config)?;
    let dir = config_dir.unwrap_or_else(|| config.parent().unwrap_or(Path::new(".")).to_path_buf());
    let cfg = Config::load_dir(&dir)?;
    let robot = Tdcr::from_config(&cfg.robot);
    let camera = PinholeCamera::from_config(&cfg.camera);
    let mut renderer = Renderer::new(Scene::from_config(&cfg.scene, robot.length_mm), camera);
    let plan = hvs::dataset::Plan::new(ds, camera.width_px, camera.height_px);
    let bar = progress_bar(plan.count(), "dataset");
    let rendered = hvs::dataset::generate(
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
    let c = hvs::dlbvs::load_card(card)?;
    let mut model = hvs::dlbvs::DlbvsModel::load(card, c.image_width_px, c.image_height_px)?;
    let p = hvs::dlbvs::check_parity(&mut model, card)?;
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
    use hvs::ipc::hop;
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
    use hvs::ipc::hop;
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

/// Installs Debian packages providing `tools` when one is missing.
fn ensure_tools(tools: &[(&str, &str)]) -> Result<()> {
    let missing: Vec<&str> = tools
        .iter()
        .filter(|(bin, _)| {
            !std::process::Command::new("sh")
                .args(["-c", &format!("command -v {bin}")])
                .output()
                .is_ok_and(|o| o.status.success())
        })
        .map(|(_, pkg)| *pkg)
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    tracing::info!("installing {}", missing.join(" "));
    let status = std::process::Command::new("apt-get")
        .args(["install", "-y", "--no-install-recommends"])
        .args(&missing)
        .env("DEBIAN_FRONTEND", "noninteractive")
        .status()
        .context("running apt-get")?;
    if !status.success() {
        bail!(
            "apt-get install {} failed ({status}); install them by hand",
            missing.join(" ")
        );
    }
    Ok(())
}

/// Where and how a cyclictest runs: its one measuring thread on `cpu` at FIFO `prio` (if > 0),
/// its main thread (which prints) on `main_cpu`; `aligned_offset_us`: its wake-ups fall this long
/// after whole multiples of the period on CLOCK_MONOTONIC (`--secaligned`), from the next whole
/// second on.
#[derive(Debug, Clone, Copy)]
struct CtPlace {
    period_us: u64,
    cpu: usize,
    main_cpu: usize,
    prio: i32,
    aligned_offset_us: Option<u64>,
}

/// cyclictest running beside our loop: memory locked, every sample (`-v`) and a histogram
/// written to a file of its own, read when it is stopped with SIGINT. It ends by itself after
/// `limit_s` and is killed if dropped unfinished, so it never outlives the bench.
struct Cyclictest {
    child: Option<std::process::Child>,
    out: PathBuf,
}

impl Cyclictest {
    fn start(place: &CtPlace, limit_s: u64) -> Result<Self> {
        static STARTED: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = STARTED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let out = std::env::temp_dir().join(format!(
            "hvs-bench-cyclictest-{}-{n}.out",
            std::process::id()
        ));
        let file = std::fs::File::create(&out).with_context(|| format!("{}", out.display()))?;
        let mut cmd = std::process::Command::new("cyclictest");
        cmd.args(["-m", "-q", "-v", "-t", "1", "-h"])
            .arg(hvs::runtime::HISTOGRAM_RANGE_US.to_string())
            .args([
                "-i",
                &place.period_us.to_string(),
                "-a",
                &place.cpu.to_string(),
                "-D",
                &limit_s.to_string(),
            ])
            .arg(format!("--mainaffinity={}", place.main_cpu));
        if place.prio > 0 {
            cmd.args(["-p", &place.prio.to_string()]);
        }
        match place.aligned_offset_us {
            Some(0) => {
                cmd.arg("--secaligned");
            }
            Some(us) => {
                cmd.arg(format!("--secaligned={us}"));
            }
            None => {}
        }
        let child = cmd
            .stdout(file)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .context("starting cyclictest")?;
        Ok(Self {
            child: Some(child),
            out,
        })
    }

    /// Fails if cyclictest has already exited (e.g. it could not get SCHED_FIFO or mlockall).
    fn check_running(&mut self) -> Result<()> {
        let child = self.child.as_mut().context("cyclictest already stopped")?;
        if let Some(status) = child.try_wait().context("cyclictest status")? {
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = std::io::Read::read_to_string(&mut e, &mut err);
            }
            self.child = None;
            bail!("cyclictest exited at start ({status}): {}", err.trim());
        }
        Ok(())
    }

    /// Stops it (SIGINT, as a user's Ctrl-C) and parses what it printed.
    fn finish(mut self) -> Result<hvs::cyclictest::Output> {
        let child = self.child.take().context("cyclictest already stopped")?;
        let pid = libc::pid_t::try_from(child.id()).context("cyclictest pid")?;
        // SAFETY: plain kill(2) on our own child, which has not been waited for yet.
        unsafe { libc::kill(pid, libc::SIGINT) };
        let done = child.wait_with_output().context("waiting for cyclictest")?;
        let text = std::fs::read_to_string(&self.out)
            .with_context(|| format!("cyclictest output {}", self.out.display()))?;
        hvs::cyclictest::parse(&text, hvs::runtime::HISTOGRAM_RANGE_US).map_err(|e| {
            anyhow::anyhow!(
                "cyclictest output {}: {e} ({}; stderr: {})",
                self.out.display(),
                done.status,
                String::from_utf8_lossy(&done.stderr).trim()
            )
        })
    }
}

impl Drop for Cyclictest {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_file(&self.out);
    }
}

const NS_PER_S: u64 = 1_000_000_000;
/// cyclictest is spawned in the first 0.3 s of a second, so its thread is up (and, with
/// `--secaligned`, starts) at the next whole second, after our loop's set-up (~0.5 s).
const CYCLICTEST_SPAWN_BY_NS: u64 = 300_000_000;
/// Our loop starts this long after cyclictest's start, so cyclictest covers all of its window.
const CYCLICTEST_LEAD_NS: u64 = 20_000_000;
/// When to check that cyclictest got through its start-up (priority, mlockall).
const CYCLICTEST_CHECK_AFTER: std::time::Duration = std::time::Duration::from_millis(100);
/// How long the bench's helpers (cyclictest, stress-ng) may outlive their window by their own
/// time limit, should the bench die without stopping them.
const HELPER_LIMIT_EXTRA_S: u64 = 30;

/// One sampler's wake-up figures in a latency phase: summary, cycles woken later than one
/// period, cycles.
struct Sampled {
    latency: hvs::runtime::LatencySummary,
    late: u64,
    cycles: u64,
}

impl Sampled {
    fn of(h: &hvs::rt::Histogram, late_ns: u64) -> Self {
        Self {
            latency: hvs::runtime::LatencySummary::of(h),
            late: h.count_at_or_above_ns(late_ns),
            cycles: h.count(),
        }
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({ "cycles": self.cycles, "latency_us": self.latency,
                            "late_cycles": self.late })
    }

    fn print(&self, phase: &str, who: &str) {
        let l = &self.latency;
        println!(
            "{phase:>6}  {who:>16}: p50 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.0} us, late {} / {}",
            l.p50, l.p99, l.p999, l.max, self.late, self.cycles
        );
    }
}

/// The whole second at which a cyclictest with `--secaligned` spawned right after this returns
/// starts: the next one, after waiting for a new second if too much of this one is gone.
fn secaligned_start_ns() -> u64 {
    let now = hvs::rt::monotonic_ns();
    let mut second = now / NS_PER_S + 1;
    if now % NS_PER_S > CYCLICTEST_SPAWN_BY_NS {
        hvs::rt::sleep_until_ns(second * NS_PER_S);
        second += 1;
    }
    second * NS_PER_S
}

/// How two samplers' late wake-ups in one window pair up in time (see
/// [`hvs::cyclictest::shared_late`]): `a`'s late ones that overlap a late one of `b`'s, `a`'s
/// alone, and the same for `b`.
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct Pairing {
    a_shared: u64,
    a_alone: u64,
    b_shared: u64,
    b_alone: u64,
    /// Median time between the two wake-ups of a shared late one of `a`'s (us): a stall's end
    /// releases both, so it is small (a period or more would mean the schedules are misread).
    median_wake_gap_us: Option<f64>,
}

impl Pairing {
    fn of(
        a: &[hvs::cyclictest::Wake],
        b: &[hvs::cyclictest::Wake],
        late_ns: u64,
        window_ns: (u64, u64),
    ) -> Self {
        let ab = hvs::cyclictest::shared_late(a, b, late_ns, window_ns);
        let ba = hvs::cyclictest::shared_late(b, a, late_ns, window_ns);
        let mut gaps = ab.wake_gaps_ns.clone();
        gaps.sort_unstable();
        Self {
            a_shared: ab.shared(),
            a_alone: ab.alone,
            b_shared: ba.shared(),
            b_alone: ba.alone,
            median_wake_gap_us: (!gaps.is_empty()).then(|| gaps[gaps.len() / 2] as f64 * 1e-3),
        }
    }

    fn print(&self, phase: &str, a: &str, b: &str) {
        println!(
            "{phase:>6}  late wake-ups in the same window, paired in time: {a} {} ({} overlap a late one of {b}'s, {} alone), {b} {} ({} / {}); median wake-up gap of a pair {}",
            self.a_shared + self.a_alone,
            self.a_shared,
            self.a_alone,
            self.b_shared + self.b_alone,
            self.b_shared,
            self.b_alone,
            self.median_wake_gap_us
                .map_or("-".to_string(), |g| format!("{g:.0} us")),
        );
    }
}

/// One side-by-side window of two cyclictests on one CPU: `first` as beside our loop, `second`
/// in our loop's place (its priority, its phase after `first`'s wake-ups, inside `first`'s
/// window). Both are identical samplers, so how far their late cycles differ is the noise of
/// comparing two samplers of this machine, whatever the loop.
struct AaRun {
    first: hvs::cyclictest::Output,
    second: hvs::cyclictest::Output,
    /// Their late wake-ups paired in time (a: second, b: first).
    pairing: Pairing,
}

fn cyclictest_aa(
    first: &CtPlace,
    second: &CtPlace,
    duration_s: f64,
    late_ns: u64,
) -> Result<AaRun> {
    let start_ns = secaligned_start_ns();
    let limit_s = duration_s.ceil() as u64 + HELPER_LIMIT_EXTRA_S;
    let mut a = Cyclictest::start(first, limit_s)?;
    let mut b = Cyclictest::start(second, limit_s)?;
    std::thread::sleep(CYCLICTEST_CHECK_AFTER);
    a.check_running()?;
    b.check_running()?;
    let end_ns = start_ns + CYCLICTEST_LEAD_NS + (duration_s * 1e9) as u64;
    hvs::rt::sleep_until_ns(end_ns);
    let second_out = b.finish()?;
    let first_out = a.finish()?;
    let timeline = |place: &CtPlace, out: &hvs::cyclictest::Output| {
        let offset_ns = place.aligned_offset_us.unwrap_or(0) * 1_000;
        hvs::cyclictest::timeline(
            start_ns + offset_ns,
            place.period_us * 1_000,
            &out.samples_us,
        )
    };
    let pairing = Pairing::of(
        &timeline(second, &second_out),
        &timeline(first, &first_out),
        late_ns,
        (start_ns, end_ns),
    );
    Ok(AaRun {
        first: first_out,
        second: second_out,
        pairing,
    })
}

fn cmd_bench_latency(
    config: &Path,
    duration_s: f64,
    end_to_end_s: f64,
    out: Option<PathBuf>,
    aa_control: bool,
) -> Result<()> {
    if !(duration_s.is_finite() && duration_s >= 1.0) {
        bail!("--duration-s {duration_s}: at least 1 second");
    }
    if !(end_to_end_s.is_finite() && end_to_end_s >= 0.0) {
        bail!("--end-to-end-s {end_to_end_s}: 0 or more seconds");
    }
    ensure_tools(&[("cyclictest", "rt-tests"), ("stress-ng", "stress-ng")])?;
    let mut runtime = hvs::runtime::Runtime::load(config)?;
    runtime.rt.instance = format!("bench-latency-{}", std::process::id());
    let sched = runtime.rt.control;
    let period_us = (1e6 / runtime.rt.control_rate_hz).round() as u64;
    let late_ns = (period_us + 1) * 1_000; // woken later than one period (whole microseconds)
    let cpus = default_jobs();
    let loop_cpu = sched.cpu.unwrap_or(cpus.saturating_sub(1));
    let other_cpu = if loop_cpu == 0 { 1 } else { 0 };
    // cyclictest's measuring thread on our loop's CPU, its main thread (which prints) off it,
    // as our own helper threads.
    let place = CtPlace {
        period_us,
        cpu: loop_cpu,
        main_cpu: other_cpu,
        prio: 0,
        aligned_offset_us: None,
    };
    // cyclictest one priority above our loop, so our loop (and its spin) can never delay it;
    // it can delay ours. It starts first and stops last, so it sees every stall ours sees.
    let ct_prio = if sched.fifo_priority > 0 {
        (sched.fifo_priority + 1).min(99)
    } else {
        0
    };
    // With rt.toml's control.phase_us, cyclictest wakes on whole periods and ours that phase
    // later: a VM stall then delays both at nearly the same instant, and only a stall that
    // begins or ends within the phase counts as late for one of them alone.
    let aligned = sched.phase_us.is_some()
        && (NS_PER_S / 1_000).is_multiple_of(period_us)
        && hvs::runtime::period_ns(runtime.rt.control_rate_hz) == period_us * 1_000;
    if sched.phase_us.is_some() && !aligned {
        println!("note: a {period_us} us period does not divide a second; cyclictest runs at its own phase");
    }
    let mut results = Vec::new();
    for phase in ["idle", "loaded"] {
        let mut load = None;
        if phase == "loaded" {
            load = Some(
                std::process::Command::new("stress-ng")
                    .args([
                        "--cpu",
                        "1",
                        "--taskset",
                        &other_cpu.to_string(),
                        "--timeout",
                    ])
                    // Its own limit, in case the bench dies: both windows (ours, the A/A
                    // control) and their start-ups; the bench stops it after the phase.
                    .arg(format!(
                        "{}s",
                        (2.0 * duration_s).ceil() as u64 + HELPER_LIMIT_EXTRA_S
                    ))
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .context("starting stress-ng")?,
            );
            std::thread::sleep(std::time::Duration::from_millis(500));
        }
        println!(
            "{phase}: control loop (FIFO {}) and cyclictest (FIFO {ct_prio}) side by side on CPU {loop_cpu} at {} Hz for {duration_s} s{} ...",
            sched.fifo_priority,
            runtime.rt.control_rate_hz,
            match (aligned, sched.phase_us) {
                (true, Some(p)) => format!(", ours {p} us after cyclictest's wake-ups"),
                _ => String::new(),
            }
        );
        let measured = (|| -> Result<_> {
            let start_ns = if aligned {
                secaligned_start_ns()
            } else {
                // Its own phase: it is up well within half a second.
                hvs::rt::monotonic_ns() + NS_PER_S / 2
            };
            // A time limit well past our window, in case we die without stopping it.
            let limit_s = duration_s.ceil() as u64 + HELPER_LIMIT_EXTRA_S;
            let mut ct = Cyclictest::start(
                &CtPlace {
                    prio: ct_prio,
                    aligned_offset_us: aligned.then_some(0),
                    ..place
                },
                limit_s,
            )?;
            std::thread::sleep(CYCLICTEST_CHECK_AFTER);
            ct.check_running()?;
            let run = hvs::runtime::measure_control_latency(
                &runtime,
                duration_s,
                Some(start_ns + CYCLICTEST_LEAD_NS),
            );
            let ct = ct.finish();
            // Our loop's error first: it is the cause if both failed.
            let (run, ct) = (run?, ct?);
            let aa = match (aa_control && aligned, sched.phase_us) {
                (true, Some(phase_us)) => {
                    println!("{phase}: A/A control, cyclictest in our loop's place (FIFO {}, {phase_us} us after the first) beside cyclictest (FIFO {ct_prio}) for {duration_s} s ...", sched.fifo_priority);
                    Some(cyclictest_aa(
                        &CtPlace {
                            prio: ct_prio,
                            aligned_offset_us: Some(0),
                            ..place
                        },
                        &CtPlace {
                            prio: sched.fifo_priority,
                            aligned_offset_us: Some(u64::from(phase_us)),
                            ..place
                        },
                        duration_s,
                        late_ns,
                    )?)
                }
                _ => None,
            };
            Ok((start_ns, run, ct, aa))
        })();
        if let Some(mut l) = load {
            let _ = l.kill();
            let _ = l.wait();
        }
        let (start_ns, run, ct, aa) = measured?;
        let (ours, window_ns, rt_status, late_at, cycle_time) = (
            run.wake,
            run.window_ns,
            run.timing.rt_status,
            run.timing.late_cycles_at,
            run.timing.cycle_time_us,
        );
        if ct.histogram.count() < ours.count() {
            println!(
                "note: cyclictest ran {} cycles, fewer than our {}: it did not cover all of our window",
                ct.histogram.count(),
                ours.count()
            );
        }
        let (o, c) = (
            Sampled::of(&ours, late_ns),
            Sampled::of(&ct.histogram, late_ns),
        );
        // Our late cycles against cyclictest's wake-ups laid out in time (its schedule is known
        // only when it is second-aligned).
        let pairing = aligned.then(|| {
            let ours_late: Vec<hvs::cyclictest::Wake> = late_at
                .iter()
                .map(|l| hvs::cyclictest::Wake {
                    target_ns: l.target_ns,
                    latency_ns: l.latency_ns,
                })
                .collect();
            let ct_wakes = hvs::cyclictest::timeline(start_ns, period_us * 1_000, &ct.samples_us);
            Pairing::of(&ours_late, &ct_wakes, late_ns, window_ns)
        });
        if late_at.len() == hvs::runtime::LATE_CYCLES_KEPT {
            println!(
                "note: only our first {} late cycles are kept for the pairing",
                hvs::runtime::LATE_CYCLES_KEPT
            );
        }
        let (mut ours_json, mut ct_json) = (o.json(), c.json());
        ours_json["late_cycles_at"] = serde_json::json!(late_at);
        ours_json["cycle_time_us"] = serde_json::json!(cycle_time);
        ours_json["rt_status"] = serde_json::json!(rt_status);
        ours_json["histogram_us"] = serde_json::json!(ours.nonzero_bins());
        ct_json["histogram_us"] = serde_json::json!(ct.histogram.nonzero_bins());
        let aa_sampled = aa.as_ref().map(|r| {
            (
                Sampled::of(&r.first.histogram, late_ns),
                Sampled::of(&r.second.histogram, late_ns),
                r.pairing,
            )
        });
        results.push(serde_json::json!({
            "phase": phase,
            "ours": ours_json,
            "cyclictest": ct_json,
            "ratio_p99": o.latency.p99 / c.latency.p99,
            // a: ours, b: cyclictest.
            "late_pairing": pairing,
            "aa_control": aa_sampled.as_ref().map(|(f, s, p)| serde_json::json!({
                "cyclictest": f.json(),
                "cyclictest_in_our_place": s.json(),
                "ratio_p99": s.latency.p99 / f.latency.p99,
                // a: cyclictest in our place, b: cyclictest.
                "late_pairing": p,
            })),
        }));
        o.print(phase, "ours");
        c.print(phase, "cyclictest");
        println!(
            "{phase:>6}  ratio ours / cyclictest: p99 {:.2}x, p99.9 {:.2}x, late cycles {} vs {}  ({rt_status})",
            o.latency.p99 / c.latency.p99,
            o.latency.p999 / c.latency.p999,
            o.late,
            c.late,
        );
        if let Some(p) = &pairing {
            p.print(phase, "ours", "cyclictest");
        }
        if let Some((f, s, p)) = &aa_sampled {
            s.print(phase, "A/A in our place");
            f.print(phase, "A/A cyclictest");
            println!(
                "{phase:>6}  A/A ratio (two cyclictests in the same places): p99 {:.2}x, late cycles {} vs {}",
                s.latency.p99 / f.latency.p99,
                s.late,
                f.late,
            );
            p.print(phase, "A/A in our place", "A/A cyclictest");
        }
    }
    let mut end_to_end = serde_json::Value::Null;
    if end_to_end_s > 0.0 {
        println!("end-to-end: hvs run (HVS) for {end_to_end_s} s ...");
        let dir = std::env::temp_dir().join(format!("hvs-bench-e2e-{}", std::process::id()));
        let record = hvs::runtime::run(&runtime, Method::Hvs, end_to_end_s, &dir)?;
        for (method, p50, p99) in &record.capture_to_command_ms {
            println!("end-to-end capture -> command, {method}: p50 {p50:.1} ms, p99 {p99:.1} ms");
        }
        end_to_end = serde_json::json!({
            "duration_s": end_to_end_s,
            "decisions": record.decisions,
            "task_completed": record.task_completed,
            "capture_to_command_ms": record.capture_to_command_ms
                .iter()
                .map(|(m, p50, p99)| serde_json::json!({ "method": m, "p50": p50, "p99": p99 }))
                .collect::<Vec<_>>(),
        });
        let _ = std::fs::remove_dir_all(&dir);
    }
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    let version = std::fs::read_to_string("/proc/version").unwrap_or_default();
    let report = serde_json::json!({
        "environment": {
            "kernel": kernel.trim(),
            "version": version.trim(),
            "preempt_rt": version.contains("PREEMPT_RT"),
            "cpus": cpus,
            "loop_cpu": loop_cpu,
            "fifo_priority": sched.fifo_priority,
            "period_us": period_us,
            "duration_s": duration_s,
            "side_by_side": true,
            "phase_us_after_cyclictest": if aligned { sched.phase_us } else { None },
            "cyclictest_priority": ct_prio,
        },
        "phases": results,
        "end_to_end": end_to_end,
    });
    if let Some(path) = out {
        report::write_json(&path, &report)?;
    }
    Ok(())
}

fn cmd_bench_dlbvs(card: &Path, runs: usize, python: &str) -> Result<()> {
    let c = hvs::dlbvs::load_card(card)?;
    let mut model = hvs::dlbvs::DlbvsModel::load(card, c.image_width_px, c.image_height_px)?;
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
