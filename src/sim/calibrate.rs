//! `hvs calibrate`: the SAD threshold of Algorithm 1, "selected based on the maximum SAD value at
//! which IBVS can function" (paper Sec. 2.3), measured.
//!
//! Procedure: IBVS alone is started on `directions` rays around the target at radii `step_mm,
//! 2 step_mm, ... max_radius_mm`. Each start records the SAD of its first frame and whether IBVS
//! converged (|q - q*|_inf below the completion tolerance at the end). Starts whose first frame
//! shows no features are left out: Algorithm 1 never hands those to IBVS. The smallest start
//! SAD of any failed run bounds the threshold from above; the proposal is `margin` times the
//! largest start SAD of a converged run below that bound, so every sampled start with a smaller
//! SAD converged.

use serde::Serialize;

use crate::config::{CalibrationConfig, Method, Scenario};
use crate::core::kinematics::TendonMm;
use crate::sim::lockstep::SimError;
use crate::sim::runs::{self as sim, RunSpec};

/// One calibration start.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationStart {
    pub angle_deg: f64,
    pub radius_mm: f64,
    pub start_sad: f64,
    pub start_features_found: bool,
    pub converged: bool,
    pub final_q_error_mm: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationReport {
    pub scenario: String,
    pub target_q_mm: [f64; 2],
    pub tolerance_mm: f64,
    pub iterations: u32,
    pub margin: f64,
    /// Smallest start SAD of a failed IBVS run (None: no failure within the search radius).
    pub smallest_failing_sad: Option<f64>,
    /// Largest start SAD of a converged run below `smallest_failing_sad`.
    pub largest_converged_sad: f64,
    /// `margin * largest_converged_sad`: the proposed `[hybrid] sad_threshold`.
    pub proposed_threshold: f64,
    pub starts: Vec<CalibrationStart>,
}

/// The proposal from measured starts (pure; see the module documentation).
pub fn propose(starts: &[CalibrationStart], margin: f64) -> (Option<f64>, f64, f64) {
    let usable = starts.iter().filter(|s| s.start_features_found);
    let smallest_failing = usable
        .clone()
        .filter(|s| !s.converged)
        .map(|s| s.start_sad)
        .reduce(f64::min);
    let largest_converged = usable
        .filter(|s| s.converged && smallest_failing.is_none_or(|f| s.start_sad < f))
        .map(|s| s.start_sad)
        .fold(0.0, f64::max);
    (
        smallest_failing,
        largest_converged,
        margin * largest_converged,
    )
}

/// Runs the procedure on `workers` threads (`progress` after every iteration of any run).
pub fn calibrate(
    scenario: &Scenario,
    cfg: &CalibrationConfig,
    workers: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<CalibrationReport, SimError> {
    let target = TendonMm::from(scenario.spec.target_q_mm);
    let radii = (cfg.max_radius_mm / cfg.step_mm + 1e-9).floor() as usize;
    let mut specs = Vec::new();
    let mut geometry = Vec::new();
    for d in 0..cfg.directions {
        let angle = std::f64::consts::TAU * f64::from(d) / f64::from(cfg.directions);
        for k in 1..=radii {
            let r = k as f64 * cfg.step_mm;
            specs.push(RunSpec {
                index: specs.len(),
                kind: sim::RunKind::Fixed,
                start_q_mm: target + TendonMm::new(r * angle.cos(), r * angle.sin()),
                target_q_mm: target,
            });
            geometry.push((angle.to_degrees(), r));
        }
    }
    let results = sim::run_many(scenario, Method::Ibvs, &specs, workers, progress)?;
    let tol = scenario.config.controller.metrics.completion_tolerance_mm;
    let starts: Vec<CalibrationStart> = results
        .iter()
        .zip(&geometry)
        .map(|(r, &(angle_deg, radius_mm))| CalibrationStart {
            angle_deg,
            radius_mm,
            start_sad: r.rows.first().map_or(f64::NAN, |row| row.sad),
            start_features_found: r.rows.first().is_some_and(|row| row.features_found),
            converged: r.metrics.final_q_error_mm < tol,
            final_q_error_mm: r.metrics.final_q_error_mm,
        })
        .collect();
    let (smallest_failing_sad, largest_converged_sad, proposed_threshold) =
        propose(&starts, cfg.margin);
    Ok(CalibrationReport {
        scenario: scenario.spec.name.clone(),
        target_q_mm: scenario.spec.target_q_mm,
        tolerance_mm: tol,
        iterations: scenario.spec.iterations,
        margin: cfg.margin,
        smallest_failing_sad,
        largest_converged_sad,
        proposed_threshold,
        starts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start(sad: f64, found: bool, converged: bool) -> CalibrationStart {
        CalibrationStart {
            angle_deg: 0.0,
            radius_mm: 1.0,
            start_sad: sad,
            start_features_found: found,
            converged,
            final_q_error_mm: 0.0,
        }
    }

    #[test]
    fn proposal_stays_below_the_smallest_failing_sad() {
        let starts = [
            start(0.05, true, true),
            start(0.10, true, true),
            start(0.14, true, false),
            start(0.16, true, true), // converged, but above a failure: not trusted
            start(0.12, false, false), // no features: IBVS is never chosen there
            start(0.13, true, true),
        ];
        let (fail, ok, proposal) = propose(&starts, 0.9);
        assert_eq!(fail, Some(0.14));
        assert_eq!(ok, 0.13);
        assert!((proposal - 0.117).abs() < 1e-12);
        let (fail, ok, _) = propose(&starts[..2], 1.0);
        assert_eq!((fail, ok), (None, 0.10));
    }
}
