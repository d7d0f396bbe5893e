//! `hvs sim --mcap`: each run's frames and decisions as it goes, into `run.mcap` beside its
//! telemetry.csv (`hvs::io::mcap`).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use anyhow::{Context, Result};
use indicatif::ProgressBar;

use hvs::config::{Method, Scenario};
use hvs::io::mcap::{DecisionStamps, FrameSelection, McapError, Recording};
use hvs::io::telemetry;
use hvs::sim::lockstep::SimDecision;
use hvs::sim::runs::{self as sim, CameraFrame, Observer, RunResult, RunSpec};

/// The file each run's folder gets.
pub const FILE_NAME: &str = "run.mcap";

/// Runs every start with `method`, each recorded into `<its folder>/run.mcap` (`dir_of` names
/// the folder), the progress bar ticking per iteration.
pub fn run_many(
    scenario: &Scenario,
    method: Method,
    specs: &[RunSpec],
    jobs: usize,
    frames: FrameSelection,
    dir_of: &dyn Fn(&RunSpec) -> std::path::PathBuf,
    bar: &ProgressBar,
) -> Result<Vec<RunResult>> {
    let mut recordings = Vec::with_capacity(specs.len());
    for spec in specs {
        let dir = dir_of(spec);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        recordings.push(Mutex::new(Some(create(
            scenario, method, spec, frames, &dir,
        )?)));
    }
    let finished: Vec<Mutex<Option<Result<(), McapError>>>> =
        specs.iter().map(|_| Mutex::new(None)).collect();
    let results = sim::run_many_observed(scenario, method, specs, jobs, &|spec| {
        let slot = specs
            .iter()
            .position(|s| s.index == spec.index)
            .expect("run_many_observed runs the specs it was given");
        Box::new(Recorder {
            recording: recordings[slot].lock().expect("a recorder panicked").take(),
            target_q_mm: spec.target_q_mm.into(),
            error: None,
            finished: &finished[slot],
            bar,
        })
    })?;
    for f in finished {
        if let Some(result) = f.into_inner().expect("a recorder panicked") {
            result?;
        }
    }
    Ok(results)
}

fn create(
    scenario: &Scenario,
    method: Method,
    spec: &RunSpec,
    frames: FrameSelection,
    dir: &Path,
) -> Result<Recording, McapError> {
    let plan = &scenario.spec.frame_faults;
    let (columns, faults) = if plan.is_empty() {
        (telemetry::LOCKSTEP, Vec::new())
    } else {
        let names = plan.iter().map(|f| f.kind.name()).collect();
        (telemetry::LOCKSTEP_WITH_FAULTS, names)
    };
    let about = BTreeMap::from([
        ("scenario".to_string(), scenario.spec.name.clone()),
        ("scenario_file".into(), scenario.file.display().to_string()),
        ("method".into(), method.name().to_string()),
        ("run".into(), spec.index.to_string()),
        (
            "start_q_mm".into(),
            format!("{:?}", <[f64; 2]>::from(spec.start_q_mm)),
        ),
        (
            "target_q_mm".into(),
            format!("{:?}", <[f64; 2]>::from(spec.target_q_mm)),
        ),
        ("seed".into(), scenario.spec.seed.to_string()),
        (
            "clock".into(),
            "simulated time from the run's first frame (ns)".into(),
        ),
    ]);
    Recording::create(&dir.join(FILE_NAME), columns, faults, frames, about)
}

/// One run's recorder: the first write error stops the recording and is reported when the run
/// ends; the file is finished when the run's observer is dropped.
struct Recorder<'a> {
    recording: Option<Recording>,
    target_q_mm: [f64; 2],
    error: Option<McapError>,
    finished: &'a Mutex<Option<Result<(), McapError>>>,
    bar: &'a ProgressBar,
}

impl Recorder<'_> {
    fn record(&mut self, write: impl FnOnce(&mut Recording) -> Result<(), McapError>) {
        let Some(rec) = self.recording.as_mut() else {
            return;
        };
        if let Err(e) = write(rec) {
            self.error = Some(e);
            self.recording = None;
        }
    }
}

impl Observer for Recorder<'_> {
    fn frame(&mut self, f: &CameraFrame<'_>) {
        self.record(|r| r.frame(f.t_capture_ns, f.width_px, f.height_px, f.rgb));
    }

    fn decision(&mut self, d: &SimDecision) {
        // The lockstep's `t_s` is the decided frame's simulated capture time.
        let stamps = DecisionStamps {
            t_decision_ns: d.t_decision_ns,
            t_capture_ns: (d.row.t_s * 1e9).round() as u64,
            target_q_mm: self.target_q_mm,
        };
        self.record(|r| r.decision(&d.row, &stamps));
    }

    fn iteration(&mut self, _: u32) {
        self.bar.inc(1);
    }
}

impl Drop for Recorder<'_> {
    fn drop(&mut self) {
        let result = match (self.error.take(), self.recording.take()) {
            (Some(e), _) => Err(e),
            (None, Some(rec)) => rec.finish(),
            (None, None) => Ok(()),
        };
        *self.finished.lock().expect("a recorder panicked") = Some(result);
    }
}
