//! Run outputs: `telemetry.csv` (deterministic, one row per iteration), `timing.csv` (measured
//! compute time per iteration), `summary.json` (DESIGN.md "Metrics and reports") and a PNG
//! figure like the paper's (controller, SAD, q1, q2, dq1, dq2 vs iteration).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::Scenario;
use crate::core::hybrid::{MethodId, Reason};
use crate::core::metrics::RunMetrics;
use crate::sim::lockstep::{RunKind, RunResult, TelemetryRow};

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
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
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
            kind: result.spec.kind,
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

struct Series {
    label: String,
    points: Vec<(f64, f64)>,
    color: RGBColor,
}

fn y_range(series: &[Series], extra: &[f64]) -> (f64, f64) {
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
    series: &[Series],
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
            .label(s.label.as_str())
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

/// What a figure needs of one iteration (from a run in memory or from its telemetry.csv).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotRow {
    pub iteration: u32,
    pub sad: f64,
    pub q_mm: [f64; 2],
    pub dq_mm: [f64; 2],
    pub applied: Option<MethodId>,
}

impl From<&TelemetryRow> for PlotRow {
    fn from(r: &TelemetryRow) -> Self {
        Self {
            iteration: r.iteration,
            sad: r.sad,
            q_mm: r.q_mm,
            dq_mm: r.dq_mm,
            applied: r.applied,
        }
    }
}

/// One run in a figure.
#[derive(Debug, Clone)]
pub struct PlotRun {
    pub label: String,
    pub target_q_mm: [f64; 2],
    pub rows: Vec<PlotRow>,
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// The figure of one run.
pub fn plot_run(path: &Path, title: &str, result: &RunResult) -> Result<(), ReportError> {
    let run = PlotRun {
        label: result.method.name().to_string(),
        target_q_mm: result.spec.target_q_mm.into(),
        rows: result.rows.iter().map(PlotRow::from).collect(),
    };
    plot_runs(path, title, &[run])
}

/// The paper's figure layout for one or more runs overlaid: controller, SAD, q1, q2, dq1, dq2
/// vs iteration.
pub fn plot_runs(path: &Path, title: &str, runs: &[PlotRun]) -> Result<(), ReportError> {
    let plot_err = |message: String| ReportError::Plot {
        path: path.to_path_buf(),
        message,
    };
    ensure_font().map_err(plot_err)?;
    let x_max = runs.iter().map(|r| r.rows.len()).max().unwrap_or(0).max(1) as f64;
    let lines = |f: &dyn Fn(&PlotRow) -> f64| -> Vec<Series> {
        runs.iter()
            .enumerate()
            .map(|(k, run)| Series {
                label: run.label.clone(),
                points: run
                    .rows
                    .iter()
                    .map(|r| (f64::from(r.iteration), f(r)))
                    .collect(),
                color: PALETTE[k % PALETTE.len()],
            })
            .collect()
    };
    let root = BitMapBackend::new(path, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(e.to_string()))?;
    let root = root
        .titled(title, ("sans-serif", 22))
        .map_err(|e| plot_err(e.to_string()))?;
    let panels = root.split_evenly((3, 2));
    // The target line only when every run shares one target.
    let target = runs
        .first()
        .map(|r| r.target_q_mm)
        .filter(|t| runs.iter().all(|r| r.target_q_mm == *t));
    let draw = || -> Result<(), String> {
        draw_panel(
            &panels[0],
            "controller (0 hold, 1 IBVS, 2 DLBVS)",
            x_max,
            &lines(&|r| applied_level(r.applied)),
            None,
            Some((-0.2, 2.2)),
        )?;
        draw_panel(
            &panels[1],
            "SAD",
            x_max,
            &lines(&|r| r.sad),
            Some((0.06, "0.06")),
            None,
        )?;
        for k in 0..2 {
            draw_panel(
                &panels[2 + k],
                &format!("q{} (mm)", k + 1),
                x_max,
                &lines(&|r| r.q_mm[k]),
                target.map(|t| (t[k], if k == 0 { "q1*" } else { "q2*" })),
                None,
            )?;
            draw_panel(
                &panels[4 + k],
                &format!("dq{} (mm)", k + 1),
                x_max,
                &lines(&|r| r.dq_mm[k]),
                None,
                None,
            )?;
        }
        Ok(())
    };
    draw().map_err(plot_err)?;
    root.present().map_err(|e| plot_err(e.to_string()))
}

// ---------------------------------------------------------------------------------------------
// Reading runs back: `hvs report`

/// A run read back from its folder.
#[derive(Debug, Clone)]
pub struct SavedRun {
    pub dir: PathBuf,
    pub summary: Summary,
    pub rows: Vec<PlotRow>,
}

fn parse_err(path: &Path, message: impl Into<String>) -> ReportError {
    ReportError::Parse {
        path: path.to_path_buf(),
        message: message.into(),
    }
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
