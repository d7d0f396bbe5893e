//! `hvs faults run PLAN | matrix`: fault plans (`rt-config/faults/*.toml`) through the lockstep
//! simulator (the runtime's control task under a simulated clock, [`sim_plan`]) or through real
//! processes ([`rt_plan`]); every run is checked against the invariants of
//! `hvs::core::invariants` from its telemetry rows, and the command fails when one does not
//! hold. The matrix is a table of the typed results ([`Checked`]).

mod checked;
mod rt_plan;
mod sim_plan;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use self::checked::Checked;
use super::default_jobs;
use hvs::config::{PlanMode, RtPlanFile, Scenario};
use hvs::io::report;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    what: What,
}

#[derive(clap::Subcommand, Debug)]
enum What {
    /// One plan: its runs (files as `hvs sim` or `hvs run` write them) and their invariants.
    Run {
        plan: PathBuf,
        /// Output folder (default: runs/faults/<plan name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// sim (the lockstep simulator) or rt (real processes); default: the plan's `mode`. A
        /// simulator plan runs in rt mode on --base with its frame faults, start and target.
        #[arg(long)]
        mode: Option<PlanModeArg>,
        /// The runtime config a simulator plan runs on in rt mode.
        #[arg(long, default_value = "rt-config/rt.toml")]
        base: PathBuf,
    },
    /// Every plan of a folder: `matrix.md` with each run's faults, misses, late estimates,
    /// completion and invariants.
    Matrix {
        #[arg(long, default_value = "rt-config/faults")]
        dir: PathBuf,
        #[arg(long, default_value = "runs/faults")]
        out: PathBuf,
        /// Plans run at once (each one single-threaded).
        #[arg(long, default_value_t = default_jobs())]
        jobs: usize,
    },
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum PlanModeArg {
    Sim,
    Rt,
}

pub fn run(args: Args) -> Result<()> {
    let checked = match args.what {
        What::Run {
            plan,
            out,
            mode,
            base,
        } => {
            let plan_mode = hvs::config::plan_mode(&plan)?;
            match (plan_mode, mode) {
                (PlanMode::Sim, None | Some(PlanModeArg::Sim)) => {
                    let scenario = Scenario::load(&plan)?;
                    let out =
                        out.unwrap_or_else(|| Path::new("runs/faults").join(&scenario.spec.name));
                    sim_plan::check(&scenario, &out)?
                }
                (PlanMode::Sim, Some(PlanModeArg::Rt)) => {
                    let rt_plan = rt_plan::from_sim_plan(&plan, &base)?;
                    let out = out.unwrap_or_else(|| {
                        Path::new("runs/faults").join(format!("{}-rt", rt_plan.name))
                    });
                    // The base is absolute: the plan's folder does not matter.
                    vec![rt_plan::check(&plan, &rt_plan, &out)?]
                }
                (PlanMode::Rt, Some(PlanModeArg::Sim)) => bail!(
                    "{}: an rt plan (processes, serial line, CPU load) runs with real processes only",
                    plan.display()
                ),
                (PlanMode::Rt, _) => {
                    let rt_plan = RtPlanFile::load(&plan)?;
                    let out = out.unwrap_or_else(|| Path::new("runs/faults").join(&rt_plan.name));
                    vec![rt_plan::check(&plan, &rt_plan, &out)?]
                }
            }
        }
        What::Matrix { dir, out, jobs } => {
            let checked = matrix(&dir, &out, jobs)?;
            let path = out.join("matrix.md");
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            report::write_atomic(&path, matrix_md(&checked).as_bytes())?;
            println!("matrix: {}", path.display());
            checked
        }
    };
    for c in &checked {
        for v in &c.verdicts {
            let mark = if v.holds { "ok  " } else { "FAIL" };
            println!(
                "{:<24} {:<3} {:<6} {mark} {:<48} {}",
                c.plan, c.mode, c.method, v.name, v.detail
            );
        }
    }
    let failed = checked.iter().filter(|c| !c.holds()).count();
    if failed > 0 {
        bail!("{failed} of {} run(s) broke an invariant", checked.len());
    }
    println!("every invariant holds in {} run(s)", checked.len());
    Ok(())
}

/// Runs every plan of `dir` into `out/<plan name>`: the simulator's `jobs` at a time, then
/// the real-process ones one after another (each owns the machine's real-time setup).
fn matrix(dir: &Path, out: &Path, jobs: usize) -> Result<Vec<Checked>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    paths.sort();
    let mut sim_paths = Vec::new();
    let mut rt_plans = Vec::new();
    for p in paths {
        match hvs::config::plan_mode(&p)? {
            PlanMode::Sim => sim_paths.push(p),
            PlanMode::Rt => rt_plans.push((RtPlanFile::load(&p)?, p)),
        }
    }
    let mut all = sim_matrix(&sim_paths, out, jobs)?;
    for (plan, path) in &rt_plans {
        all.push(rt_plan::check(path, plan, &out.join(&plan.name))?);
    }
    Ok(all)
}

/// The simulator's plans, `jobs` at a time.
fn sim_matrix(paths: &[PathBuf], out: &Path, jobs: usize) -> Result<Vec<Checked>> {
    let plans = paths
        .iter()
        .map(|p| Scenario::load(p).map_err(anyhow::Error::from))
        .collect::<Result<Vec<_>>>()?;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs.clamp(1, plans.len().max(1)) {
            s.spawn(|| loop {
                let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(plan) = plans.get(k) else { break };
                let r = sim_plan::check(plan, &out.join(&plan.spec.name));
                results
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push((k, r));
            });
        }
    });
    let mut results = results.into_inner().unwrap_or_else(|e| e.into_inner());
    results.sort_by_key(|(k, _)| *k);
    let mut all = Vec::new();
    for (_, r) in results {
        all.extend(r?);
    }
    Ok(all)
}

fn matrix_md(checked: &[Checked]) -> String {
    let mut md = String::from(
        "| plan | mode | method | run | faults | injected | misses | late estimates | future-dated dropped | also detected | final \\|q − q*\\|∞ (mm) | servoing completed | time to recover (s) | invariants |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for c in checked {
        let broken: Vec<&str> = c
            .verdicts
            .iter()
            .filter(|v| !v.holds)
            .map(|v| v.name)
            .collect();
        let verdict = if broken.is_empty() {
            format!("all {} hold", c.verdicts.len())
        } else {
            format!("FAILED: {}", broken.join("; "))
        };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.4} | {} | {} | {verdict} |",
            c.plan,
            c.mode,
            c.method,
            c.run,
            c.faults,
            c.injected,
            c.misses,
            c.late,
            c.future,
            if c.detected.is_empty() {
                "–"
            } else {
                &c.detected
            },
            c.final_error_mm,
            if c.completed() { "yes" } else { "no" },
            c.time_to_recover()
        );
    }
    md
}
