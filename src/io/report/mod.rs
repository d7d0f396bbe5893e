//! Run outputs: `telemetry.csv` (deterministic, one row per iteration), `timing.csv` (measured
//! compute time per iteration), `summary.json` (DESIGN.md "Metrics and reports") and a PNG
//! figure like the paper's (controller, SAD, q1, q2, dq1, dq2 vs iteration).

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::Scenario;
use crate::core::hybrid::{MethodId, Reason};
use crate::core::metrics::RunMetrics;
use crate::sim::runs::{RunKind, RunResult};

mod plot;
pub mod runtime;
pub mod soak;
pub mod stages;
mod table;
mod telemetry;

pub use self::plot::{plot_run, plot_runs, PlotRow, PlotRun};
pub use self::table::{
    find_runs, percentile, read_run, sweep_markdown, sweep_rows, table2_markdown, PaperRow,
    PaperTable, SavedRun, SweepRow,
};
pub use self::telemetry::{parse_telemetry, telemetry_csv};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: cannot read or write")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot write JSON")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: cannot draw the plot")]
    Plot {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync + 'static>,
    },
    #[error(
        "{path}: no font for the plot text (tried {tried}); install Debian's fonts-dejavu-core"
    )]
    NoFont { path: PathBuf, tried: String },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error(transparent)]
    Telemetry(#[from] crate::io::telemetry::TelemetryError),
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `summary.json` of one run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    pub scenario: String,
    pub method: String,
    pub run: usize,
    pub kind: RunKind,
    pub seed: u64,
    pub start_q_mm: [f64; 2],
    pub target_q_mm: [f64; 2],
    pub final_q_mm: [f64; 2],
    /// Table 2 metrics (task_completed, iterations, convergence_iteration, final_sad, dq_std,
    /// tpl, final_q_error_mm, tolerance_iteration), flattened into the summary.
    #[serde(flatten)]
    pub metrics: Metrics,
    /// Measured wall-clock time per iteration: simulated camera (render) + controller.
    pub mean_iteration_time_s: f64,
    /// Measured wall-clock time of the controller alone (SAD, features, estimators, arbiter).
    pub mean_control_time_s: f64,
    pub completion_tolerance_mm: f64,
    /// Iterations that applied IBVS, DLBVS, or nothing (hold or safe stop).
    pub ibvs_iterations: usize,
    pub dlbvs_iterations: usize,
    pub hold_iterations: usize,
    pub stop_iterations: usize,
    pub fallback_iterations: usize,
    /// Changes of the applied method.
    pub switches: usize,
    /// Estimates that reached the control task after their frame's deadline (never applied).
    #[serde(default)]
    pub late_estimates: u64,
}

impl Summary {
    pub fn new(scenario: &Scenario, result: &RunResult) -> Self {
        Self {
            scenario: scenario.spec.name.clone(),
            method: result.method.name().to_string(),
            run: result.spec.index,
            kind: result.spec.kind,
            seed: scenario.spec.seed,
            start_q_mm: result.spec.start_q_mm.into(),
            target_q_mm: result.spec.target_q_mm.into(),
            final_q_mm: result.final_q_mm.into(),
            metrics: Metrics::from(&result.metrics),
            mean_iteration_time_s: result.mean_iteration_time_s(),
            mean_control_time_s: result.mean_control_time_s(),
            completion_tolerance_mm: scenario.config.controller.metrics.completion_tolerance_mm,
            ibvs_iterations: result.applied_count(Some(MethodId::Ibvs)),
            dlbvs_iterations: result.applied_count(Some(MethodId::Dlbvs)),
            hold_iterations: result.applied_count(None),
            stop_iterations: count_reason(result, Reason::Stop),
            fallback_iterations: count_reason(result, Reason::Fallback),
            switches: result.switches(),
            late_estimates: result.late_estimates,
        }
    }
}

fn count_reason(result: &RunResult, reason: Reason) -> usize {
    result.rows.iter().filter(|r| r.reason == reason).count()
}

/// Writes telemetry, timing, summary and the figure of one run into `dir`.
pub fn write_run(
    dir: &Path,
    scenario: &Scenario,
    result: &RunResult,
) -> Result<Summary, ReportError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let telemetry = dir.join("telemetry.csv");
    let faults = &scenario.spec.frame_faults;
    let csv = if faults.is_empty() {
        telemetry_csv(&result.rows)
    } else {
        let names: Vec<&str> = faults.iter().map(|f| f.kind.name()).collect();
        telemetry::telemetry_csv_with_faults(&result.rows, &names)
    };
    write_atomic(&telemetry, csv.as_bytes())?;

    let timing = dir.join("timing.csv");
    let mut t = String::from("iteration,capture_time_s,control_time_s\n");
    for ((row, capture), control) in result
        .rows
        .iter()
        .zip(&result.capture_time_s)
        .zip(&result.control_time_s)
    {
        t.push_str(&format!("{},{capture:.9},{control:.9}\n", row.iteration));
    }
    write_atomic(&timing, t.as_bytes())?;

    let summary = Summary::new(scenario, result);
    write_json(&dir.join("summary.json"), &summary)?;
    plot_run(&dir.join("plot.png"), &scenario.spec.name, result)?;
    Ok(summary)
}

/// The temporary name `path` is written under before it is renamed into place (same folder,
/// same extension: the plot's encoder picks the format from it).
pub fn temporary_name(path: &Path) -> std::path::PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.partial.{}", std::process::id()))
        .with_extension(path.extension().unwrap_or_default())
}

/// Writes `path` whole or not at all: a reader (or a run killed in the middle) never sees a
/// half-written file; the bytes go to a temporary name, are synced, then renamed over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ReportError> {
    write_renamed(path, bytes, true)
}

/// [`write_atomic`] without the sync: for a file rewritten often while its process runs (a
/// fault log written through), which must survive the process's death (the kernel holds the
/// bytes once written), not a power cut.
pub fn write_replacing(path: &Path, bytes: &[u8]) -> Result<(), ReportError> {
    write_renamed(path, bytes, false)
}

fn write_renamed(path: &Path, bytes: &[u8], sync: bool) -> Result<(), ReportError> {
    let tmp = temporary_name(path);
    let mut f = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(bytes).map_err(io_err(&tmp))?;
    if sync {
        f.sync_all().map_err(io_err(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

pub fn write_json(path: &Path, value: &impl Serialize) -> Result<(), ReportError> {
    let mut text = serde_json::to_vec_pretty(value).map_err(|source| ReportError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    text.push(b'\n');
    write_atomic(path, &text)
}

pub(crate) fn parse_err(path: &Path, message: impl Into<String>) -> ReportError {
    ReportError::Parse {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Table 2 metrics of one run as written into `summary.json` (the core's [`RunMetrics`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub iterations: usize,
    pub convergence_iteration: Option<usize>,
    #[serde(deserialize_with = "crate::io::json::nan")]
    pub final_sad: f64,
    #[serde(deserialize_with = "crate::io::json::nan_pair")]
    pub dq_std: [f64; 2],
    #[serde(deserialize_with = "crate::io::json::nan_pair")]
    pub tpl: [f64; 2],
    #[serde(deserialize_with = "crate::io::json::nan")]
    pub final_q_error_mm: f64,
    pub tolerance_iteration: Option<usize>,
    pub task_completed: bool,
}

impl From<&RunMetrics> for Metrics {
    fn from(m: &RunMetrics) -> Self {
        Self {
            iterations: m.iterations,
            convergence_iteration: m.convergence_iteration,
            final_sad: m.final_sad,
            dq_std: m.dq_std,
            tpl: m.tpl,
            final_q_error_mm: m.final_q_error_mm,
            tolerance_iteration: m.tolerance_iteration,
            task_completed: m.task_completed,
        }
    }
}
