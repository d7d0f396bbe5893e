//! Figures like the paper's: controller, SAD, q1, q2, dq1, dq2 against iteration, for one run
//! or several overlaid.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use super::ReportError;
use crate::core::hybrid::MethodId;
use crate::core::telemetry::DecisionRow;
use crate::sim::runs::RunResult;

/// Candidate system fonts for plot text (Debian: `fonts-dejavu-core`).
pub(super) const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers the first usable system font with plotters, once; false when there is none.
pub(super) fn ensure_font() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        FONT_PATHS.iter().any(|path| {
            std::fs::read(path).is_ok_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    })
}

/// A plotters error, kept as the cause.
pub(super) type PlotCause = Box<dyn std::error::Error + Send + Sync + 'static>;

fn boxed<E: std::error::Error + Send + Sync + 'static>(e: E) -> PlotCause {
    Box::new(e)
}

/// The drawing area of a figure in memory (RGB8).
pub(super) type Canvas<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Draws a `size_px` figure with `draw` into memory and writes it to `path` as PNG, under a
/// temporary name renamed into place when complete.
pub(super) fn draw_png(
    path: &Path,
    size_px: (u32, u32),
    draw: impl FnOnce(&Canvas<'_>) -> Result<(), PlotCause>,
) -> Result<(), ReportError> {
    let plot_err = |source: PlotCause| ReportError::Plot {
        path: path.to_path_buf(),
        source,
    };
    let (w, h) = size_px;
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size_px).into_drawing_area();
        draw(&root).map_err(plot_err)?;
        root.present().map_err(|e| plot_err(boxed(e)))?;
    }
    let tmp = super::temporary_name(path);
    image::save_buffer(&tmp, &rgb, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| plot_err(boxed(e)))?;
    std::fs::rename(&tmp, path).map_err(super::io_err(path))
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
) -> Result<(), PlotCause>
where
    DB::ErrorType: 'static,
{
    let extra: Vec<f64> = hline.iter().map(|h| h.0).collect();
    let (y0, y1) = fixed_y.unwrap_or_else(|| y_range(series, &extra));
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..x_max, y0..y1)
        .map_err(boxed)?;
    chart
        .configure_mesh()
        .x_desc("iteration")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(boxed)?;
    for s in series {
        let color = s.color;
        chart
            .draw_series(LineSeries::new(
                s.points.iter().copied(),
                color.stroke_width(2),
            ))
            .map_err(boxed)?
            .label(s.label.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color.stroke_width(2)));
    }
    if let Some((y, label)) = hline {
        chart
            .draw_series(LineSeries::new(
                [(0.0, y), (x_max, y)],
                BLACK.stroke_width(1),
            ))
            .map_err(boxed)?
            .label(label)
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(boxed)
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

impl From<&DecisionRow> for PlotRow {
    /// A lockstep decision: its iteration, the setpoint before it and its step.
    fn from(r: &DecisionRow) -> Self {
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

/// The figures' series colours, in order.
pub(super) const PALETTE: [RGBColor; 8] = [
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
    if !ensure_font() {
        return Err(ReportError::NoFont {
            path: path.to_path_buf(),
            tried: FONT_PATHS.join(", "),
        });
    }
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
    draw_png(path, (1400, 1000), |root| {
        root.fill(&WHITE)?;
        let root = root.titled(title, ("sans-serif", 22))?;
        let panels = root.split_evenly((3, 2));
        // The target line only when every run shares one target.
        let target = runs
            .first()
            .map(|r| r.target_q_mm)
            .filter(|t| runs.iter().all(|r| r.target_q_mm == *t));
        let draw = || -> Result<(), PlotCause> {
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
        draw()
    })
}
