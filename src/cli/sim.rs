//! `hvs sim`: lockstep runs of a scenario, with their reports.

use std::path::{Path, PathBuf};

use anyhow::Result;

use super::{progress_bar, run_dir, selected_methods};
use hvs::config::{Method, Scenario};
use hvs::io::mcap::FrameSelection;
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
    /// IBVS ignores the camera's distortion (the calibration's intrinsics, the corners as
    /// detected): what the lens costs when it is not modelled. The frames still come through it.
    #[arg(long)]
    pub ibvs_ignores_distortion: bool,
    /// Run the scenario once per seed of its camera and actuator noise instead of its own `seed`
    /// ("1-8" or "1,4,7"); each seed's runs go to <out>/seed-<n>, and a table gives each method's
    /// convergence, final SAD and TPL per seed and their mean (Table 2's relations over seeds).
    #[arg(long, value_parser = parse_seeds)]
    pub seeds: Option<Seeds>,
    /// Record each run's frames and decisions as it goes into run.mcap beside its telemetry.csv
    /// (MCAP: Foxglove opens it; docs/foxglove.md).
    #[arg(long)]
    pub mcap: bool,
    /// With --mcap: which frames to keep, `every`, `none` or every Nth (e.g. 10).
    #[arg(long, default_value = "every", value_parser = FrameSelection::parse)]
    pub mcap_frames: FrameSelection,
}

/// The noise seeds of `--seeds`.
#[derive(Clone, Debug)]
pub struct Seeds(Vec<u64>);

fn parse_seeds(text: &str) -> Result<Seeds, String> {
    let number = |s: &str| {
        s.trim()
            .parse::<u64>()
            .map_err(|e| format!("seed {s:?} in {text:?}: {e}"))
    };
    let seeds = match text.split_once('-') {
        Some((lo, hi)) => {
            let (lo, hi) = (number(lo)?, number(hi)?);
            if lo > hi {
                return Err(format!("empty seed range {text:?} ({lo} > {hi})"));
            }
            (lo..=hi).collect()
        }
        None => text.split(',').map(number).collect::<Result<Vec<_>, _>>()?,
    };
    Ok(Seeds(seeds))
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        scenario: scenario_path,
        out,
        methods: only,
        jobs,
        controller,
        no_noise_band,
        ibvs_ignores_distortion,
        seeds,
        mcap,
        mcap_frames,
    } = args;
    let mcap = mcap.then_some(mcap_frames);
    let scenario_path = scenario_path.as_path();
    let mut scenario = Scenario::load(scenario_path)?;
    if let Some(file) = &controller {
        scenario.config.controller = hvs::config::load_validated(file)?;
    }
    if no_noise_band {
        scenario.config.controller.hybrid.noise_band = None;
    }
    scenario.config.camera.ibvs_ignores_distortion = ibvs_ignores_distortion;
    let methods = selected_methods(&scenario, only)?;
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&scenario.spec.name));
    let Some(Seeds(seeds)) = seeds else {
        let summaries = run_scenario(&scenario, &methods, jobs, mcap, &out)?;
        print_summary(&scenario, &summaries, &out);
        return Ok(());
    };
    let mut all = Vec::with_capacity(seeds.len() * methods.len());
    for &seed in &seeds {
        scenario.spec.seed = seed;
        all.extend(run_scenario(
            &scenario,
            &methods,
            jobs,
            mcap,
            &out.join(format!("seed-{seed}")),
        )?);
    }
    report::write_json(&out.join("seeds-summary.json"), &all)?;
    print_seeds(&scenario, &methods, &all, &out);
    Ok(())
}

/// Every run of every method of `scenario`, with their reports (and recordings, with `mcap`)
/// under `out`.
fn run_scenario(
    scenario: &Scenario,
    methods: &[Method],
    jobs: usize,
    mcap: Option<FrameSelection>,
    out: &Path,
) -> Result<Vec<report::Summary>> {
    let runs = sim::run_specs(scenario);
    let total = u64::from(scenario.spec.iterations) * (runs.len() * methods.len()) as u64;
    let bar = progress_bar(total, &scenario.spec.name);
    let mut summaries = Vec::with_capacity(runs.len() * methods.len());
    for &method in methods {
        let results = match mcap {
            None => sim::run_many(scenario, method, &runs, jobs, &|| bar.inc(1))?,
            Some(frames) => {
                let dir_of =
                    |s: &sim::RunSpec| run_dir(out, method, methods.len(), s.index, runs.len());
                super::sim_mcap::run_many(scenario, method, &runs, jobs, frames, &dir_of, &bar)?
            }
        };
        for result in &results {
            let dir = run_dir(out, method, methods.len(), result.spec.index, runs.len());
            summaries.push(report::write_run(&dir, scenario, result)?);
        }
    }
    bar.finish_and_clear();
    if summaries.len() > 1 {
        report::write_json(&out.join("scenario-summary.json"), &summaries)?;
    }
    Ok(summaries)
}

/// Per method and seed: convergence iteration, final SAD and TPL (run 0 of each seed, the
/// scenario's first start), then each method's mean over the seeds.
fn print_seeds(scenario: &Scenario, methods: &[Method], all: &[report::Summary], out: &Path) {
    println!(
        "scenario {} ({}), {} iterations, run 0 per seed",
        scenario.spec.name,
        scenario.file.display(),
        scenario.spec.iterations
    );
    let row = |method: &str, seed: &str, complete: &str, conv: &str, sad: f64, tpl: [f64; 2]| {
        let tpl = format!("({:.3}, {:.3})", tpl[0], tpl[1]);
        println!("{method:>6} {seed:>6} {complete:>9} {conv:>10} {sad:>9.4} {tpl:>17}");
    };
    println!(
        "{:>6} {:>6} {:>9} {:>10} {:>9} {:>17}",
        "method", "seed", "complete", "conv. it.", "final SAD", "TPL (q1, q2)"
    );
    for &method in methods {
        let rows: Vec<_> = all
            .iter()
            .filter(|s| s.method == method.name() && s.run == 0)
            .collect();
        for s in &rows {
            let m = &s.metrics;
            let complete = if m.task_completed { "yes" } else { "NO" };
            let conv = fmt_opt(m.convergence_iteration);
            row(
                &s.method,
                &s.seed.to_string(),
                complete,
                &conv,
                m.final_sad,
                m.tpl,
            );
        }
        let n = rows.len().max(1) as f64;
        let mean = |f: &dyn Fn(&report::Metrics) -> f64| {
            rows.iter().map(|s| f(&s.metrics)).sum::<f64>() / n
        };
        let completed = rows.iter().filter(|s| s.metrics.task_completed).count();
        let conv = match rows
            .iter()
            .map(|s| s.metrics.convergence_iteration)
            .sum::<Option<usize>>()
        {
            Some(total) => format!("{:.2}", total as f64 / n),
            None => "never".to_string(),
        };
        row(
            method.name(),
            "mean",
            &format!("{completed}/{}", rows.len()),
            &conv,
            mean(&|m| m.final_sad),
            [mean(&|m| m.tpl[0]), mean(&|m| m.tpl[1])],
        );
    }
    println!("outputs in {}", out.display());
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

#[cfg(test)]
mod tests {
    use super::parse_seeds;

    #[test]
    fn seeds_are_a_range_or_a_list_and_a_bad_one_is_named() {
        assert_eq!(parse_seeds("1-4").unwrap().0, [1, 2, 3, 4]);
        assert_eq!(parse_seeds("7").unwrap().0, [7]);
        assert_eq!(parse_seeds("1, 4,7").unwrap().0, [1, 4, 7]);
        assert!(parse_seeds("4-1").unwrap_err().contains("\"4-1\""));
        assert!(parse_seeds("1,x").unwrap_err().contains("seed \"x\""));
    }
}
