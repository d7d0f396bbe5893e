//! `hvs report`: Table 2 and the paper-style figures of saved runs.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use hvs::io::report;

/// Table 2 (Markdown) and the paper-style figure of each scenario from saved runs: every
/// folder at or below RUN that holds a summary.json and telemetry.csv.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run folders or folders of runs (e.g. runs/scenario2-table2).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// The paper's Table 2, printed beside ours.
    #[arg(long, default_value = "rt-config/paper-table2.toml")]
    pub paper: PathBuf,
    /// Output folder for report.md and one figure per scenario.
    #[arg(long, default_value = "runs/report")]
    pub out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        runs: roots,
        paper,
        out,
    } = args;
    let (roots, paper_path, out) = (roots.as_slice(), paper.as_path(), out.as_path());
    let mut runs = Vec::new();
    for root in roots {
        let found = report::find_runs(root)?;
        if found.is_empty() {
            bail!(
                "{}: no run folders (summary.json + telemetry.csv) found",
                root.display()
            );
        }
        for dir in found {
            runs.push(report::read_run(&dir)?);
        }
    }
    let paper: report::PaperTable = hvs::config::load_toml(paper_path)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let summaries: Vec<report::Summary> = runs.iter().map(|r| r.summary.clone()).collect();
    let mut md = String::from(
        "# Table 2

",
    );
    md.push_str(&report::table2_markdown(&summaries, Some(&paper)));
    md.push_str(
        "
# Figures

",
    );
    let mut scenarios: Vec<&str> = Vec::new();
    for r in &runs {
        if !scenarios.contains(&r.summary.scenario.as_str()) {
            scenarios.push(&r.summary.scenario);
        }
    }
    for name in scenarios {
        let group: Vec<report::PlotRun> = runs
            .iter()
            .filter(|r| r.summary.scenario == name)
            .map(|r| report::PlotRun {
                label: format!("{} run {}", r.summary.method.to_uppercase(), r.summary.run),
                target_q_mm: r.summary.target_q_mm,
                rows: r.rows.clone(),
            })
            .collect();
        let file = format!("{name}.png");
        report::plot_runs(&out.join(&file), name, &group)?;
        md.push_str(&format!("![{name}]({file})\n\n"));
    }
    let path = out.join("report.md");
    std::fs::write(&path, &md).with_context(|| format!("writing {}", path.display()))?;
    print!("{}", report::table2_markdown(&summaries, Some(&paper)));
    println!(
        "\nwrote {} and {} figure(s)",
        path.display(),
        md.matches("![").count()
    );
    Ok(())
}
