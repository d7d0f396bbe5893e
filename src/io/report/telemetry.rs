//! `telemetry.csv` of a lockstep run: one row per decision, floats in shortest round-trip form
//! (the same scenario and seed give a byte-identical file), and the parser that reads the
//! columns a figure needs back.

use std::path::Path;

use super::plot::PlotRow;
use super::{parse_err, ReportError};
use crate::core::hybrid::MethodId;
use crate::sim::lockstep::TelemetryRow;

pub const TELEMETRY_HEADER: &str = "iteration,t_s,frame_seq,q1_mm,q2_mm,q1_plant_mm,q2_plant_mm,\
dq1_mm,dq2_mm,sad,features_found,feature_error_px,light_intensity,occluded,preferred,applied,reason,\
detail";

/// One CSV line per row; floats in shortest round-trip form, so the file is bit-exact.
pub fn telemetry_csv(rows: &[TelemetryRow]) -> String {
    telemetry_csv_of(rows, None)
}

/// As [`telemetry_csv`], for a fault plan: a last column `faults` names the plan's faults
/// that hit each row's frame (`fault_names[k]` for bit k, joined by `+`).
pub fn telemetry_csv_with_faults(rows: &[TelemetryRow], fault_names: &[&str]) -> String {
    telemetry_csv_of(rows, Some(fault_names))
}

fn telemetry_csv_of(rows: &[TelemetryRow], fault_names: Option<&[&str]>) -> String {
    let mut out = String::with_capacity(rows.len() * 160 + 128);
    out.push_str(TELEMETRY_HEADER);
    if fault_names.is_some() {
        out.push_str(",faults");
    }
    out.push('\n');
    for r in rows {
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.iteration,
            r.t_s,
            r.frame_seq,
            r.q_mm[0],
            r.q_mm[1],
            r.q_plant_mm[0],
            r.q_plant_mm[1],
            r.dq_mm[0],
            r.dq_mm[1],
            r.sad,
            u8::from(r.features_found),
            r.feature_error_px,
            r.light_intensity,
            u8::from(r.occluded),
            r.preferred.name(),
            r.applied_name(),
            r.reason.name(),
            r.detail,
        ));
        if let Some(names) = fault_names {
            out.push(',');
            let hit = names
                .iter()
                .enumerate()
                .filter(|(k, _)| r.faults & (1 << k) != 0)
                .map(|(_, n)| *n);
            for (i, n) in hit.enumerate() {
                if i > 0 {
                    out.push('+');
                }
                out.push_str(n);
            }
        }
        out.push('\n');
    }
    out
}

/// Parses the columns a figure needs from `telemetry.csv` text; errors name line and column.
pub fn parse_telemetry(path: &Path, text: &str) -> Result<Vec<PlotRow>, ReportError> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .ok_or_else(|| parse_err(path, "empty file (no header)"))?
        .split(',')
        .collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| parse_err(path, format!("header lacks column `{name}`")))
    };
    let idx = [
        col("iteration")?,
        col("sad")?,
        col("q1_mm")?,
        col("q2_mm")?,
        col("dq1_mm")?,
        col("dq2_mm")?,
        col("applied")?,
    ];
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let fields: Vec<&str> = line.split(',').collect();
        let line_no = n + 2;
        let get = |k: usize| -> Result<&str, ReportError> {
            fields.get(idx[k]).copied().ok_or_else(|| {
                parse_err(
                    path,
                    format!(
                        "line {line_no}: {} fields, expected {}",
                        fields.len(),
                        header.len()
                    ),
                )
            })
        };
        let num = |k: usize| -> Result<f64, ReportError> {
            let v = get(k)?;
            v.parse::<f64>().map_err(|_| {
                parse_err(
                    path,
                    format!(
                        "line {line_no}: column `{}` = `{v}` is not a number",
                        header[idx[k]]
                    ),
                )
            })
        };
        let iteration = get(0)?.parse::<u32>().map_err(|_| {
            parse_err(
                path,
                format!(
                    "line {line_no}: column `iteration` = `{}` is not an integer",
                    fields[idx[0]]
                ),
            )
        })?;
        let applied = match get(6)? {
            "ibvs" => Some(MethodId::Ibvs),
            "dlbvs" => Some(MethodId::Dlbvs),
            "none" => None,
            other => {
                return Err(parse_err(
                    path,
                    format!(
                    "line {line_no}: column `applied` = `{other}` (expected ibvs, dlbvs or none)"
                ),
                ))
            }
        };
        rows.push(PlotRow {
            iteration,
            sad: num(1)?,
            q_mm: [num(2)?, num(3)?],
            dq_mm: [num(4)?, num(5)?],
            applied,
        });
    }
    Ok(rows)
}
