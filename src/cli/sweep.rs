//! `hvs sweep`: seeded random starts and start/target pairs, every method, completion rates.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use super::{default_jobs, progress_bar, selected_methods};
use hvs::config::{Method, Scenario};
use hvs::io::report;
use hvs::sim::runs as sim;

/// Seeded random starts and start/target pairs run with every method of the scenario;
/// completion rate per method (sweep.md, sweep.json; no per-run files).
#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, default_value = "rt-config/scenarios/sweep.toml")]
    pub scenario: PathBuf,
    /// Override the number of random starts (random_starts.count).
    #[arg(long)]
    pub starts: Option<u32>,
    /// Override the number of random start/target pairs (random_pairs.count).
    #[arg(long)]
    pub pairs: Option<u32>,
    /// Run only these methods (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<Method>>,
    #[arg(long, default_value_t = default_jobs())]
    pub jobs: usize,
    /// Output folder (default: runs/<scenario name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        scenario: scenario_path,
        starts,
        pairs,
        methods: only,
        jobs,
        out,
    } = args;
    let scenario_path = scenario_path.as_path();
    let mut scenario = Scenario::load(scenario_path)?;
    hvs::sim::sweep::resize(&mut scenario, starts, pairs)?;
    let methods = selected_methods(&scenario, only)?;
    let specs = sim::run_specs(&scenario);
    if specs.is_empty() {
        bail!("{}: the sweep has no runs", scenario_path.display());
    }
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&scenario.spec.name));
    let total = u64::from(scenario.spec.iterations) * (specs.len() * methods.len()) as u64;
    let bar = progress_bar(total, &scenario.spec.name);
    let summaries: Vec<report::Summary> =
        hvs::sim::sweep::sweep(&scenario, &methods, jobs, &|| bar.inc(1))?
            .iter()
            .map(|result| report::Summary::new(&scenario, result))
            .collect();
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
