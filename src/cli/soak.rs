//! `hvs soak`: back-to-back `hvs run`s of real-process fault plans drawn at random (seeded),
//! each checked against the invariants as `hvs faults run` checks it, while a sampler thread
//! measures every process of the run (RSS, open fds, threads) and the machine's iceoryx2
//! resources are counted after every run. The report (`io::report::soak`) judges whether
//! anything grows without bound; the command fails when something does, when a decision is
//! lost, or when an invariant breaks.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};

use super::faults::rt_plan;
use hvs::config::{PlanMode, RtPlanFile, SoakConfig};
use hvs::io::procfs;
use hvs::io::report::runtime::RunRecord;
use hvs::io::report::soak::{self, AfterRun, SoakRecord, SoakRun, SOAK_PROCESS};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// How long to go on starting runs (s); the run under way at the end finishes.
    #[arg(long, default_value_t = 3600.0)]
    duration_s: f64,
    /// Real-process fault plans: a folder (its `mode = "rt"` plans) or plan files; repeatable.
    #[arg(long, default_value = "rt-config/faults")]
    plans: Vec<PathBuf>,
    /// Seed of the plans' draw.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "runs/soak")]
    out: PathBuf,
    /// Run every plan this long instead of its `duration_s` (a short soak).
    #[arg(long)]
    run_s: Option<f64>,
    /// How often to measure and how growth is judged.
    #[arg(long, default_value = "rt-config/soak.toml")]
    config: PathBuf,
    /// Keep every run's folder (telemetry, plots, fault logs: about 0.5 MB a run); by default
    /// only the folders of runs that broke an invariant or lost a decision are kept.
    #[arg(long)]
    keep_runs: bool,
}

pub fn run(args: Args) -> Result<()> {
    let cfg: SoakConfig = hvs::config::load_validated(&args.config)?;
    if !(args.duration_s.is_finite() && args.duration_s > 0.0) {
        bail!(
            "--duration-s {}: a positive number of seconds",
            args.duration_s
        );
    }
    if let Some(d) = args.run_s.filter(|d| !(d.is_finite() && *d > 0.0)) {
        bail!("--run-s {d}: a positive number of seconds");
    }
    let plans = real_process_plans(&args.plans)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let t0 = Instant::now();
    let samples_path = args.out.join(soak::SAMPLES_FILE);
    let sampler = Sampler::start(&cfg, t0, &samples_path)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let (mut runs, mut after) = (Vec::new(), Vec::new());
    while t0.elapsed().as_secs_f64() < args.duration_s {
        let k = runs.len() + 1;
        let (path, plan) = &plans[rng.gen_range(0..plans.len())];
        let mut plan = plan.clone();
        if let Some(d) = args.run_s {
            plan.duration_s = d;
        }
        sampler.run.store(k, Ordering::Relaxed);
        let out = args.out.join(format!("runs/{k:04}-{}", plan.name));
        let t_start_s = t0.elapsed().as_secs_f64();
        // A run that cannot be checked at all (its files unwritable) ends the soak, with its
        // report.
        let checked = match rt_plan::check(path, &plan, &out) {
            Ok(c) => c,
            Err(e) => {
                let mut run = soak_run(k, &plan, t_start_s, None, None);
                run.broken
                    .push(format!("the run could not be checked: {e:#}"));
                runs.push(run);
                after.push(after_run(k, t0)?);
                break;
            }
        };
        let record: Option<RunRecord> = serde_json::from_str(
            &std::fs::read_to_string(out.join("summary.json")).unwrap_or_default(),
        )
        .ok();
        let run = soak_run(k, &plan, t_start_s, Some(&checked), record.as_ref());
        if !args.keep_runs && run.broken.is_empty() && run.lost == 0 && run.reconciled {
            let _ = std::fs::remove_dir_all(&out);
        }
        let a = after_run(k, t0)?;
        println!(
            "soak {:>6.0} s  run {k:>4} {:<28} {}  {} decisions, {} lost; soak RSS {} KiB, fds {}; /dev/shm {}, node folders {}",
            a.t_s,
            plan.name,
            if run.broken.is_empty() { "ok  " } else { "FAIL" },
            run.decisions,
            run.lost,
            a.soak.rss_kib,
            a.soak.fds,
            a.shm_segments,
            a.node_folders
        );
        // A run that ended early without a failure was stopped by SIGINT/SIGTERM: so is the soak.
        let stopped = record.as_ref().is_some_and(|r| {
            r.failure.is_none() && r.duration_s + STOPPED_EARLY_S < plan.duration_s
        });
        runs.push(run);
        after.push(a);
        if stopped {
            println!("soak: stopped by a signal after {k} run(s)");
            break;
        }
    }
    sampler.stop()?;
    let samples = soak::read_samples(&samples_path)?;
    let names = plans.iter().map(|(_, p)| p.name.clone()).collect();
    let record = SoakRecord::judged(
        args.seed,
        args.duration_s,
        names,
        runs,
        after,
        samples,
        &cfg,
    );
    soak::write(&args.out, &record)?;
    println!("{}", soak::markdown(&record));
    println!("report: {}", args.out.join("soak.md").display());
    if !record.failures.is_empty() {
        bail!("the soak failed: {}", record.failures.join("; "));
    }
    Ok(())
}

/// A run that ends this much before its duration without a failure was stopped (s).
const STOPPED_EARLY_S: f64 = 0.5;

/// The real-process plans among `paths` (folders: every plan in them), sorted by path.
fn real_process_plans(paths: &[PathBuf]) -> Result<Vec<(PathBuf, RtPlanFile)>> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let listed = std::fs::read_dir(p).with_context(|| format!("{}", p.display()))?;
            let mut found: Vec<PathBuf> = (listed.filter_map(|e| e.ok().map(|e| e.path())))
                .filter(|f| f.extension().is_some_and(|e| e == "toml"))
                .collect();
            found.sort();
            for f in found {
                if hvs::config::plan_mode(&f)? == PlanMode::Rt {
                    files.push(f);
                }
            }
        } else if hvs::config::plan_mode(p)? == PlanMode::Rt {
            files.push(p.clone());
        } else {
            bail!("{}: not a real-process plan (mode = \"rt\")", p.display());
        }
    }
    if files.is_empty() {
        bail!("--plans: no real-process plan (mode = \"rt\") in {paths:?}");
    }
    files
        .into_iter()
        .map(|f| Ok((f.clone(), RtPlanFile::load(&f)?)))
        .collect()
}

/// One run's line of the record: the invariants that broke, the decisions against control's
/// count.
fn soak_run(
    k: usize,
    plan: &RtPlanFile,
    t_start_s: f64,
    checked: Option<&super::faults::Checked>,
    record: Option<&RunRecord>,
) -> SoakRun {
    SoakRun {
        run: k,
        plan: plan.name.clone(),
        t_start_s,
        duration_s: record.map_or(0.0, |r| r.duration_s),
        broken: (checked.iter().flat_map(|c| &c.verdicts))
            .filter(|v| !v.holds)
            .map(|v| format!("{}: {}", v.name, v.detail))
            .collect(),
        decisions: record.map_or(0, |r| r.decisions),
        decisions_by_control: record.and_then(|r| r.decisions_by_control),
        lost: record.map_or(0, |r| r.telemetry_lost),
        reconciled: record.is_some_and(|r| r.telemetry_reconciled),
    }
}

/// The machine and the soak process after run `k`: the least of [`AFTER_RUN_READS`] readings a
/// few milliseconds apart, so that a moment's file (the sampler's own `/proc` listing) does not
/// count and a level that stays does.
fn after_run(k: usize, t0: Instant) -> Result<AfterRun> {
    let (nodes, shm, prefix) = hvs::runtime::ports::resource_locations();
    let mut least: Option<AfterRun> = None;
    for _ in 0..AFTER_RUN_READS {
        let u = procfs::usage(std::process::id() as i32).context("reading /proc/self")?;
        let a = AfterRun {
            t_s: t0.elapsed().as_secs_f64(),
            run: k,
            shm_segments: procfs::count_entries(&shm, &prefix),
            node_folders: procfs::count_folders(&nodes),
            soak: u,
        };
        least = Some(match least {
            None => a,
            Some(l) => AfterRun {
                shm_segments: l.shm_segments.min(a.shm_segments),
                node_folders: l.node_folders.min(a.node_folders),
                soak: procfs::Usage {
                    rss_kib: l.soak.rss_kib.min(a.soak.rss_kib),
                    fds: l.soak.fds.min(a.soak.fds),
                    threads: l.soak.threads.min(a.soak.threads),
                },
                ..a
            },
        });
        std::thread::sleep(AFTER_RUN_GAP);
    }
    least.context("no reading")
}

/// Readings of the machine after a run, and the time between them.
const AFTER_RUN_READS: usize = 3;
const AFTER_RUN_GAP: Duration = Duration::from_millis(20);

/// The thread that measures the soak process and every `hvs` child of it each period, each
/// sample appended to `samples.csv` as taken: the soak keeps nothing of them in memory, so its
/// own resident memory measures the supervisor's, not the soak's record.
struct Sampler {
    run: Arc<AtomicUsize>,
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Result<()>>,
}

impl Sampler {
    fn start(cfg: &SoakConfig, t0: Instant, path: &Path) -> Result<Self> {
        use std::io::Write;
        let exe = std::env::current_exe().context("finding this program")?;
        let period = Duration::from_secs_f64(cfg.sample_period_s);
        let run = Arc::new(AtomicUsize::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (r, s) = (run.clone(), stop.clone());
        let file = std::fs::File::create(path)
            .with_context(|| format!("{}: cannot create", path.display()))?;
        let path = path.to_path_buf();
        let thread = std::thread::Builder::new()
            .name("soak-sampler".into())
            .spawn(move || -> Result<()> {
                let mut csv = std::io::BufWriter::new(file);
                let mut line = String::new();
                writeln!(csv, "{}", soak::SAMPLES_HEADER)?;
                while !s.load(Ordering::Relaxed) {
                    let t_s = t0.elapsed().as_secs_f64();
                    let k = r.load(Ordering::Relaxed);
                    for (process, usage) in measure(&exe) {
                        line.clear();
                        soak::sample_line(t_s, k, &process, &usage, &mut line);
                        csv.write_all(line.as_bytes())?;
                    }
                    csv.flush()
                        .with_context(|| format!("{}: cannot write", path.display()))?;
                    std::thread::sleep(period);
                }
                Ok(())
            })
            .context("starting the sampler thread")?;
        Ok(Self { run, stop, thread })
    }

    fn stop(self) -> Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        (self.thread.join()).map_err(|_| anyhow::anyhow!("the sampler thread panicked"))?
    }
}

/// The soak process and each of its children running `exe`, by name (`infer-ibvs` for an
/// estimator).
fn measure(exe: &Path) -> Vec<(String, procfs::Usage)> {
    let me = std::process::id() as i32;
    let exe = exe.to_string_lossy();
    let mut out: Vec<(String, procfs::Usage)> = procfs::usage(me)
        .map(|u| (SOAK_PROCESS.to_string(), u))
        .into_iter()
        .collect();
    for (pid, argv) in procfs::children(me) {
        if argv.first().map(String::as_str) != Some(exe.as_ref()) {
            continue;
        }
        let Some(usage) = procfs::usage(pid) else {
            continue;
        };
        out.push((process_name(&argv), usage));
    }
    out
}

/// `capture`, `control`, `plant`, `infer-dlbvs`, ...: an `hvs` child's subcommand.
fn process_name(argv: &[String]) -> String {
    let sub = argv.get(1).cloned().unwrap_or_default();
    match argv.iter().position(|a| a == "--method") {
        Some(i) if sub == "infer" => format!("infer-{}", argv.get(i + 1).map_or("", |m| m)),
        _ => sub,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_child_is_named_by_its_subcommand_and_an_estimator_by_its_method() {
        let argv = |s: &str| s.split(' ').map(String::from).collect::<Vec<_>>();
        assert_eq!(process_name(&argv("/x/hvs capture --config a")), "capture");
        assert_eq!(
            process_name(&argv("/x/hvs infer --config a --method dlbvs")),
            "infer-dlbvs"
        );
    }
}
