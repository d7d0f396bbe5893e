//! `telemetry.csv` of a lockstep run through the one column table ([`crate::io::telemetry`]):
//! written bit-exact, and read back into the rows a figure needs.

use std::path::Path;

use super::plot::PlotRow;
use super::ReportError;
use crate::core::telemetry::DecisionRow;
use crate::io::telemetry::{self as columns, FaultNames};

/// The lockstep's `telemetry.csv` (header and one line per row).
pub fn telemetry_csv(rows: &[DecisionRow]) -> String {
    columns::csv(columns::LOCKSTEP, rows, FaultNames::default())
}

/// As [`telemetry_csv`], for a fault plan: a last column `faults` names the plan's faults
/// that hit each row's frame (`fault_names[k]` for bit k, joined by `+`).
pub fn telemetry_csv_with_faults(rows: &[DecisionRow], fault_names: &[&str]) -> String {
    columns::csv(columns::LOCKSTEP_WITH_FAULTS, rows, FaultNames(fault_names))
}

/// Reads the rows a figure needs from a lockstep run's `telemetry.csv` text.
pub fn parse_telemetry(path: &Path, text: &str) -> Result<Vec<PlotRow>, ReportError> {
    let required = ["iteration", "sad", "q1_mm", "q2_mm", "dq1_mm", "dq2_mm"];
    let rows = columns::parse(path, text, &required, FaultNames::default())?;
    Ok(rows.iter().map(PlotRow::from).collect())
}
