//! The subcommands of the `hvs` binary: one module each, with its arguments (`Args`) and its
//! `run`; benchmarks under `bench/`. The library holds none of this.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use indicatif::{ProgressBar, ProgressStyle};

use hvs::config::{Method, Scenario};

pub mod actuate;
pub mod basin;
pub mod bench;
pub mod calibrate;
pub mod camera;
pub mod camera_calibrate;
pub mod camera_grab;
pub mod capture;
pub mod chessboard;
pub mod control;
pub mod dataset;
pub mod doctor;
pub mod faults;
pub mod infer;
pub mod model_check;
pub mod monitor;
pub mod plant;
pub mod render;
pub mod replay;
pub mod report;
pub mod run;
pub mod runtime_args;
pub mod servo;
pub mod sim;
pub mod sim_mcap;
pub mod soak;
pub mod sweep;

pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `AxB` (or `AXB`), each in `range`: `form` shows the expected text (e.g. `COLSxROWS, e.g. 9x6`),
/// `side` names a bad value (e.g. `corner count`).
pub fn parse_by(
    s: &str,
    range: std::ops::RangeInclusive<u32>,
    form: &str,
    side: &str,
) -> Result<(u32, u32), String> {
    let (a, b) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}`: expected {form}"))?;
    let n = |t: &str| {
        t.trim()
            .parse::<u32>()
            .ok()
            .filter(|v| range.contains(v))
            .ok_or_else(|| format!("`{s}`: {t:?} is not a {side} in {range:?}"))
    };
    Ok((n(a)?, n(b)?))
}

pub fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let v = parse_list(s, 2)?;
    Ok((v[0], v[1]))
}

pub fn parse_triple(s: &str) -> Result<(f64, f64, f64), String> {
    let v = parse_list(s, 3)?;
    Ok((v[0], v[1], v[2]))
}

fn parse_list(s: &str, n: usize) -> Result<Vec<f64>, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("`{x}`: {e}")))
        .collect::<Result<_, _>>()?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        return Err(format!(
            "expected {n} comma-separated finite numbers, got `{s}`"
        ));
    }
    Ok(v)
}

pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// The methods to run: the scenario's, or the subset asked for on the command line.
pub fn selected_methods(scenario: &Scenario, only: Option<Vec<Method>>) -> Result<Vec<Method>> {
    let all = &scenario.spec.methods;
    match only {
        None => Ok(all.clone()),
        Some(only) => {
            if let Some(m) = only.iter().find(|m| !all.contains(m)) {
                bail!(
                    "--methods {}: {} does not run it (methods = {:?})",
                    m.name(),
                    scenario.file.display(),
                    all.iter().map(|m| m.name()).collect::<Vec<_>>()
                );
            }
            Ok(only)
        }
    }
}

/// Folder of one run: `<out>[/<method>][/run-NNN]` (levels only where there are several).
pub fn run_dir(out: &Path, method: Method, methods: usize, index: usize, runs: usize) -> PathBuf {
    let mut dir = out.to_path_buf();
    if methods > 1 {
        dir.push(method.name());
    }
    if runs > 1 {
        dir.push(format!("run-{index:03}"));
    }
    dir
}
