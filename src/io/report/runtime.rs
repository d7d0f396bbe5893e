//! The files of an `hvs run`: `telemetry.csv` (one row per decision of the control loop, beside
//! the plant's pose), `summary.json` (the run's figures, the control loop's timing) and
//! `plot.png`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{percentile, plot_runs, write_json, Metrics, PlotRow, PlotRun, ReportError};
use crate::config::{Method, MetricsConfig};
use crate::core::histogram::LatencySummary;
use crate::core::hybrid::MethodId;
use crate::core::kinematics::TendonMm;
use crate::core::metrics::{self, IterationSample};
use crate::core::telemetry::DecisionRow;
use crate::io::telemetry::{self as columns, FaultNames};

/// A cycle woken later than one period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LateCycle {
    /// Its index among the cycles run.
    pub cycle: u64,
    /// When it was scheduled (CLOCK_MONOTONIC, ns) and how late it woke.
    pub target_ns: u64,
    pub latency_ns: u64,
}

/// Timing of a control-loop run (`control-timing.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopTiming {
    pub cycles: u64,
    /// Decisions taken (one telemetry row each): what the recorder reconciles its rows with.
    pub decisions: u64,
    pub period_ns: u64,
    /// Cycles woken later than one period (missed periods were skipped).
    pub overruns: u64,
    /// The first of them (as many as the loop keeps).
    pub late_cycles_at: Vec<LateCycle>,
    pub wake_latency_us: LatencySummary,
    pub cycle_time_us: LatencySummary,
    pub rt_status: String,
    pub sched_fifo_priority: Option<i32>,
    pub bad_estimates: u64,
    /// Estimates that arrived after their frame's deadline (never applied), and those stamped
    /// with a capture time in the future (dropped).
    pub late_estimates: u64,
    pub future_estimates: u64,
    /// Decisions the actuator guard turned into a safe stop (tracking error or stale readback).
    pub guard_stops: u64,
    /// Telemetry samples the ring to the publisher thread could not take.
    pub telemetry_dropped: u64,
}

/// What `hvs run` recorded (`summary.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunRecord {
    pub method: String,
    pub duration_s: f64,
    pub decisions: u64,
    /// Telemetry samples missing from the sequence (0: nothing lost).
    pub telemetry_lost: u64,
    /// The decisions the control process counted (`control-timing.json`), and whether the
    /// recorded rows are exactly those: as many, none missing from the sequence.
    pub decisions_by_control: Option<u64>,
    pub telemetry_reconciled: bool,
    pub estimator_restarts: u64,
    /// Estimators killed as hung (no output for `[supervisor] hang_after_ms`), then restarted.
    pub estimator_hangs: u64,
    /// Control processes after the first (a fault plan's crash): the telemetry numbers start
    /// again with each, and the last one's rows reconcile with its count.
    pub control_restarts: u64,
    /// A fault plan's process faults the supervisor carried out, by `kind process`, and when
    /// each started and ended (s after the first decision, as telemetry.csv's `t_s`).
    pub process_faults: std::collections::BTreeMap<String, u64>,
    pub process_fault_events: Vec<(f64, f64, String)>,
    /// The first decision's time (CLOCK_MONOTONIC ns): telemetry.csv's `t_s` = 0.
    pub first_decision_ns: Option<u64>,
    /// Why the run ended early (null: it ran its duration or was stopped by a signal).
    pub failure: Option<String>,
    pub start_q_mm: [f64; 2],
    pub target_q_mm: [f64; 2],
    #[serde(deserialize_with = "crate::io::json::nan_pair")]
    pub final_plant_q_mm: [f64; 2],
    pub completion_tolerance_mm: f64,
    /// Capture -> decision latency of applied estimates per method (ms): p50, p99.
    pub capture_to_command_ms: Vec<(String, f64, f64)>,
    /// The same latency by stage, per method: p50 / p99 / max (us) of capture, hop, estimate,
    /// wait, decide, their total capture_to_command, and command_to_actuator.
    pub latency_stages_us: super::stages::StageTable,
    /// Table 2 metrics, defined as in `hvs sim`: `final_q_error_mm` is |q - q*|inf of the pose
    /// the run ends in (here the plant's final rest pose), `task_completed` whether it is
    /// within the completion tolerance. One value per name: nothing else in the record is
    /// called the same.
    #[serde(flatten)]
    pub metrics: Metrics,
    /// `control-timing.json` of the (last) control process.
    pub control_timing: Option<LoopTiming>,
    /// A V4L2 camera's frames its driver dropped (gaps in its numbering) and flagged as bad;
    /// the control task saw each as a frame that did not come.
    #[serde(default)]
    pub camera_dropped_frames: u64,
    #[serde(default)]
    pub camera_bad_frames: u64,
    /// A V4L2 camera's format and the controls set at start, read back (`camera.json`).
    #[serde(default)]
    pub camera: Option<crate::io::v4l2::controls::CameraRecord>,
}

/// Everything a run's files are made of.
#[derive(Debug, Clone)]
pub struct RunFiles<'a> {
    pub method: Method,
    pub start_q_mm: [f64; 2],
    pub target_q_mm: [f64; 2],
    pub metrics: &'a MetricsConfig,
    pub rows: &'a [DecisionRow],
    /// The first decision's time (CLOCK_MONOTONIC ns): the rows' `t_s` = 0.
    pub first_decision_ns: Option<u64>,
    pub final_plant_q_mm: [f64; 2],
    pub telemetry_lost: u64,
    pub estimator_restarts: u64,
    pub estimator_hangs: u64,
    /// Where the last control process's rows start (after its predecessors', if any).
    pub last_control_first_row: usize,
    pub process_faults: std::collections::BTreeMap<String, u64>,
    pub process_fault_events: Vec<(f64, f64, String)>,
    pub duration_s: f64,
    pub failure: Option<String>,
    /// `control-timing.json` written by the control process (read into the summary).
    pub control_timing_path: &'a Path,
    /// A V4L2 camera's frames its driver dropped and flagged as bad (capture's fault log).
    pub camera_frames: Option<(u64, u64)>,
    /// A V4L2 camera's format and controls (capture's `camera.json`).
    pub camera: Option<crate::io::v4l2::controls::CameraRecord>,
}

/// The run's telemetry as CSV: the runtime's columns of the one telemetry table.
pub fn run_telemetry_csv(rows: &[DecisionRow]) -> String {
    columns::csv(columns::RUNTIME, rows, FaultNames::default())
}

/// p50 and p99 of the capture -> decision latency per method.
fn latency_per_method(rows: &[DecisionRow]) -> Vec<(String, f64, f64)> {
    let mut out = Vec::new();
    for m in [MethodId::Ibvs, MethodId::Dlbvs] {
        let mut v: Vec<f64> = rows
            .iter()
            .filter(|r| r.applied == Some(m))
            .map(|r| r.capture_to_decision_ms)
            .filter(|ms| ms.is_finite())
            .collect();
        if !v.is_empty() {
            v.sort_by(f64::total_cmp);
            out.push((
                m.name().to_string(),
                percentile(&v, 50.0),
                percentile(&v, 99.0),
            ));
        }
    }
    out
}

/// Control processes after the first: each starts its telemetry numbers at 1 again.
pub fn control_restarts(rows: &[DecisionRow]) -> u64 {
    rows.windows(2).filter(|w| w[1].seq <= w[0].seq).count() as u64
}

/// Writes telemetry.csv, summary.json and plot.png into `out`; returns the summary.
pub fn write_run(f: &RunFiles<'_>, out: &Path) -> Result<RunRecord, ReportError> {
    let target = TendonMm::from(f.target_q_mm);
    let csv_path = out.join("telemetry.csv");
    super::write_atomic(&csv_path, run_telemetry_csv(f.rows).as_bytes())?;
    let samples: Vec<IterationSample> = f
        .rows
        .iter()
        .map(|r| IterationSample {
            sad: r.sad,
            dq_mm: r.dq_mm,
            q_error_after_mm: (TendonMm::from(r.q_plant_mm) - target).amax(),
        })
        .collect();
    let m = f.metrics;
    let run_metrics = metrics::compute(&samples, m.sad_converged, m.completion_tolerance_mm);
    let final_err = (TendonMm::from(f.final_plant_q_mm) - target).amax();
    let mut metrics = Metrics::from(&run_metrics);
    // The pose the run ends in, not the one at its last decision (the servos settle after it).
    metrics.final_q_error_mm = final_err;
    metrics.task_completed = final_err < m.completion_tolerance_mm;
    let control_timing: Option<LoopTiming> = std::fs::read_to_string(f.control_timing_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let decisions_by_control = control_timing.as_ref().map(|t| t.decisions);
    let record = RunRecord {
        decisions_by_control,
        telemetry_reconciled: decisions_by_control
            == Some((f.rows.len() - f.last_control_first_row.min(f.rows.len())) as u64)
            && f.telemetry_lost == 0,
        control_restarts: control_restarts(f.rows),
        process_faults: f.process_faults.clone(),
        process_fault_events: f.process_fault_events.clone(),
        first_decision_ns: f.first_decision_ns,
        method: f.method.name().to_string(),
        duration_s: f.duration_s,
        decisions: f.rows.len() as u64,
        telemetry_lost: f.telemetry_lost,
        estimator_restarts: f.estimator_restarts,
        estimator_hangs: f.estimator_hangs,
        failure: f.failure.clone(),
        start_q_mm: f.start_q_mm,
        target_q_mm: f.target_q_mm,
        final_plant_q_mm: f.final_plant_q_mm,
        completion_tolerance_mm: m.completion_tolerance_mm,
        capture_to_command_ms: latency_per_method(f.rows),
        latency_stages_us: super::stages::stage_table(f.rows),
        metrics,
        control_timing,
        camera_dropped_frames: f.camera_frames.map_or(0, |c| c.0),
        camera_bad_frames: f.camera_frames.map_or(0, |c| c.1),
        camera: f.camera.clone(),
    };
    write_json(&out.join("summary.json"), &record)?;
    let run = PlotRun {
        label: format!("{} (runtime)", f.method.name().to_uppercase()),
        target_q_mm: f.target_q_mm,
        rows: f
            .rows
            .iter()
            .map(|r| PlotRow {
                iteration: r.seq as u32,
                sad: r.sad,
                q_mm: r.q_plant_mm,
                dq_mm: r.dq_mm,
                applied: r.applied,
            })
            .collect(),
    };
    plot_runs(&out.join("plot.png"), "hvs run", &[run])?;
    if !record.latency_stages_us.is_empty() {
        super::stages::plot_stages(&out.join("stages.png"), &record.latency_stages_us)?;
    }
    Ok(record)
}
