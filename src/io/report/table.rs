//! Reading saved runs back, and the tables made of them: the paper's Table 2 and the sweep's
//! completion table.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::plot::PlotRow;
use super::{io_err, parse_err, parse_telemetry, ReportError, Summary};
use crate::sim::runs::RunKind;

/// A run read back from its folder.
#[derive(Debug, Clone)]
pub struct SavedRun {
    pub dir: PathBuf,
    pub summary: Summary,
    pub rows: Vec<PlotRow>,
}

/// Every run folder (one holding `summary.json` and `telemetry.csv`) at or below `root`, sorted.
pub fn find_runs(root: &Path) -> Result<Vec<PathBuf>, ReportError> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        if dir.join("summary.json").is_file() {
            out.push(dir.clone());
        }
        let entries = std::fs::read_dir(&dir).map_err(io_err(&dir))?;
        for e in entries {
            let e = e.map_err(io_err(&dir))?;
            if e.file_type().map_err(io_err(&dir))?.is_dir() {
                stack.push(e.path());
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Reads one run folder back.
pub fn read_run(dir: &Path) -> Result<SavedRun, ReportError> {
    let summary_path = dir.join("summary.json");
    let text = std::fs::read_to_string(&summary_path).map_err(io_err(&summary_path))?;
    let summary: Summary = serde_json::from_str(&text)
        .map_err(|e| parse_err(&summary_path, format!("not a run summary: {e}")))?;
    let telemetry = dir.join("telemetry.csv");
    let text = std::fs::read_to_string(&telemetry).map_err(io_err(&telemetry))?;
    Ok(SavedRun {
        dir: dir.to_path_buf(),
        summary,
        rows: parse_telemetry(&telemetry, &text)?,
    })
}

/// One row of the paper's Table 2 (`rt-config/paper-table2.toml`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PaperRow {
    pub controller: String,
    pub task_completed: bool,
    pub iteration_time_s: f64,
    pub convergence_iteration: u32,
    pub final_sad: f64,
    pub dq_std: [f64; 2],
    pub tpl: [f64; 2],
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PaperTable {
    /// Where the figures come from.
    pub source: String,
    pub rows: Vec<PaperRow>,
}

fn yes_no(v: bool) -> &'static str {
    if v {
        "Yes"
    } else {
        "No"
    }
}

fn pair(v: [f64; 2], digits: usize) -> String {
    format!("[{:.digits$}, {:.digits$}]", v[0], v[1])
}

/// Table 2 as Markdown for any set of runs, the paper's rows after ours.
pub fn table2_markdown(runs: &[Summary], paper: Option<&PaperTable>) -> String {
    let mut md = String::from(
        "| scenario | controller | run | start q (mm) | task completion | iteration time (s) | \
controller time (s) | convergence (iterations) | final SAD | std dq (mm) | TPL dq (mm) | switches |\n\
|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for s in runs {
        md.push_str(&format!(
            "| {} | {} | {} | ({:.2}, {:.2}) | {} | {:.4} | {:.4} | {} | {:.4} | {} | {} | {} |\n",
            s.scenario,
            s.method.to_uppercase(),
            s.run,
            s.start_q_mm[0],
            s.start_q_mm[1],
            yes_no(s.metrics.task_completed),
            s.mean_iteration_time_s,
            s.mean_control_time_s,
            s.metrics
                .convergence_iteration
                .map_or_else(|| "never".to_string(), |v| v.to_string()),
            s.metrics.final_sad,
            pair(s.metrics.dq_std, 4),
            pair(s.metrics.tpl, 3),
            s.switches,
        ));
    }
    if let Some(p) = paper {
        for r in &p.rows {
            md.push_str(&format!(
                "| paper | {} | - | (10, -8) | {} | {:.4} | - | {} | {:.4} | {} | {} | - |\n",
                r.controller,
                yes_no(r.task_completed),
                r.iteration_time_s,
                r.convergence_iteration,
                r.final_sad,
                pair(r.dq_std, 4),
                pair(r.tpl, 3),
            ));
        }
        md.push_str(&format!("\nPaper rows: {}.\n", p.source));
    }
    md
}

/// Completion of many runs per method (`hvs sweep`).
#[derive(Debug, Clone, Serialize)]
pub struct SweepRow {
    pub method: String,
    pub kind: RunKind,
    pub runs: usize,
    pub completed: usize,
    pub completion_rate: f64,
    /// |q - q*|_inf at the end: median, 95th percentile, maximum.
    pub final_error_p50_mm: f64,
    pub final_error_p95_mm: f64,
    pub final_error_max_mm: f64,
    pub mean_convergence_iteration: Option<f64>,
}

/// p-th percentile (nearest rank) of sorted values.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Groups summaries by method and run kind.
pub fn sweep_rows(runs: &[Summary]) -> Vec<SweepRow> {
    let mut keys: Vec<(String, RunKind)> = Vec::new();
    for s in runs {
        if !keys.contains(&(s.method.clone(), s.kind)) {
            keys.push((s.method.clone(), s.kind));
        }
    }
    keys.into_iter()
        .map(|(method, kind)| {
            let group: Vec<&Summary> = runs
                .iter()
                .filter(|s| s.method == method && s.kind == kind)
                .collect();
            let mut err: Vec<f64> = group.iter().map(|s| s.metrics.final_q_error_mm).collect();
            err.sort_by(f64::total_cmp);
            let completed = group.iter().filter(|s| s.metrics.task_completed).count();
            let conv: Vec<f64> = group
                .iter()
                .filter_map(|s| s.metrics.convergence_iteration.map(|v| v as f64))
                .collect();
            SweepRow {
                runs: group.len(),
                completed,
                completion_rate: completed as f64 / group.len() as f64,
                final_error_p50_mm: percentile(&err, 50.0),
                final_error_p95_mm: percentile(&err, 95.0),
                final_error_max_mm: err.last().copied().unwrap_or(f64::NAN),
                mean_convergence_iteration: (!conv.is_empty())
                    .then(|| conv.iter().sum::<f64>() / conv.len() as f64),
                method,
                kind,
            }
        })
        .collect()
}

fn kind_name(kind: RunKind) -> &'static str {
    match kind {
        RunKind::Fixed => "fixed starts",
        RunKind::RandomStart => "random starts -> scenario target",
        RunKind::RandomPair => "random start/target pairs",
    }
}

/// The sweep table as Markdown.
pub fn sweep_markdown(rows: &[SweepRow], tolerance_mm: f64) -> String {
    let header = format!(
        "| controller | runs | completed (‖q − q*‖∞ < {tolerance_mm} mm at the end) | rate | final ‖q − q*‖∞ p50 / p95 / max (mm) | mean convergence iteration (converged runs) |\n|---|---|---|---|---|---|\n"
    );
    let mut kinds: Vec<RunKind> = Vec::new();
    for r in rows {
        if !kinds.contains(&r.kind) {
            kinds.push(r.kind);
        }
    }
    let mut out = String::new();
    for kind in kinds {
        out.push_str(&format!("**{}**\n\n", kind_name(kind)));
        out.push_str(&header);
        for r in rows.iter().filter(|r| r.kind == kind) {
            out.push_str(&format!(
                "| {} | {} | {} | {:.1} % | {:.4} / {:.4} / {:.4} | {} |\n",
                r.method.to_uppercase(),
                r.runs,
                r.completed,
                100.0 * r.completion_rate,
                r.final_error_p50_mm,
                r.final_error_p95_mm,
                r.final_error_max_mm,
                r.mean_convergence_iteration
                    .map_or_else(|| "never".to_string(), |v| format!("{v:.1}")),
            ));
        }
        out.push('\n');
    }
    out
}
