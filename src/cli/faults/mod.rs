//! `hvs faults run PLAN | matrix`: fault plans (`rt-config/faults/*.toml`) through the lockstep
//! simulator (the runtime's control task under a simulated clock, [`sim_plan`]) or through real
//! processes ([`rt_plan`]); every run is checked against the invariants of
//! `hvs::core::invariants` from its telemetry rows, and the command fails when one does not
//! hold. The matrix is a table of the typed results ([`Checked`]).

mod checked;
mod matrix;
pub(crate) mod rt_plan;
mod sim_plan;

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

pub(crate) use self::checked::Checked;
use super::default_jobs;
use hvs::config::{PlanMode, RtPlanFile, Scenario};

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
        /// Run a real-process plan this long instead of its `duration_s` (a short version).
        #[arg(long)]
        duration_s: Option<f64>,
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
        /// Also write the matrix as a documentation page (e.g. docs/fault-matrix.md).
        #[arg(long)]
        doc: Option<PathBuf>,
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
            duration_s,
        } => run_plan(&plan, out, mode, &base, duration_s)?,
        What::Matrix {
            dir,
            out,
            jobs,
            doc,
        } => matrix::write(&dir, &out, jobs, doc.as_deref())?,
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

/// `hvs faults run`: one plan in the mode asked for (default: its own), into `out` (default:
/// runs/faults/<plan name>).
fn run_plan(
    plan: &Path,
    out: Option<PathBuf>,
    mode: Option<PlanModeArg>,
    base: &Path,
    duration_s: Option<f64>,
) -> Result<Vec<Checked>> {
    let default_out = |name: &str| {
        out.clone()
            .unwrap_or_else(|| Path::new("runs/faults").join(name))
    };
    let rt_run = |mut rt: RtPlanFile, out: PathBuf| -> Result<Vec<Checked>> {
        if let Some(d) = duration_s {
            if !(d.is_finite() && d > 0.0) {
                bail!("--duration-s {d}: a positive number of seconds");
            }
            rt.duration_s = d;
        }
        Ok(vec![rt_plan::check(plan, &rt, &out)?])
    };
    match (hvs::config::plan_mode(plan)?, mode) {
        (PlanMode::Sim, None | Some(PlanModeArg::Sim)) => {
            if duration_s.is_some() {
                bail!("--duration-s: a simulator plan runs its iterations (use --mode rt)");
            }
            let scenario = Scenario::load(plan)?;
            sim_plan::check(&scenario, &default_out(&scenario.spec.name))
        }
        (PlanMode::Sim, Some(PlanModeArg::Rt)) => {
            // The base is absolute: the plan's folder does not matter.
            let rt = rt_plan::from_sim_plan(plan, base)?;
            let out = default_out(&format!("{}-rt", rt.name));
            rt_run(rt, out)
        }
        (PlanMode::Rt, Some(PlanModeArg::Sim)) => bail!(
            "{}: an rt plan (processes, serial line, CPU load) runs with real processes only",
            plan.display()
        ),
        (PlanMode::Rt, _) => {
            let rt = RtPlanFile::load(plan)?;
            let out = default_out(&rt.name);
            rt_run(rt, out)
        }
    }
}
