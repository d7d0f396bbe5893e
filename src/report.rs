//! Run outputs: `telemetry.csv` (deterministic, one row per iteration), `timing.csv` (measured
//! compute time per iteration), `summary.json` (DESIGN.md "Metrics and reports") and a PNG
//! figure like the paper's (controller, SAD, q1, q2, dq1, dq2 vs iteration).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use serde::Serialize;

use crate::config::Scenario;
use crate::hybrid::{MethodId, Reason};
use crate::metrics::RunMetrics;
use crate::sim::{RunResult, TelemetryRow};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot draw plot: {message}")]
    Plot { path: PathBuf, message: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `summary.json` of one run.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub scenario: String,
    pub method: String,
    pub run: usize,
    pub seed: u64,
    pub start_q_mm: [f64; 2],
    pub target_q_mm: [f64; 2],
    pub final_q_mm: [f64; 2],
    /// Table 2 metrics (task_completed, iterations, convergence_iteration, final_sad, dq_std,
    /// tpl, final_q_error_mm, tolerance_iteration), flattened into the summary.
    #[serde(flatten)]
    pub metrics: RunMetrics,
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
}

impl Summary {
    pub fn new(scenario: &Scenario, result: &RunResult) -> Self {
        Self {
            scenario: scenario.spec.name.clone(),
            method: result.method.name().to_string(),
            run: result.spec.index,
            seed: scenario.spec.seed,
            start_q_mm: result.spec.start_q_mm.into(),
            target_q_mm: result.spec.target_q_mm.into(),
            final_q_mm: result.final_q_mm.into(),
            metrics: result.metrics.clone(),
            mean_iteration_time_s: result.mean_iteration_time_s(),
            mean_control_time_s: result.mean_control_time_s(),
            completion_tolerance_mm: scenario.config.controller.metrics.completion_tolerance_mm,
            ibvs_iterations: result.applied_count(Some(MethodId::Ibvs)),
            dlbvs_iterations: result.applied_count(Some(MethodId::Dlbvs)),
            hold_iterations: result.applied_count(None),
            stop_iterations: count_reason(result, Reason::Stop),
            fallback_iterations: count_reason(result, Reason::Fallback),
            switches: result.switches(),
        }
    }
}

fn count_reason(result: &RunResult, reason: Reason) -> usize {
    result.rows.iter().filter(|r| r.reason == reason).count()
}

pub const TELEMETRY_HEADER: &str = "iteration,t_s,frame_seq,q1_mm,q2_mm,q1_plant_mm,q2_plant_mm,\
dq1_mm,dq2_mm,sad,features_found,feature_error_px,light_intensity,occluded,preferred,applied,reason,\
detail";

/// One CSV line per row; floats in shortest round-trip form, so the file is bit-exact.
pub fn telemetry_csv(rows: &[TelemetryRow]) -> String {
    let mut out = String::with_capacity(rows.len() * 160 + 128);
    out.push_str(TELEMETRY_HEADER);
    out.push('\n');
    for r in rows {
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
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
    }
    out
}

/// Writes telemetry, timing, summary and the figure of one run into `dir`.
pub fn write_run(
    dir: &Path,
    scenario: &Scenario,
    result: &RunResult,
) -> Result<Summary, ReportError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let telemetry = dir.join("telemetry.csv");
    std::fs::write(&telemetry, telemetry_csv(&result.rows)).map_err(io_err(&telemetry))?;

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
    std::fs::write(&timing, t).map_err(io_err(&timing))?;

    let summary = Summary::new(scenario, result);
    write_json(&dir.join("summary.json"), &summary)?;
    plot_run(&dir.join("plot.png"), &scenario.spec.name, result)?;
    Ok(summary)
}

pub fn write_json(path: &Path, value: &impl Serialize) -> Result<(), ReportError> {
    let mut f = std::fs::File::create(path).map_err(io_err(path))?;
    serde_json::to_writer_pretty(&mut f, value)
        .map_err(|e| io_err(path)(std::io::Error::other(e)))?;
    writeln!(f).map_err(io_err(path))
}

/// Candidate system fonts for plot text (Debian: `fonts-dejavu-core`).
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers a system font with plotters once; the error names the paths tried.
fn ensure_font() -> Result<(), String> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        for path in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                    .map_err(|_| format!("{path}: not a usable TrueType font"));
            }
        }
        Err(format!(
            "no font found (tried {}); install Debian's fonts-dejavu-core",
            FONT_PATHS.join(", ")
        ))
    })
    .clone()
}

struct Series<'a> {
    label: &'a str,
    points: Vec<(f64, f64)>,
    color: RGBColor,
}

fn y_range(series: &[Series<'_>], extra: &[f64]) -> (f64, f64) {
    let values = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .chain(extra.iter().copied())
        .filter(|v| v.is_finite());
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    x_max: f64,
    series: &[Series<'_>],
    hline: Option<(f64, &str)>,
    fixed_y: Option<(f64, f64)>,
) -> Result<(), String> {
    let extra: Vec<f64> = hline.iter().map(|h| h.0).collect();
    let (y0, y1) = fixed_y.unwrap_or_else(|| y_range(series, &extra));
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..x_max, y0..y1)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("iteration")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| e.to_string())?;
    for s in series {
        let color = s.color;
        chart
            .draw_series(LineSeries::new(
                s.points.iter().copied(),
                color.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?
            .label(s.label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color.stroke_width(2)));
    }
    if let Some((y, label)) = hline {
        chart
            .draw_series(LineSeries::new(
                [(0.0, y), (x_max, y)],
                BLACK.stroke_width(1),
            ))
            .map_err(|e| e.to_string())?
            .label(label)
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(|e| e.to_string())
}

/// Numeric code of the applied estimator for the controller panel.
fn applied_level(a: Option<MethodId>) -> f64 {
    match a {
        None => 0.0,
        Some(MethodId::Ibvs) => 1.0,
        Some(MethodId::Dlbvs) => 2.0,
    }
}

/// The paper's figure layout: controller, SAD, q1, q2, dq1, dq2 vs iteration.
pub fn plot_run(path: &Path, title: &str, result: &RunResult) -> Result<(), ReportError> {
    let plot_err = |message: String| ReportError::Plot {
        path: path.to_path_buf(),
        message,
    };
    ensure_font().map_err(plot_err)?;
    let rows = &result.rows;
    let it = |r: &TelemetryRow| f64::from(r.iteration);
    let x_max = rows.len().max(1) as f64;
    let line = |label, f: &dyn Fn(&TelemetryRow) -> f64, color| Series {
        label,
        points: rows.iter().map(|r| (it(r), f(r))).collect(),
        color,
    };
    let root = BitMapBackend::new(path, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(e.to_string()))?;
    let root = root
        .titled(title, ("sans-serif", 22))
        .map_err(|e| plot_err(e.to_string()))?;
    let panels = root.split_evenly((3, 2));
    let target = result.spec.target_q_mm;
    let draw = || -> Result<(), String> {
        draw_panel(
            &panels[0],
            "controller (0 hold, 1 IBVS, 2 DLBVS)",
            x_max,
            &[line("applied", &|r| applied_level(r.applied), BLUE)],
            None,
            Some((-0.2, 2.2)),
        )?;
        draw_panel(
            &panels[1],
            "SAD",
            x_max,
            &[line("SAD", &|r| r.sad, RED)],
            Some((0.06, "0.06")),
            None,
        )?;
        draw_panel(
            &panels[2],
            "q1 (mm)",
            x_max,
            &[line("q1", &|r| r.q_mm[0], BLUE)],
            Some((target.x, "q1*")),
            None,
        )?;
        draw_panel(
            &panels[3],
            "q2 (mm)",
            x_max,
            &[line("q2", &|r| r.q_mm[1], BLUE)],
            Some((target.y, "q2*")),
            None,
        )?;
        draw_panel(
            &panels[4],
            "dq1 (mm)",
            x_max,
            &[line("dq1", &|r| r.dq_mm[0], GREEN)],
            None,
            None,
        )?;
        draw_panel(
            &panels[5],
            "dq2 (mm)",
            x_max,
            &[line("dq2", &|r| r.dq_mm[1], GREEN)],
            None,
            None,
        )
    };
    draw().map_err(plot_err)?;
    root.present().map_err(|e| plot_err(e.to_string()))
}
