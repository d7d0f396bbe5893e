//! The capture -> command latency of each decision split into its stages, the way ros2_control
//! users read read / update / write times: capture (exposure -> frame published), frame hop
//! (published -> taken by the estimator), estimate (taken -> estimate done), wait (done -> the
//! control cycle that applied it woke), decide (woke -> command written). They add up to the
//! capture -> command total by construction (differences of the same timestamps), and a sixth,
//! command -> actuator (plant pick-up or the servo bridge's SYNC WRITE), extends it to the robot.

use std::collections::BTreeMap;

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use super::{percentile, ReportError};
use crate::core::hybrid::MethodId;
use crate::core::telemetry::DecisionRow;
pub use crate::core::telemetry::STAGES;

/// The stage after the command, where the actuator side reports it.
pub const ACTUATOR_STAGE: &str = "command_to_actuator";

/// p50 / p99 / max of one stage (us).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StageSummary {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    pub samples: usize,
}

impl StageSummary {
    fn of(mut v: Vec<f64>) -> Option<Self> {
        v.retain(|x| x.is_finite());
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(Self {
            p50: percentile(&v, 50.0),
            p99: percentile(&v, 99.0),
            max: v[v.len() - 1],
            samples: v.len(),
        })
    }
}

/// Per method, per stage (the five, the capture -> command total, command -> actuator where
/// reported): `summary.json`'s `latency_stages_us`.
pub type StageTable = BTreeMap<String, BTreeMap<String, StageSummary>>;

/// The stage table of a run's decisions (those that applied an estimate).
pub fn stage_table(rows: &[DecisionRow]) -> StageTable {
    let mut table = StageTable::new();
    for m in [MethodId::Ibvs, MethodId::Dlbvs] {
        let of_m: Vec<&DecisionRow> = rows.iter().filter(|r| r.applied == Some(m)).collect();
        if of_m.is_empty() {
            continue;
        }
        let mut per_stage = BTreeMap::new();
        let columns = STAGES
            .iter()
            .enumerate()
            .map(|(k, name)| (*name, of_m.iter().map(|r| r.stages_us[k]).collect()))
            .chain([
                (
                    "capture_to_command",
                    of_m.iter().map(|r| r.capture_to_command_us).collect(),
                ),
                (
                    ACTUATOR_STAGE,
                    of_m.iter().map(|r| r.command_to_actuator_us).collect(),
                ),
            ]);
        for (name, values) in columns {
            if let Some(s) = StageSummary::of(values) {
                per_stage.insert(name.to_string(), s);
            }
        }
        table.insert(m.name().to_string(), per_stage);
    }
    table
}

/// The table as text: one line per method and stage, p50 / p99 / max in us.
pub fn stage_table_text(table: &StageTable) -> String {
    let mut out = format!(
        "{:<7} {:<20} {:>10} {:>10} {:>10}\n",
        "method", "stage", "p50 us", "p99 us", "max us"
    );
    for (method, stages) in table {
        let order = STAGES
            .iter()
            .copied()
            .chain(["capture_to_command", ACTUATOR_STAGE]);
        for name in order {
            if let Some(s) = stages.get(name) {
                out.push_str(&format!(
                    "{method:<7} {name:<20} {:>10.1} {:>10.1} {:>10.1}\n",
                    s.p50, s.p99, s.max
                ));
            }
        }
    }
    out
}

const STAGE_COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// `stages.png`: per method, a bar of the p50 and one of the p99 of each stage, stacked in
/// order (the stages' p50s need not add up to the total's p50; the figure shows where the time
/// goes).
pub fn plot_stages(path: &std::path::Path, table: &StageTable) -> Result<(), ReportError> {
    if !super::plot::ensure_font() {
        return Err(ReportError::NoFont {
            path: path.to_path_buf(),
            tried: super::plot::FONT_PATHS.join(", "),
        });
    }
    let names: Vec<&str> = STAGES.iter().copied().chain([ACTUATOR_STAGE]).collect();
    let bars: Vec<Bar> = table
        .iter()
        .flat_map(|(method, stages)| {
            let of = |pick: fn(&StageSummary) -> f64| -> Vec<f64> {
                names
                    .iter()
                    .map(|n| stages.get(*n).map_or(0.0, |s| pick(s).max(0.0) * 1e-3))
                    .collect()
            };
            [
                Bar {
                    label: format!("{method} p50"),
                    segments_ms: of(|s| s.p50),
                },
                Bar {
                    label: format!("{method} p99"),
                    segments_ms: of(|s| s.p99),
                },
            ]
        })
        .collect();
    let height_px = 160 + 80 * bars.len() as u32;
    super::plot::draw_png(path, (1000, height_px), |root| {
        draw_bars(root, &names, &bars)
    })
}

/// One stacked bar: its label and its segments in stage order (ms).
struct Bar {
    label: String,
    segments_ms: Vec<f64>,
}

fn draw_bars(
    root: &super::plot::Canvas<'_>,
    names: &[&str],
    bars: &[Bar],
) -> Result<(), super::plot::PlotCause> {
    let top_ms = bars
        .iter()
        .map(|b| b.segments_ms.iter().sum::<f64>())
        .fold(1e-3f64, f64::max)
        * 1.45; // room on the right for the legend
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(root)
        .caption("capture -> actuator latency by stage", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(90)
        .build_cartesian_2d(0.0..top_ms, 0.0..bars.len() as f64)?;
    chart
        .configure_mesh()
        .x_desc("ms")
        .y_labels(bars.len() * 2 + 1)
        .y_label_formatter(&|y: &f64| {
            let k = y - 0.5;
            let at_centre = (k - k.round()).abs() < 1e-6 && k >= 0.0;
            match bars.get(k.round() as usize) {
                Some(b) if at_centre => b.label.clone(),
                _ => String::new(),
            }
        })
        .disable_y_mesh()
        .draw()?;
    for (k, name) in names.iter().enumerate() {
        let color = STAGE_COLORS[k % STAGE_COLORS.len()];
        let rects = bars.iter().enumerate().map(|(b, bar)| {
            let x0: f64 = bar.segments_ms[..k].iter().sum();
            let y = b as f64;
            let x1 = x0 + bar.segments_ms[k];
            Rectangle::new([(x0, y + 0.15), (x1, y + 0.85)], color.filled())
        });
        chart
            .draw_series(rects)?
            .label(*name)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_has_every_stage_per_method_and_prints_in_order() {
        let rows: Vec<DecisionRow> = (0..100u64)
            .map(|k| DecisionRow {
                applied: Some(MethodId::Dlbvs),
                // hop 50..149 us
                stages_us: [3000.0, 50.0 + k as f64, 5950.0, 11000.0, 4.0],
                capture_to_command_us: 20054.0 + k as f64,
                command_to_actuator_us: 700.0,
                ..DecisionRow::default()
            })
            .chain([DecisionRow::default()]) // a hold has no stages
            .collect();
        let table = stage_table(&rows);
        let d = &table["dlbvs"];
        assert_eq!(d.len(), 7);
        assert_eq!(d["hop"].max, 149.0);
        assert_eq!(d["hop"].samples, 100);
        assert!(!table.contains_key("ibvs"));
        let text = stage_table_text(&table);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 8, "{text}");
        assert!(lines[1].contains("capture") && lines[7].contains(ACTUATOR_STAGE));
    }
}
