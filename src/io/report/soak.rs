//! `hvs soak`'s record and report: each run's decisions and invariants, each process's use of
//! the machine as it ran, the machine's iceoryx2 resources after every run, and the judgement
//! whether anything grows without bound (`soak.json`, `soak.md`, `soak.png`).
//!
//! A measure grows without bound when its maximum over the second half of its series exceeds
//! its maximum over the first half by more than its tolerance (`rt-config/soak.toml`): a leak
//! keeps raising the maximum, a measure that only fluctuates does not. The series are the
//! soak process's own use and the machine's `/dev/shm` segments and node folders after each
//! run, and each run's median of every process per plan (a plan's processes do the same work
//! in each of its runs; different plans do not).

use std::collections::BTreeMap;
use std::path::Path;

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use super::plot::{draw_png, ensure_font, Canvas, PlotCause, FONT_PATHS, PALETTE};
use super::{write_atomic, write_json, ReportError};
use crate::config::SoakConfig;
use crate::io::procfs::Usage;

/// The name the soak process itself is measured under.
pub const SOAK_PROCESS: &str = "soak";
/// The samples, one line each, in the soak's folder (written as they are taken).
pub const SAMPLES_FILE: &str = "samples.csv";
pub const SAMPLES_HEADER: &str = "t_s,run,process,rss_kib,fds,threads";

/// One line of `samples.csv` (with its newline), appended to `line`.
pub fn sample_line(t_s: f64, run: usize, process: &str, u: &Usage, line: &mut String) {
    use std::fmt::Write as _;
    let _ = writeln!(
        line,
        "{t_s:.3},{run},{process},{},{},{}",
        u.rss_kib, u.fds, u.threads
    );
}

/// Reads `samples.csv` back.
pub fn read_samples(path: &Path) -> Result<Vec<ProcessSample>, ReportError> {
    let text = std::fs::read_to_string(path).map_err(super::io_err(path))?;
    let bad = |line: usize, why: &str| ReportError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("line {line}: {why}"),
        ),
    };
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let [t_s, run, process, rss_kib, fds, threads] = f[..] else {
            return Err(bad(k + 1, "expected 6 fields"));
        };
        let n = |v: &str| v.parse::<u64>().map_err(|_| bad(k + 1, "not a count"));
        out.push(ProcessSample {
            t_s: t_s.parse().map_err(|_| bad(k + 1, "t_s is not a number"))?,
            run: run.parse().map_err(|_| bad(k + 1, "run is not a count"))?,
            process: process.to_string(),
            usage: Usage {
                rss_kib: n(rss_kib)?,
                fds: n(fds)?,
                threads: n(threads)?,
            },
        });
    }
    Ok(out)
}

/// One process measured while run `run` went on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessSample {
    /// Seconds since the soak started.
    pub t_s: f64,
    pub run: usize,
    /// `soak`, or the subcommand of an `hvs` child (`infer-ibvs` for an estimator).
    pub process: String,
    pub usage: Usage,
}

/// The machine after run `run` ended (every process of it stopped).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AfterRun {
    pub t_s: f64,
    pub run: usize,
    /// iceoryx2's segments in /dev/shm.
    pub shm_segments: u64,
    /// iceoryx2's node folders (a node's process that died without cleaning up leaves one).
    pub node_folders: u64,
    /// The soak process itself (the supervisor of every run).
    pub soak: Usage,
}

/// One run of the soak: its plan, decisions and invariants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoakRun {
    pub run: usize,
    pub plan: String,
    pub t_start_s: f64,
    pub duration_s: f64,
    /// The invariants that did not hold (empty: every one held).
    pub broken: Vec<String>,
    /// Decisions recorded, and those the (last) control process counted.
    pub decisions: u64,
    pub decisions_by_control: Option<u64>,
    /// Decisions missing from the recorded sequence.
    pub lost: u64,
    /// The recorded rows are exactly those control counted.
    pub reconciled: bool,
}

/// The judgement of one series.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Growth {
    pub measure: String,
    pub values: usize,
    pub first_half_max: u64,
    pub second_half_max: u64,
    pub tolerance: u64,
    pub holds: bool,
}

/// Whether `series` stays flat (None: fewer than two values, nothing to judge).
pub fn growth(measure: String, series: &[u64], tolerance: impl Fn(u64) -> u64) -> Option<Growth> {
    if series.len() < 2 {
        return None;
    }
    let (first, second) = series.split_at(series.len() / 2);
    let first_half_max = first.iter().copied().max().unwrap_or(0);
    let second_half_max = second.iter().copied().max().unwrap_or(0);
    let tolerance = tolerance(first_half_max);
    Some(Growth {
        measure,
        values: series.len(),
        first_half_max,
        second_half_max,
        tolerance,
        holds: second_half_max <= first_half_max.saturating_add(tolerance),
    })
}

/// A measure of a process: its name, how it is read, its tolerance given the first half's
/// maximum.
type Measure = (&'static str, fn(&Usage) -> u64, Box<dyn Fn(u64) -> u64>);

/// The three measures of a process, with the tolerance of each under `cfg`.
fn measures(cfg: &SoakConfig) -> [Measure; 3] {
    let (fraction, kib) = (cfg.rss_tolerance_fraction, cfg.rss_tolerance_kib);
    let count = cfg.count_tolerance;
    [
        (
            "rss_kib",
            |u| u.rss_kib,
            Box::new(move |max| ((max as f64 * fraction) as u64).max(kib)),
        ),
        ("fds", |u| u.fds, Box::new(move |_| count)),
        ("threads", |u| u.threads, Box::new(move |_| count)),
    ]
}

/// Every series of the soak judged: the soak process and the machine after each run, and
/// each process's median per run of each plan.
pub fn judge(
    runs: &[SoakRun],
    after: &[AfterRun],
    samples: &[ProcessSample],
    cfg: &SoakConfig,
) -> Vec<Growth> {
    let mut out = Vec::new();
    for (name, of, tolerance) in measures(cfg) {
        let series: Vec<u64> = after.iter().map(|a| of(&a.soak)).collect();
        out.extend(growth(format!("{SOAK_PROCESS} {name}"), &series, tolerance));
    }
    let count = cfg.count_tolerance;
    let shm: Vec<u64> = after.iter().map(|a| a.shm_segments).collect();
    out.extend(growth("/dev/shm segments".into(), &shm, |_| count));
    let nodes: Vec<u64> = after.iter().map(|a| a.node_folders).collect();
    out.extend(growth("node folders".into(), &nodes, |_| count));
    // Each run's median of each process: a moment's extra file (a fault log rewritten under
    // a temporary name as the sample is taken) does not count, a level that rises does.
    let mut per_run: BTreeMap<(usize, &str), Vec<Usage>> = BTreeMap::new();
    for s in samples.iter().filter(|s| s.process != SOAK_PROCESS) {
        (per_run.entry((s.run, s.process.as_str())).or_default()).push(s.usage);
    }
    let median = |v: &mut Vec<u64>| {
        v.sort_unstable();
        v[v.len() / 2]
    };
    let peaks: BTreeMap<(usize, &str), Usage> = per_run
        .into_iter()
        .map(|(key, usages)| {
            let of = |f: fn(&Usage) -> u64| median(&mut usages.iter().map(f).collect());
            let level = Usage {
                rss_kib: of(|u| u.rss_kib),
                fds: of(|u| u.fds),
                threads: of(|u| u.threads),
            };
            (key, level)
        })
        .collect();
    let plan_of: BTreeMap<usize, &str> = runs.iter().map(|r| (r.run, r.plan.as_str())).collect();
    let mut by_plan: BTreeMap<(&str, &str), Vec<Usage>> = BTreeMap::new();
    for ((run, process), peak) in &peaks {
        if let Some(plan) = plan_of.get(run) {
            by_plan.entry((plan, process)).or_default().push(*peak);
        }
    }
    for ((plan, process), peaks) in by_plan {
        for (name, of, tolerance) in measures(cfg) {
            let series: Vec<u64> = peaks.iter().map(of).collect();
            out.extend(growth(
                format!("{plan}: {process} {name}"),
                &series,
                tolerance,
            ));
        }
    }
    out
}

/// The whole soak.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoakRecord {
    pub seed: u64,
    pub duration_s: f64,
    pub plans: Vec<String>,
    pub runs: Vec<SoakRun>,
    pub after_runs: Vec<AfterRun>,
    pub samples: Vec<ProcessSample>,
    pub growth: Vec<Growth>,
    /// Why the soak failed (empty: it passed).
    pub failures: Vec<String>,
}

impl SoakRecord {
    /// Judges the runs and measures into the record.
    pub fn judged(
        seed: u64,
        duration_s: f64,
        plans: Vec<String>,
        runs: Vec<SoakRun>,
        after_runs: Vec<AfterRun>,
        samples: Vec<ProcessSample>,
        cfg: &SoakConfig,
    ) -> Self {
        let growth = judge(&runs, &after_runs, &samples, cfg);
        let mut failures: Vec<String> = (growth.iter())
            .filter(|g| !g.holds)
            .map(|g| {
                format!(
                    "{} grows: {} after {} in the first half (tolerance {})",
                    g.measure, g.second_half_max, g.first_half_max, g.tolerance
                )
            })
            .collect();
        if after_runs.len() < 2 {
            failures.push(format!(
                "{} run(s): too few to judge growth (at least 2)",
                after_runs.len()
            ));
        }
        for r in &runs {
            if !r.broken.is_empty() {
                failures.push(format!(
                    "run {} ({}): {}",
                    r.run,
                    r.plan,
                    r.broken.join("; ")
                ));
            }
            if r.lost > 0 || !r.reconciled {
                failures.push(format!(
                    "run {} ({}): {} decision(s) lost, {} recorded, control counted {}",
                    r.run,
                    r.plan,
                    r.lost,
                    r.decisions,
                    r.decisions_by_control
                        .map_or("nothing".into(), |n| n.to_string())
                ));
            }
        }
        Self {
            seed,
            duration_s,
            plans,
            runs,
            after_runs,
            samples,
            growth,
            failures,
        }
    }
}

/// Writes `soak.json`, `soak.md` and `soak.png` into `out`.
pub fn write(out: &Path, record: &SoakRecord) -> Result<(), ReportError> {
    write_json(&out.join("soak.json"), record)?;
    write_atomic(&out.join("soak.md"), markdown(record).as_bytes())?;
    plot(&out.join("soak.png"), record)
}

/// The report's text: the verdict, the runs, the measures after every run and the worst
/// margin of every process's measures.
pub fn markdown(r: &SoakRecord) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let verdict = if r.failures.is_empty() {
        "passed"
    } else {
        "FAILED"
    };
    let decisions: u64 = r.runs.iter().map(|x| x.decisions).sum();
    let lost: u64 = r.runs.iter().map(|x| x.lost).sum();
    let held = r.runs.iter().filter(|x| x.broken.is_empty()).count();
    let _ = writeln!(s, "# hvs soak: {verdict}\n");
    let _ = writeln!(
        s,
        "{:.0} s, seed {}, {} runs of {} plans; {decisions} decisions recorded, {lost} lost; \
         every invariant held in {held} of {} runs.\n",
        r.after_runs.last().map_or(0.0, |a| a.t_s),
        r.seed,
        r.runs.len(),
        r.plans.len(),
        r.runs.len()
    );
    for f in &r.failures {
        let _ = writeln!(s, "- {f}");
    }
    let _ = writeln!(
        s,
        "\n| measure | values | first-half max | second-half max | tolerance | flat |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---|");
    // The soak and machine series in full; the per-plan ones as the worst of each process
    // and measure (the smallest margin to its tolerance).
    let mut worst: BTreeMap<String, (&Growth, i128, usize)> = BTreeMap::new();
    for g in &r.growth {
        let margin =
            i128::from(g.first_half_max) + i128::from(g.tolerance) - i128::from(g.second_half_max);
        match g.measure.split_once(": ") {
            None => row(&mut s, &g.measure, g),
            Some((_, what)) => {
                let e = worst.entry(what.to_string()).or_insert((g, margin, 0));
                e.2 += 1;
                if margin < e.1 {
                    (e.0, e.1) = (g, margin);
                }
            }
        }
    }
    for (what, (g, _, plans)) in &worst {
        row(
            &mut s,
            &format!("{what} (worst of {plans} plans: {})", g.measure),
            g,
        );
    }
    s
}

fn row(s: &mut String, label: &str, g: &Growth) {
    use std::fmt::Write as _;
    let _ = writeln!(
        s,
        "| {label} | {} | {} | {} | {} | {} |",
        g.values,
        g.first_half_max,
        g.second_half_max,
        g.tolerance,
        if g.holds { "yes" } else { "**no**" }
    );
}

/// One panel's points by series name, over minutes.
type Panel = BTreeMap<String, Vec<(f64, f64)>>;

/// `soak.png`: each process's RSS, fds and threads over the soak, and the machine's
/// /dev/shm segments and node folders after each run.
fn plot(path: &Path, r: &SoakRecord) -> Result<(), ReportError> {
    if !ensure_font() {
        return Err(ReportError::NoFont {
            path: path.to_path_buf(),
            tried: FONT_PATHS.join(", "),
        });
    }
    let mut panels: [(&str, Panel); 4] = [
        ("resident memory (MiB)", Panel::new()),
        ("open file descriptors", Panel::new()),
        ("threads", Panel::new()),
        ("after each run", Panel::new()),
    ];
    for s in &r.samples {
        let t = s.t_s / 60.0;
        let u = s.usage;
        let values = [u.rss_kib as f64 / 1024.0, u.fds as f64, u.threads as f64];
        for (panel, v) in panels.iter_mut().zip(values) {
            panel.1.entry(s.process.clone()).or_default().push((t, v));
        }
    }
    for a in &r.after_runs {
        let t = a.t_s / 60.0;
        let machine = &mut panels[3].1;
        let shm = machine.entry("/dev/shm segments".into()).or_default();
        shm.push((t, a.shm_segments as f64));
        let nodes = machine.entry("node folders".into()).or_default();
        nodes.push((t, a.node_folders as f64));
    }
    let t_max = (r.after_runs.last().map_or(0.0, |a| a.t_s) / 60.0).max(1e-3);
    draw_png(path, (1100, 1300), |root| {
        root.fill(&WHITE).map_err(|e| Box::new(e) as PlotCause)?;
        for (area, (title, panel)) in root.split_evenly((4, 1)).iter().zip(&panels) {
            draw_panel(area, title, t_max, panel)?;
        }
        Ok(())
    })
}

fn draw_panel(area: &Canvas<'_>, title: &str, t_max: f64, panel: &Panel) -> Result<(), PlotCause> {
    let boxed = |e: DrawingAreaErrorKind<_>| -> PlotCause { Box::new(e) };
    let y_max = (panel.values().flatten())
        .map(|p| p.1)
        .fold(0.0_f64, f64::max)
        .max(1.0)
        * 1.15;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..t_max, 0.0..y_max)
        .map_err(boxed)?;
    chart
        .configure_mesh()
        .x_desc("minutes")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(boxed)?;
    for (k, (name, points)) in panel.iter().enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        chart
            .draw_series(points.iter().map(|p| Circle::new(*p, 2, color.filled())))
            .map_err(boxed)?
            .label(name.as_str())
            .legend(move |(x, y)| Circle::new((x + 8, y), 4, color.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(boxed)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> SoakConfig {
        SoakConfig {
            sample_period_s: 1.0,
            rss_tolerance_fraction: 0.05,
            rss_tolerance_kib: 2048,
            count_tolerance: 0,
        }
    }

    fn after(run: usize, shm: u64, nodes: u64, rss_kib: u64) -> AfterRun {
        AfterRun {
            t_s: run as f64 * 15.0,
            run,
            shm_segments: shm,
            node_folders: nodes,
            soak: Usage {
                rss_kib,
                fds: 9,
                threads: 3,
            },
        }
    }

    fn run(run: usize, plan: &str) -> SoakRun {
        SoakRun {
            run,
            plan: plan.into(),
            t_start_s: 0.0,
            duration_s: 12.0,
            broken: Vec::new(),
            decisions: 300,
            decisions_by_control: Some(300),
            lost: 0,
            reconciled: true,
        }
    }

    #[test]
    fn samples_read_back_as_written() {
        let dir = std::env::temp_dir().join(format!("hvs-soak-samples-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(SAMPLES_FILE);
        let u = Usage {
            rss_kib: 31_000,
            fds: 46,
            threads: 1,
        };
        let mut text = format!("{SAMPLES_HEADER}\n");
        sample_line(1.5, 3, "infer-dlbvs", &u, &mut text);
        std::fs::write(&path, &text).unwrap();
        let back = read_samples(&path).unwrap();
        assert_eq!(back.len(), 1);
        assert_eq!(
            (back[0].t_s, back[0].run, back[0].process.as_str()),
            (1.5, 3, "infer-dlbvs")
        );
        assert_eq!(back[0].usage, u);
        std::fs::write(&path, format!("{SAMPLES_HEADER}\n1,2,x,3\n")).unwrap();
        let e = read_samples(&path).unwrap_err().to_string();
        assert!(e.contains("samples.csv"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_measure_that_keeps_rising_grows_and_one_that_fluctuates_does_not() {
        let flat = growth("x".into(), &[5, 7, 6, 5, 7, 6], |_| 0).unwrap();
        assert!(flat.holds && flat.first_half_max == 7 && flat.second_half_max == 7);
        let leak = growth("x".into(), &[5, 6, 7, 8, 9, 10], |_| 0).unwrap();
        assert!(!leak.holds);
        assert!(
            growth("x".into(), &[5, 6, 7, 8, 9, 10], |_| 3)
                .unwrap()
                .holds
        );
        assert!(
            growth("x".into(), &[5], |_| 0).is_none(),
            "one value: not judged"
        );
    }

    #[test]
    fn a_node_folder_left_by_every_run_fails_the_soak_and_so_does_a_lost_decision() {
        let runs: Vec<SoakRun> = (1..=4).map(|k| run(k, "rt-a")).collect();
        let clean: Vec<AfterRun> = (1..=4).map(|k| after(k, 1, 0, 30_000)).collect();
        let ok = SoakRecord::judged(
            1,
            60.0,
            vec!["rt-a".into()],
            runs.clone(),
            clean,
            vec![],
            &cfg(),
        );
        assert!(ok.failures.is_empty(), "{:?}", ok.failures);
        let leaking: Vec<AfterRun> = (1..=4).map(|k| after(k, 1, k as u64, 30_000)).collect();
        let bad = SoakRecord::judged(1, 60.0, vec![], runs.clone(), leaking, vec![], &cfg());
        assert_eq!(bad.failures.len(), 1, "{:?}", bad.failures);
        assert!(bad.failures[0].starts_with("node folders grows"));
        let mut lossy = runs;
        lossy[2].lost = 1;
        let clean: Vec<AfterRun> = (1..=4).map(|k| after(k, 1, 0, 30_000)).collect();
        let lost = SoakRecord::judged(1, 60.0, vec![], lossy, clean, vec![], &cfg());
        assert!(
            lost.failures[0].contains("1 decision(s) lost"),
            "{:?}",
            lost.failures
        );
    }

    #[test]
    fn each_process_is_judged_by_its_median_per_run_of_the_same_plan() {
        let runs = vec![run(1, "a"), run(2, "b"), run(3, "a"), run(4, "b")];
        let sample = |run: usize, rss_kib: u64| ProcessSample {
            t_s: run as f64,
            run,
            process: "capture".into(),
            usage: Usage {
                rss_kib,
                fds: 10,
                threads: 4,
            },
        };
        // Plan b's capture always uses more than plan a's: not a leak; nor is a moment's
        // spike (run 3's 60,000 among its 40,500s).
        let samples = vec![
            sample(1, 40_000),
            sample(1, 41_000),
            sample(1, 41_000),
            sample(2, 90_000),
            sample(3, 40_500),
            sample(3, 60_000),
            sample(3, 40_500),
            sample(4, 90_000),
        ];
        let g = judge(&runs, &[], &samples, &cfg());
        let rss: Vec<&Growth> = g
            .iter()
            .filter(|g| g.measure.ends_with("rss_kib"))
            .collect();
        assert_eq!(rss.len(), 2);
        assert!(rss.iter().all(|g| g.holds), "{rss:?}");
        assert_eq!(
            (rss[0].first_half_max, rss[0].second_half_max),
            (41_000, 40_500)
        );
        // Resident memory's tolerance: 5 % of the first half's maximum or 2 MiB.
        assert_eq!(rss[1].tolerance, 4_500);
    }
}
