//! `hvs sim`: lockstep runs of a scenario, with their reports.

use std::path::{Path, PathBuf};

use anyhow::Result;

use super::{progress_bar, run_dir, selected_methods};
use hvs::config::{Method, Scenario};
use hvs::io::report;
use hvs::sim::runs as sim;

const DEFAULT_SCENARIO: &str = "rt-config/scenarios/simulation.toml";

/// Lockstep simulation of a scenario: render -> estimate -> apply, one iteration at a time.
/// Writes telemetry.csv, timing.csv, summary.json and plot.png per run.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Scenario file (rt-config/scenarios/*.toml).
    #[arg(long, default_value = DEFAULT_SCENARIO)]
    pub scenario: PathBuf,
    /// Output folder (default: runs/<scenario name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run only these methods of the scenario (comma-separated: hvs,dlbvs,ibvs).
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<Method>>,
    /// Worker threads (runs are independent; 1 keeps the measured iteration times clean).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Controller settings instead of the configuration directory's controller.toml (a what-if:
    /// other gains, the noise band off; its model_card stays relative to that directory).
    #[arg(long)]
    pub controller: Option<PathBuf>,
    /// Turn the noise band off (`[hybrid.noise_band]`): the paper's constant gains, the control
    /// experiment of the noise-robustness scenario.
    #[arg(long)]
    pub no_noise_band: bool,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        scenario: scenario_path,
        out,
        methods: only,
        jobs,
        controller,
        no_noise_band,
    } = args;
    let scenario_path = scenario_path.as_path();
    let mut scenario = Scenario::load(scenario_path)?;
    if let Some(file) = &controller {
        scenario.config.controller = hvs::config::load_validated(file)?;
    }
    if no_noise_band {
        scenario.config.controller.hybrid.noise_band = None;
    }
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
