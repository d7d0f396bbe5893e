//! `hvs calibrate`: measures Algorithm 1's SAD threshold.

use std::path::{Path, PathBuf};

use anyhow::Result;

use super::{default_jobs, progress_bar};
use hvs::config::Scenario;
use hvs::io::report;

/// Measure the largest SAD at which IBVS alone still converges and propose Algorithm 1's
/// threshold (`[hybrid] sad_threshold` in controller.toml); procedure in src/sim/calibrate.rs.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, default_value = "rt-config/calibrate.toml")]
    pub config: PathBuf,
    /// Worker threads.
    #[arg(long, default_value_t = default_jobs())]
    pub jobs: usize,
    /// Write the report (every start) as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let Args { config, jobs, out } = args;
    let config = config.as_path();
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
