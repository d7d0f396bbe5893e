//! Measurement of the IBVS basin: the largest distance from the target from which IBVS alone
//! converges. Starts are placed on rays in `directions` evenly spaced directions at radii
//! `step, 2 step, ...`; along each ray the radius grows until a run fails. The basin is the
//! smallest such radius over all directions, so every start inside it that was tried converged.

use serde::Serialize;

use crate::config::{Method, Scenario};
use crate::core::kinematics::TendonMm;
use crate::sim::lockstep::{Lockstep, SimError};
use crate::sim::runs::{self as sim, RunSpec};

#[derive(Debug, Clone, Serialize)]
pub struct BasinDirection {
    pub angle_deg: f64,
    /// Largest radius on this ray whose run and all smaller ones converged.
    pub converged_radius_mm: f64,
    /// First failing radius, if one was found below the search limit.
    pub failed_radius_mm: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BasinReport {
    pub scenario: String,
    pub method: String,
    pub target_q_mm: [f64; 2],
    pub step_mm: f64,
    pub max_radius_mm: f64,
    pub tolerance_mm: f64,
    pub iterations: u32,
    /// The basin radius: min over directions of the converged radius.
    pub basin_radius_mm: f64,
    pub directions: Vec<BasinDirection>,
}

/// Measures the basin of `method` around the scenario's target (`progress` after each run).
pub fn measure(
    scenario: &Scenario,
    method: Method,
    directions: usize,
    step_mm: f64,
    max_radius_mm: f64,
    mut progress: impl FnMut(),
) -> Result<BasinReport, SimError> {
    let target = TendonMm::from(scenario.spec.target_q_mm);
    let tol = scenario.config.controller.metrics.completion_tolerance_mm;
    let mut out = Vec::with_capacity(directions);
    let mut lockstep = Lockstep::new(scenario, method)?;
    for d in 0..directions {
        let angle = std::f64::consts::TAU * d as f64 / directions as f64;
        let mut converged_radius_mm = 0.0;
        let mut failed_radius_mm = None;
        let mut k = 1;
        while k as f64 * step_mm <= max_radius_mm + 1e-9 {
            let r = k as f64 * step_mm;
            let spec = RunSpec {
                index: 0,
                kind: sim::RunKind::Fixed,
                start_q_mm: target + TendonMm::new(r * angle.cos(), r * angle.sin()),
                target_q_mm: target,
            };
            let result = sim::run(&mut lockstep, scenario, &spec, |_| {})?;
            progress();
            if result.metrics.final_q_error_mm < tol {
                converged_radius_mm = r;
            } else {
                failed_radius_mm = Some(r);
                break;
            }
            k += 1;
        }
        out.push(BasinDirection {
            angle_deg: angle.to_degrees(),
            converged_radius_mm,
            failed_radius_mm,
        });
    }
    Ok(BasinReport {
        scenario: scenario.spec.name.clone(),
        method: method.name().to_string(),
        target_q_mm: scenario.spec.target_q_mm,
        step_mm,
        max_radius_mm,
        tolerance_mm: tol,
        iterations: scenario.spec.iterations,
        basin_radius_mm: out
            .iter()
            .map(|d| d.converged_radius_mm)
            .fold(f64::INFINITY, f64::min),
        directions: out,
    })
}
