//! `hvs basin`: the IBVS basin around the target.

use std::path::PathBuf;

use anyhow::{bail, Result};

use super::progress_bar;
use hvs::config::{Method, Scenario};
use hvs::io::report;
use hvs::sim::basin;

const BASIN_SCENARIO: &str = "rt-config/scenarios/ibvs-basin.toml";

/// Measure the basin of IBVS alone (largest start distance that still converges).
#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, default_value = BASIN_SCENARIO)]
    pub scenario: PathBuf,
    /// Method whose basin is measured.
    #[arg(long, default_value = "ibvs")]
    pub method: Method,
    /// Number of start directions around the target.
    #[arg(long, default_value_t = 16)]
    pub directions: usize,
    /// Radius step in mm.
    #[arg(long, default_value_t = 0.25)]
    pub step_mm: f64,
    /// Largest radius tried in mm.
    #[arg(long, default_value_t = 6.0)]
    pub max_mm: f64,
    /// Write the report as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        scenario: scenario_path,
        method,
        directions,
        step_mm,
        max_mm,
        out,
    } = args;
    let scenario_path = scenario_path.as_path();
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
