//! `hvs faults matrix`: every plan of a folder, the simulator's in parallel, the real-process
//! ones one after another, and the table of their typed results (`matrix.md`, and the
//! documentation page `docs/fault-matrix.md` with `--doc`).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::{rt_plan, sim_plan, Checked};
use hvs::config::{PlanMode, RtPlanFile, Scenario};
use hvs::io::report;

/// What the documentation page says of the table's columns (above the table).
const COLUMNS_EXPLAINED: &str = "\
\"Injected\" counts where the faults were injected (frames, processes, servo replies); misses,
late and future-dated estimates are what control detected, \"also detected\" what the
estimators, the supervisor, the guard and the bus bridge noticed (duplicates, capture restarts
and estimates late within the deadline cause no miss; a frame dropped at the very end of a
simulator run would miss after the run has ended; the plant's one `stale_commands_held` at the
end of a run is the orderly stop, which ends control first so that the robot holds its last
command). \"Time to recover\" runs from the last fault (a process fault's end, the last frame,
estimate, impact or serial fault hit) to the moment from which the pose stays within the
completion tolerance (0: it never left it; \"–\": the plan records no fault time). Garbled
frames are not detected: IBVS finds no features in them and DLBVS's step on one is applied,
bounded by the step limit, so `rt-corrupt-frames` stops them at frame 200. Per-fault detail:
the simulator's `telemetry.csv` of a plan names the faults that hit each row's frame (`faults`
column); a real-process run writes `faults.csv` (each process fault with its time and the
decisions of the second after it, each frame hit and whether a decision applied it). What the
plans inject and the invariants they check: [failing-safe.md](failing-safe.md#fault-plans).
";

/// Runs every plan of `dir` into `out`, writes `out/matrix.md` (and the page `doc`, if asked).
pub fn write(dir: &Path, out: &Path, jobs: usize, doc: Option<&Path>) -> Result<Vec<Checked>> {
    let t0 = std::time::Instant::now();
    let checked = run_all(dir, out, jobs)?;
    let table = matrix_md(&checked);
    let path = out.join("matrix.md");
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    report::write_atomic(&path, table.as_bytes())?;
    println!("matrix: {}", path.display());
    if let Some(doc) = doc {
        let page = format!(
            "# Fault matrix\n\nWritten by `hvs faults matrix --doc {}` ({} plans in {:.0} s).\n\n{COLUMNS_EXPLAINED}\n{table}",
            doc.display(),
            checked.len(),
            t0.elapsed().as_secs_f64(),
        );
        report::write_atomic(doc, page.as_bytes())?;
        println!("page: {}", doc.display());
    }
    Ok(checked)
}

/// Runs every plan of `dir` into `out/<plan name>`: the simulator's `jobs` at a time, then
/// the real-process ones one after another (each owns the machine's real-time setup).
fn run_all(dir: &Path, out: &Path, jobs: usize) -> Result<Vec<Checked>> {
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
