//! A fault plan through the lockstep simulator: each of its runs, written as `hvs sim` writes
//! them, and checked against the invariants from its telemetry rows.

use std::path::Path;

use anyhow::Result;

use super::Checked;
use crate::cli::run_dir;
use hvs::config::Scenario;
use hvs::core::invariants;
use hvs::io::report;
use hvs::sim::runs as sim;

/// The runs of one plan, their files and their verdicts.
pub fn check(plan: &Scenario, out: &Path) -> Result<Vec<Checked>> {
    let limits = plan.lockstep_limits();
    let faults: Vec<String> = plan
        .spec
        .frame_faults
        .iter()
        .map(|f| format!("{} p={}", f.kind.name(), f.probability))
        .collect();
    let runs = sim::run_specs(plan);
    let mut checked = Vec::new();
    for &method in &plan.spec.methods {
        for spec in &runs {
            let r = sim::run_one(plan, method, spec)?;
            let dir = run_dir(out, method, plan.spec.methods.len(), spec.index, runs.len());
            report::write_run(&dir, plan, &r)?;
            checked.push(Checked {
                plan: plan.spec.name.clone(),
                mode: "sim",
                method: method.name(),
                run: spec.index,
                faults: faults.join(", "),
                injected: r.faults_injected,
                misses: r.rows.iter().filter(|row| row.applied.is_none()).count(),
                late: r.late_estimates,
                future: r.future_estimates,
                detected: String::new(),
                final_error_mm: r.metrics.final_q_error_mm,
                last_fault_s: r
                    .rows
                    .iter()
                    .rev()
                    .find(|row| row.faults != 0)
                    .map(|row| row.t_s),
                settled_s: invariants::settled_at_s(
                    r.rows.iter().map(|row| (row.t_s, row.q_rest_mm)),
                    plan.spec.target_q_mm,
                    limits.completion_tolerance_mm,
                ),
                verdicts: invariants::check(&r.rows, r.final_q_mm.into(), limits),
            });
        }
    }
    Ok(checked)
}
