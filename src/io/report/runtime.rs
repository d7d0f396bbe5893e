//! The files of an `hvs run`: `telemetry.csv` (one row per decision of the control loop, beside
//! the plant's pose), `summary.json` (the run's figures, the control loop's timing) and
//! `plot.png`.

use std::path::Path;

use serde::Serialize;

use super::{percentile, plot_runs, write_json, Metrics, PlotRow, PlotRun, ReportError};
use crate::config::{Method, MetricsConfig};
use crate::core::hybrid::{MethodId, Reason};
use crate::core::kinematics::TendonMm;
use crate::core::metrics::{self, IterationSample};

/// One decision of the control loop as the recorder received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunRow {
    pub seq: u64,
    pub t_ns: u64,
    /// Frame of the applied estimate (0 when holding).
    pub frame_seq: u64,
    pub t_capture_ns: u64,
    /// The applied frame published and taken, its estimate done, the command written (ns; 0
    /// when holding): the latency stages (`stages`).
    pub t_published_ns: u64,
    pub t_received_ns: u64,
    pub t_estimate_done_ns: u64,
    pub t_command_ns: u64,
    /// Command -> actuator, where the actuator side reported taking the command.
    pub actuator_ns: Option<u64>,
    /// The control loop's overruns so far.
    pub overruns: u64,
    /// The setpoint the decision leads to, and the step applied (0 when holding).
    pub q_target_mm: [f64; 2],
    pub dq_mm: [f64; 2],
    pub sad: f64,
    pub features_found: bool,
    pub preferred: Option<MethodId>,
    pub applied: Option<MethodId>,
    pub reason: Option<Reason>,
    pub total_misses: u64,
    pub wake_latency_ns: u64,
    pub cycle_time_ns: u64,
    /// The plant's newest rest pose when the decision arrived.
    pub plant_q_mm: [f64; 2],
    /// The tendons as the servo bridge measured them (NaN without a servo bus), and whether it
    /// held the last command.
    pub q_measured_mm: [f64; 2],
    pub servo_holding: bool,
}

/// What `hvs run` recorded (`summary.json`).
#[derive(Debug, Clone, Serialize)]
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
    pub control_timing: Option<serde_json::Value>,
}

/// Everything a run's files are made of.
#[derive(Debug, Clone)]
pub struct RunFiles<'a> {
    pub method: Method,
    pub start_q_mm: [f64; 2],
    pub target_q_mm: [f64; 2],
    pub metrics: &'a MetricsConfig,
    pub rows: &'a [RunRow],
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
}

pub const RUN_TELEMETRY_HEADER: &str = "seq,t_s,frame_seq,capture_to_decision_ms,q1_mm,q2_mm,\
dq1_mm,dq2_mm,sad,features_found,preferred,applied,reason,total_misses,wake_latency_us,\
cycle_time_us,q1_plant_mm,q2_plant_mm,q1_measured_mm,q2_measured_mm,servo_holding,\
capture_us,hop_us,estimate_us,wait_us,decide_us,capture_to_command_us,command_to_actuator_us,\
overruns";

fn method_name(m: Option<MethodId>) -> &'static str {
    m.map_or("none", MethodId::name)
}

/// Capture -> decision latency of a row that applied an estimate (ms).
fn capture_to_decision_ms(r: &RunRow) -> Option<f64> {
    r.applied
        .map(|_| r.t_ns.saturating_sub(r.t_capture_ns) as f64 * 1e-6)
}

/// The run's telemetry as CSV.
pub fn run_telemetry_csv(rows: &[RunRow]) -> String {
    let mut csv = String::from(RUN_TELEMETRY_HEADER);
    csv.push('\n');
    let t_first = rows.first().map_or(0, |r| r.t_ns);
    for r in rows {
        csv.push_str(&run_telemetry_row(r, t_first));
    }
    csv
}

/// One line of `telemetry.csv` (times relative to `t_first_ns`, the run's first decision).
pub fn run_telemetry_row(r: &RunRow, t_first_ns: u64) -> String {
    let stages = super::stages::StageRow::of(r);
    let stage = |k: usize| stages.map_or(f64::NAN, |s| s.stages_us[k]);
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
        r.seq,
        r.t_ns.saturating_sub(t_first_ns) as f64 * 1e-9,
        r.frame_seq,
        capture_to_decision_ms(r).unwrap_or(f64::NAN),
        r.q_target_mm[0],
        r.q_target_mm[1],
        r.dq_mm[0],
        r.dq_mm[1],
        r.sad,
        u8::from(r.features_found),
        method_name(r.preferred),
        method_name(r.applied),
        r.reason.map_or("?", Reason::name),
        r.total_misses,
        r.wake_latency_ns as f64 * 1e-3,
        r.cycle_time_ns as f64 * 1e-3,
        r.plant_q_mm[0],
        r.plant_q_mm[1],
        r.q_measured_mm[0],
        r.q_measured_mm[1],
        u8::from(r.servo_holding),
        stage(0),
        stage(1),
        stage(2),
        stage(3),
        stage(4),
        stages.map_or(f64::NAN, |s| s.capture_to_command_us),
        stages
            .and_then(|s| s.command_to_actuator_us)
            .unwrap_or(f64::NAN),
        r.overruns,
    )
}

/// p50 and p99 of the capture -> decision latency per method.
fn latency_per_method(rows: &[RunRow]) -> Vec<(String, f64, f64)> {
    let mut out = Vec::new();
    for m in [MethodId::Ibvs, MethodId::Dlbvs] {
        let mut v: Vec<f64> = rows
            .iter()
            .filter(|r| r.applied == Some(m))
            .filter_map(capture_to_decision_ms)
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
pub fn control_restarts(rows: &[RunRow]) -> u64 {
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
            q_error_after_mm: (TendonMm::from(r.plant_q_mm) - target).amax(),
        })
        .collect();
    let m = f.metrics;
    let run_metrics = metrics::compute(&samples, m.sad_converged, m.completion_tolerance_mm);
    let final_err = (TendonMm::from(f.final_plant_q_mm) - target).amax();
    let mut metrics = Metrics::from(&run_metrics);
    // The pose the run ends in, not the one at its last decision (the servos settle after it).
    metrics.final_q_error_mm = final_err;
    metrics.task_completed = final_err < m.completion_tolerance_mm;
    let control_timing = std::fs::read_to_string(f.control_timing_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let decisions_by_control = control_timing
        .as_ref()
        .and_then(|t: &serde_json::Value| t["decisions"].as_u64());
    let record = RunRecord {
        decisions_by_control,
        telemetry_reconciled: decisions_by_control
            == Some((f.rows.len() - f.last_control_first_row.min(f.rows.len())) as u64)
            && f.telemetry_lost == 0,
        control_restarts: control_restarts(f.rows),
        process_faults: f.process_faults.clone(),
        process_fault_events: f.process_fault_events.clone(),
        first_decision_ns: f.rows.first().map(|r| r.t_ns),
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
                q_mm: r.plant_q_mm,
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
