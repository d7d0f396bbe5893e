//! The runs of a scenario: its starts (fixed, seeded random starts and start/target pairs), one
//! run of the lockstep simulator per start and method, and their results.

use rand::{Rng, SeedableRng};

use crate::config::{Method, Scenario};
use crate::core::hybrid::MethodId;
use crate::core::kinematics::TendonMm;
use crate::core::metrics::{self, IterationSample, RunMetrics};
use crate::core::telemetry::DecisionRow;
use crate::sim::lockstep::{Lockstep, SimDecision, SimError};

/// The noise seed of one run: the scenario seed and the run index, the same for every method so
/// methods are compared under the same disturbances.
pub(crate) fn run_seed(seed: u64, index: usize) -> u64 {
    seed ^ (index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Where a run's start and target come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunKind {
    /// A fixed start of `start_q_mm`.
    Fixed,
    /// A seeded random start around the scenario's target.
    RandomStart,
    /// A seeded random start and a seeded random target.
    RandomPair,
}

/// One start of a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSpec {
    /// Short name, used as the run's folder when a scenario has several.
    pub index: usize,
    pub kind: RunKind,
    pub start_q_mm: TendonMm,
    pub target_q_mm: TendonMm,
}

/// The runs a scenario asks for: the fixed starts, then the seeded random ones.
pub fn run_specs(scenario: &Scenario) -> Vec<RunSpec> {
    let spec = &scenario.spec;
    let target = TendonMm::from(spec.target_q_mm);
    let mut pairs: Vec<(RunKind, TendonMm, TendonMm)> = spec
        .start_q_mm
        .iter()
        .map(|s| (RunKind::Fixed, TendonMm::from(*s), target))
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.seed);
    if let Some(r) = &spec.random_starts {
        for _ in 0..r.count {
            let start = target + uniform_disk(&mut rng, r.max_radius_mm);
            pairs.push((RunKind::RandomStart, start, target));
        }
    }
    if let Some(r) = &spec.random_pairs {
        for _ in 0..r.count {
            let t = uniform_disk(&mut rng, r.target_radius_mm);
            let start = uniform_disk(&mut rng, r.start_radius_mm);
            pairs.push((RunKind::RandomPair, start, t));
        }
    }
    pairs
        .into_iter()
        .enumerate()
        .map(|(index, (kind, start_q_mm, target_q_mm))| RunSpec {
            index,
            kind,
            start_q_mm,
            target_q_mm,
        })
        .collect()
}

/// Uniform in the disk of radius `radius_mm` around 0 (radius ~ sqrt(u)).
pub fn uniform_disk(rng: &mut impl Rng, radius_mm: f64) -> TendonMm {
    let radius = radius_mm * rng.gen::<f64>().sqrt();
    let angle = rng.gen_range(0.0..std::f64::consts::TAU);
    TendonMm::new(radius * angle.cos(), radius * angle.sin())
}

/// A frame as the simulated camera took it.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrame<'a> {
    pub t_capture_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    /// RGB8, row-major.
    pub rgb: &'a [u8],
}

/// What watches a run as it goes, on the run's thread (a recorder, a progress bar): each frame
/// as taken (before the controller sees it), each decision as taken, the end of each iteration.
pub trait Observer {
    fn frame(&mut self, _frame: &CameraFrame<'_>) {}
    fn decision(&mut self, _decision: &SimDecision) {}
    fn iteration(&mut self, _iteration: u32) {}
}

/// An observer that only counts the iterations.
struct Progress<F: FnMut(u32)>(F);

impl<F: FnMut(u32)> Observer for Progress<F> {
    fn iteration(&mut self, iteration: u32) {
        (self.0)(iteration);
    }
}

/// A finished run: deterministic telemetry, measured compute times, metrics.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub method: Method,
    pub spec: RunSpec,
    pub rows: Vec<DecisionRow>,
    /// Wall-clock time of the simulated camera (render) per iteration (not deterministic).
    pub capture_time_s: Vec<f64>,
    /// Wall-clock time of the controller (SAD, features, estimators, arbiter) per iteration.
    pub control_time_s: Vec<f64>,
    /// Estimates that reached the control task after their frame's deadline (never applied).
    pub late_estimates: u64,
    /// Estimates stamped with a capture time in the future (dropped by the control task).
    pub future_estimates: u64,
    /// Frames a fault plan's faults hit (summed over its faults; 0 without a plan).
    pub faults_injected: u64,
    /// Setpoint and rest pose (without noise) after the last iteration.
    pub final_setpoint_mm: TendonMm,
    pub final_q_mm: TendonMm,
    pub metrics: RunMetrics,
}

fn mean(v: impl ExactSizeIterator<Item = f64>) -> f64 {
    let n = v.len();
    if n == 0 {
        0.0
    } else {
        v.sum::<f64>() / n as f64
    }
}

impl RunResult {
    /// Mean time of a whole iteration: capture + control (the paper's iteration time).
    pub fn mean_iteration_time_s(&self) -> f64 {
        mean(
            self.capture_time_s
                .iter()
                .zip(&self.control_time_s)
                .map(|(a, b)| a + b),
        )
    }

    /// Mean time of the controller alone (without the simulated camera).
    pub fn mean_control_time_s(&self) -> f64 {
        mean(self.control_time_s.iter().copied())
    }

    /// Iterations in which `method` was applied.
    pub fn applied_count(&self, method: Option<MethodId>) -> usize {
        self.rows.iter().filter(|r| r.applied == method).count()
    }

    /// Changes of the applied method between consecutive servoing iterations (holds skipped).
    pub fn switches(&self) -> usize {
        let applied: Vec<MethodId> = self.rows.iter().filter_map(|r| r.applied).collect();
        applied.windows(2).filter(|w| w[0] != w[1]).count()
    }

    /// The applied method per iteration, run-length encoded: [(method or None, first, last)].
    pub fn segments(&self) -> Vec<(Option<MethodId>, u32, u32)> {
        let mut out: Vec<(Option<MethodId>, u32, u32)> = Vec::new();
        for r in &self.rows {
            match out.last_mut() {
                Some(last) if last.0 == r.applied => last.2 = r.iteration,
                _ => out.push((r.applied, r.iteration, r.iteration)),
            }
        }
        out
    }
}

/// Runs one start of a scenario on a prepared simulator; `progress` after every iteration.
pub fn run(
    sim: &mut Lockstep,
    scenario: &Scenario,
    spec: &RunSpec,
    progress: impl FnMut(u32),
) -> Result<RunResult, SimError> {
    run_observed(sim, scenario, spec, &mut Progress(progress))
}

/// [`run`], shown to `observer` as it goes.
pub fn run_observed(
    sim: &mut Lockstep,
    scenario: &Scenario,
    spec: &RunSpec,
    observer: &mut dyn Observer,
) -> Result<RunResult, SimError> {
    let method = sim.method();
    let width_px = sim.camera.width_px;
    let height_px = sim.camera.height_px;
    let mut run = sim.start(spec)?;
    let n = scenario.spec.iterations;
    let mut decisions = Vec::with_capacity(n as usize);
    let mut capture_time_s = Vec::with_capacity(n as usize);
    let mut control_time_s = Vec::with_capacity(n as usize);
    for iteration in 1..=n {
        let t0 = std::time::Instant::now();
        run.capture()?;
        let t1 = std::time::Instant::now();
        let (t_capture_ns, rgb) = run.newest_frame();
        observer.frame(&CameraFrame {
            t_capture_ns,
            width_px,
            height_px,
            rgb,
        });
        // The observer's time (a recorder's writes) is neither the camera's nor the controller's.
        let t2 = std::time::Instant::now();
        let decided = run.control();
        control_time_s.push(t2.elapsed().as_secs_f64());
        capture_time_s.push((t1 - t0).as_secs_f64());
        decided.iter().for_each(|d| observer.decision(d));
        decisions.extend(decided);
        observer.iteration(iteration);
    }
    let last = run.finish();
    last.iter().for_each(|d| observer.decision(d));
    decisions.extend(last);
    let samples: Vec<IterationSample> = decisions
        .iter()
        .map(|d| IterationSample {
            sad: d.row.sad,
            dq_mm: d.row.dq_mm,
            q_error_after_mm: (run.rest_pose_mm(&d.setpoint_after_mm, d.row.iteration)
                - spec.target_q_mm)
                .amax(),
        })
        .collect();
    let m = &scenario.config.controller.metrics;
    let final_setpoint_mm = run.setpoint_mm();
    let late_estimates = run.task().late_estimates();
    Ok(RunResult {
        late_estimates,
        future_estimates: run.task().future_estimates(),
        faults_injected: run.faults_injected(),
        method,
        spec: *spec,
        metrics: metrics::compute(&samples, m.sad_converged, m.completion_tolerance_mm),
        rows: decisions.into_iter().map(|d| d.row).collect(),
        capture_time_s,
        control_time_s,
        final_setpoint_mm,
        final_q_mm: run.rest_pose_mm(&final_setpoint_mm, n),
    })
}

/// Builds a simulator for `method` and runs one start (convenience for single runs and tests).
pub fn run_one(scenario: &Scenario, method: Method, spec: &RunSpec) -> Result<RunResult, SimError> {
    let mut sim = Lockstep::new(scenario, method)?;
    run(&mut sim, scenario, spec, |_| {})
}

/// Runs every start with `method` on `workers` threads (each with its own simulator and model).
/// Results come back in the order of `specs` and do not depend on `workers`; `progress` is
/// called after every iteration of any run.
pub fn run_many(
    scenario: &Scenario,
    method: Method,
    specs: &[RunSpec],
    workers: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<RunResult>, SimError> {
    run_many_observed(scenario, method, specs, workers, &|_| {
        Box::new(Progress(|_| progress()))
    })
}

/// [`run_many`], each run shown to the observer `observer_for` makes for it.
pub fn run_many_observed<'o>(
    scenario: &Scenario,
    method: Method,
    specs: &[RunSpec],
    workers: usize,
    observer_for: &(dyn Fn(&RunSpec) -> Box<dyn Observer + 'o> + Sync),
) -> Result<Vec<RunResult>, SimError> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let workers = workers.clamp(1, specs.len().max(1));
    let results = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                s.spawn(|| -> Result<Vec<RunResult>, SimError> {
                    let mut sim = Lockstep::new(scenario, method)?;
                    let mut out = Vec::new();
                    loop {
                        let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(spec) = specs.get(k) else {
                            return Ok(out);
                        };
                        let mut observer = observer_for(spec);
                        out.push(run_observed(&mut sim, scenario, spec, observer.as_mut())?);
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("simulation worker panicked"))
            .collect::<Vec<_>>()
    });
    let mut all = Vec::with_capacity(specs.len());
    for r in results {
        all.extend(r?);
    }
    all.sort_by_key(|r| r.spec.index);
    Ok(all)
}
