//! The lockstep simulator: one iteration captures the frame at the robot's pose, runs the
//! estimators, lets the hybrid arbiter pick, and moves the setpoint, `q_{k+1} = q_k + dq_k`
//! (paper Sec. 3.2, Algorithm 1).
//!
//! [`Lockstep::step`] is pure and deterministic: simulated time is passed in, nothing is read
//! from a clock or a file. Every method goes through the same [`Arbiter`] as the real-time
//! controller: IBVS or DLBVS alone run under a single-method policy, HVS under Algorithm 1 with
//! fallback. HVS computes only the preferred estimate and the other one only when the preferred
//! one is not usable, which gives the same decision as computing both. [`run`] is the thin
//! shell that measures compute time around the steps.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::{LightChangeConfig, Method, OcclusionConfig, Scenario};
use crate::core::camera::PinholeCamera;
use crate::core::dlbvs::DlbvsError;
use crate::core::estimators::Estimators;
use crate::core::features::NotDetected;
use crate::core::hybrid::{Arbiter, ArbiterConfig, Estimate, MethodId, Policy, Reason, Rejection};
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::metrics::{self, IterationSample, RunMetrics};
use crate::core::plant::{LockstepPlant, PlantPose};
use crate::core::render::{
    add_sensor_noise, apply_occluders, light_at, Light, Occluder, Renderer, Scene,
};

/// One telemetry row: everything deterministic about an iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TelemetryRow {
    /// 1-based iteration number.
    pub iteration: u32,
    /// Simulated capture time of the frame.
    pub t_s: f64,
    pub frame_seq: u64,
    /// Commanded setpoint when the frame was taken.
    pub q_mm: [f64; 2],
    /// Where the robot really was (setpoint + impacts + actuator noise): the rendered pose.
    pub q_plant_mm: [f64; 2],
    /// Step applied in this iteration (zero when holding).
    pub dq_mm: [f64; 2],
    pub sad: f64,
    pub features_found: bool,
    /// RMS feature error (px) when IBVS ran on found features, NaN otherwise.
    pub feature_error_px: f64,
    /// Point-light intensity of the frame (lighting changes).
    pub light_intensity: f64,
    /// Whether an occluder covered part of the frame.
    pub occluded: bool,
    /// Algorithm 1's choice (or the only method).
    pub preferred: MethodId,
    /// The method whose estimate was applied; None when holding.
    pub applied: Option<MethodId>,
    pub reason: Reason,
    /// Why the preferred estimate was not used (empty when it was).
    pub detail: &'static str,
}

impl TelemetryRow {
    pub fn applied_name(&self) -> &'static str {
        self.applied.map_or("none", MethodId::name)
    }
}

/// Errors that prevent a simulation from starting.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Dlbvs(#[from] DlbvsError),
    #[error(
        "the target view at q* = {target_q_mm:?} mm does not show the feature block ({reason}); \
IBVS alone cannot servo to it"
    )]
    TargetFeatures {
        target_q_mm: [f64; 2],
        reason: NotDetected,
    },
}

/// The arbiter policy of a scenario method.
pub fn policy(method: Method) -> Policy {
    match method {
        Method::Ibvs => Policy::Only(MethodId::Ibvs),
        Method::Dlbvs => Policy::Only(MethodId::Dlbvs),
        Method::Hvs => Policy::Hybrid,
    }
}

/// The arbiter limits of `method` from the controller and robot configuration (the same in the
/// lockstep simulator and the real-time control loop).
pub fn arbiter_config(cfg: &crate::config::Config, method: Method) -> ArbiterConfig {
    let h = &cfg.controller.hybrid;
    ArbiterConfig {
        policy: policy(method),
        sad_threshold: h.sad_threshold,
        max_age_ns: (h.max_age_ms * 1e6).round() as u64,
        max_step_mm: h.max_step_mm,
        tendon_limit_mm: cfg.robot.tendon_limit_mm,
        max_consecutive_misses: h.max_consecutive_misses,
        bumpless_floor_mm: h.bumpless_floor_mm,
    }
}

/// Everything a lockstep run needs, with its buffers allocated once; reused across runs.
pub struct Lockstep {
    pub robot: Tdcr,
    pub camera: PinholeCamera,
    renderer: Renderer,
    estimators: Estimators,
    method: Method,
    arbiter: Arbiter,
    base_light: Light,
    light_changes: Vec<LightChangeConfig>,
    occlusions: Vec<OcclusionConfig>,
    active_occluders: Vec<Occluder>,
    plant: LockstepPlant,
    image_noise_sigma_dn: f64,
    image_rng: ChaCha8Rng,
    seed: u64,
    target_q_mm: TendonMm,
    frame: Vec<u8>,
    setpoint_mm: TendonMm,
    pose: PlantPose,
    light: Light,
    frame_seq: u64,
}

impl Lockstep {
    /// Builds the renderer, detector and estimators `method` needs (the DLBVS model is loaded
    /// and optimised here, once). Call [`Lockstep::reset`] before stepping.
    pub fn new(scenario: &Scenario, method: Method) -> Result<Self, SimError> {
        let cfg = &scenario.config;
        let spec = &scenario.spec;
        let robot = Tdcr::from_config(&cfg.robot);
        let camera = PinholeCamera::from_config(&cfg.camera);
        let renderer = Renderer::new(Scene::from_config(&cfg.scene, robot.length_mm), camera);
        let estimators = Estimators::new(cfg, method.uses_dlbvs())?;
        let base_light = Light::from(&cfg.scene.light);
        let frame_len = renderer.frame_len();
        Ok(Self {
            robot,
            camera,
            renderer,
            estimators,
            method,
            arbiter: Arbiter::new(arbiter_config(&scenario.config, method)),
            base_light,
            light_changes: spec.light_changes.clone(),
            occlusions: spec.occlusions.clone(),
            active_occluders: Vec::with_capacity(spec.occlusions.len()),
            plant: LockstepPlant::new(
                spec.actuator_noise_sigma_mm,
                &spec.impacts,
                cfg.robot.tendon_limit_mm,
                spec.seed,
            ),
            image_noise_sigma_dn: spec.image_noise_sigma_dn,
            image_rng: ChaCha8Rng::seed_from_u64(spec.seed),
            seed: spec.seed,
            target_q_mm: TendonMm::zeros(),
            frame: vec![0; frame_len],
            setpoint_mm: TendonMm::zeros(),
            pose: PlantPose {
                q_rest_mm: TendonMm::zeros(),
                q_mm: TendonMm::zeros(),
            },
            light: base_light,
            frame_seq: 0,
        })
    }

    pub fn method(&self) -> Method {
        self.method
    }

    /// Prepares a run: renders and analyses the target view (under the scene's light), puts the
    /// robot at the start and restarts the arbiter and the noise stream.
    pub fn reset(&mut self, run: &RunSpec) -> Result<(), SimError> {
        self.target_q_mm = run.target_q_mm;
        self.plant.reset(run_seed(self.seed, run.index));
        // Image noise has its own stream so that it does not shift the actuator noise.
        self.image_rng = ChaCha8Rng::seed_from_u64(!run_seed(self.seed, run.index));
        let target = self.estimators.target_rgb_mut();
        self.renderer.render(
            &self.robot.camera_pose(&run.target_q_mm),
            &self.base_light,
            target,
        );
        add_sensor_noise(target, self.image_noise_sigma_dn, &mut self.image_rng);
        match self.estimators.refresh_target() {
            Err(reason) if self.method == Method::Ibvs => {
                return Err(SimError::TargetFeatures {
                    target_q_mm: run.target_q_mm.into(),
                    reason,
                })
            }
            _ => {}
        }
        self.setpoint_mm = self.robot.clamp_to_limits(&run.start_q_mm);
        self.arbiter.reset();
        self.frame_seq = 0;
        Ok(())
    }

    /// The commanded setpoint.
    pub fn setpoint_mm(&self) -> TendonMm {
        self.setpoint_mm
    }

    /// Where the robot rests at `iteration` for the current setpoint (impacts, no noise).
    pub fn rest_pose_mm(&self, iteration: u32) -> TendonMm {
        self.plant.rest_pose(&self.setpoint_mm, iteration)
    }

    /// The simulated camera: the robot's pose under this iteration's disturbances, the light of
    /// the schedule, the frame rendered and occluded.
    pub fn capture(&mut self, iteration: u32) {
        self.frame_seq += 1;
        self.pose = self.plant.pose(&self.setpoint_mm, iteration);
        self.light = light_at(&self.base_light, &self.light_changes, iteration);
        self.renderer.render(
            &self.robot.camera_pose(&self.pose.q_mm),
            &self.light,
            &mut self.frame,
        );
        self.active_occluders.clear();
        self.active_occluders.extend(
            self.occlusions
                .iter()
                .filter(|o| (o.from_iteration..=o.to_iteration).contains(&iteration))
                .map(Occluder::from),
        );
        add_sensor_noise(
            &mut self.frame,
            self.image_noise_sigma_dn,
            &mut self.image_rng,
        );
        apply_occluders(&self.camera, &mut self.frame, &self.active_occluders);
    }

    fn estimate(&self, method: MethodId, sad: f64, found: bool, t_ns: u64) -> Estimate {
        Estimate {
            method,
            frame_seq: self.frame_seq,
            t_capture_ns: t_ns,
            // Lockstep: the estimators run in zero simulated time.
            t_done_ns: t_ns,
            dq_mm: [0.0; 2],
            sad,
            features_found: found,
            valid: false,
        }
    }

    /// The controller on the captured frame at simulated time `t_ns`: SAD, features, the
    /// preferred estimate (and the other one if needed), the arbiter's decision, the new setpoint.
    pub fn control(&mut self, iteration: u32, t_ns: u64) -> TelemetryRow {
        let q = self.setpoint_mm;
        let obs = self.estimators.observe(&self.frame);
        let (sad, found) = (obs.sad, obs.detection.is_ok());
        let base = self.estimate(MethodId::Dlbvs, sad, found, t_ns);
        let preferred = self.arbiter.preferred(Some(&base));
        let first = self
            .estimators
            .estimate(preferred, &q, &self.frame, &obs, base);
        let other = match (
            self.arbiter.cfg.policy,
            self.arbiter.check(Some(&first.estimate), t_ns, &q),
        ) {
            (Policy::Hybrid, Err(_)) => {
                Some(
                    self.estimators
                        .estimate(preferred.other(), &q, &self.frame, &obs, base),
                )
            }
            _ => None,
        };
        let (ibvs, dlbvs) = match preferred {
            MethodId::Ibvs => (Some(&first), other.as_ref()),
            MethodId::Dlbvs => (other.as_ref(), Some(&first)),
        };
        let decision = self.arbiter.decide(
            t_ns,
            &q,
            ibvs.map(|c| &c.estimate),
            dlbvs.map(|c| &c.estimate),
        );
        let detail = match decision.preferred_rejection {
            None if decision.step_scale < 1.0 => "bumpless",
            None => "",
            Some(Rejection::Invalid) => first.detail,
            Some(r) => r.name(),
        };
        self.setpoint_mm = decision.q_mm;
        let dq = decision.q_mm - q;
        TelemetryRow {
            iteration,
            t_s: t_ns as f64 * 1e-9,
            frame_seq: self.frame_seq,
            q_mm: q.into(),
            q_plant_mm: self.pose.q_mm.into(),
            dq_mm: dq.into(),
            sad,
            features_found: found,
            feature_error_px: ibvs.map_or(f64::NAN, |c| c.feature_error_px),
            light_intensity: self.light.intensity,
            occluded: !self.active_occluders.is_empty(),
            preferred: decision.preferred,
            applied: decision.applied.map(|e| e.method),
            reason: decision.reason,
            detail,
        }
    }

    /// One lockstep iteration (capture, then control) at simulated time `t_ns`.
    pub fn step(&mut self, iteration: u32, t_ns: u64) -> TelemetryRow {
        self.capture(iteration);
        self.control(iteration, t_ns)
    }
}

/// The noise seed of one run: the scenario seed and the run index, the same for every method so
/// methods are compared under the same disturbances.
fn run_seed(seed: u64, index: usize) -> u64 {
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

/// A finished run: deterministic telemetry, measured compute times, metrics.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub method: Method,
    pub spec: RunSpec,
    pub rows: Vec<TelemetryRow>,
    /// Wall-clock time of the simulated camera (render) per iteration (not deterministic).
    pub capture_time_s: Vec<f64>,
    /// Wall-clock time of the controller (SAD, features, estimators, arbiter) per iteration.
    pub control_time_s: Vec<f64>,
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
    mut progress: impl FnMut(u32),
) -> Result<RunResult, SimError> {
    sim.reset(spec)?;
    let n = scenario.spec.iterations;
    let period_ns = (scenario.spec.period_s * 1e9).round() as u64;
    let mut rows = Vec::with_capacity(n as usize);
    let mut capture_time_s = Vec::with_capacity(n as usize);
    let mut control_time_s = Vec::with_capacity(n as usize);
    let mut samples = Vec::with_capacity(n as usize);
    for iteration in 1..=n {
        let t_ns = u64::from(iteration - 1) * period_ns;
        let t0 = std::time::Instant::now();
        sim.capture(iteration);
        let t1 = std::time::Instant::now();
        let row = sim.control(iteration, t_ns);
        control_time_s.push(t1.elapsed().as_secs_f64());
        capture_time_s.push((t1 - t0).as_secs_f64());
        samples.push(IterationSample {
            sad: row.sad,
            dq_mm: row.dq_mm,
            q_error_after_mm: (sim.rest_pose_mm(iteration) - spec.target_q_mm).amax(),
        });
        rows.push(row);
        progress(iteration);
    }
    let m = &scenario.config.controller.metrics;
    Ok(RunResult {
        method: sim.method(),
        spec: *spec,
        metrics: metrics::compute(&samples, m.sad_converged, m.completion_tolerance_mm),
        rows,
        capture_time_s,
        control_time_s,
        final_setpoint_mm: sim.setpoint_mm(),
        final_q_mm: sim.rest_pose_mm(n),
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
                        out.push(run(&mut sim, scenario, spec, |_| progress())?);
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
