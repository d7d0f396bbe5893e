//! The lockstep simulator: one iteration renders the frame at the current configuration, runs
//! the estimator, and applies its step, `q_{k+1} = q_k + dq_k` (paper Sec. 3.2).
//!
//! [`Lockstep::step`] is pure and deterministic: simulated time is passed in, nothing is read
//! from a clock or a file. [`run`] is the thin shell that measures compute time around it.

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};

use crate::camera::PinholeCamera;
use crate::config::{Method, OcclusionConfig, Scenario};
use crate::dlbvs::{self, DlbvsError, DlbvsModel};
use crate::features::{Corners, FeatureDetector, FeatureParams, NotDetected};
use crate::ibvs::Ibvs;
use crate::kinematics::{limit_step, Tdcr, TendonMm};
use crate::metrics::{self, IterationSample, RunMetrics};
use crate::render::{apply_occluders, Light, Occluder, Renderer, Scene};
use crate::sad::sad;

/// Which estimate was applied in an iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Applied {
    Ibvs,
    Dlbvs,
    None,
}

impl Applied {
    pub fn name(self) -> &'static str {
        match self {
            Applied::Ibvs => "ibvs",
            Applied::Dlbvs => "dlbvs",
            Applied::None => "none",
        }
    }
}

/// Why the iteration applied what it applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    /// The scenario's method produced a valid estimate.
    Preferred,
    /// No valid estimate: the setpoint is held.
    Hold,
}

impl Reason {
    pub fn name(self) -> &'static str {
        match self {
            Reason::Preferred => "preferred",
            Reason::Hold => "hold",
        }
    }
}

/// One telemetry row: everything deterministic about an iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TelemetryRow {
    /// 1-based iteration number.
    pub iteration: u32,
    /// Simulated capture time of the frame.
    pub t_s: f64,
    pub frame_seq: u64,
    /// Configuration at which the frame was taken.
    pub q_mm: [f64; 2],
    /// Step applied in this iteration (zero when holding).
    pub dq_mm: [f64; 2],
    pub sad: f64,
    pub features_found: bool,
    /// RMS feature error (px) when features were found, NaN otherwise.
    pub feature_error_px: f64,
    pub applied: Applied,
    pub reason: Reason,
    /// Detail of a hold (why no estimate), empty when servoing.
    pub detail: &'static str,
}

/// Errors that prevent a simulation from starting.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Dlbvs(#[from] DlbvsError),
    #[error(
        "the target view at q* = {target_q_mm:?} mm does not show the feature block ({reason})"
    )]
    TargetFeatures {
        target_q_mm: [f64; 2],
        reason: NotDetected,
    },
}

/// Everything a lockstep run needs, with its buffers allocated once.
pub struct Lockstep {
    pub robot: Tdcr,
    pub camera: PinholeCamera,
    renderer: Renderer,
    detector: FeatureDetector,
    ibvs: Ibvs,
    light: Light,
    occlusions: Vec<OcclusionConfig>,
    method: Method,
    target_rgb: Vec<u8>,
    /// Features of the target view (None if the target view does not show the block).
    target_corners: Option<Corners>,
    dlbvs: Option<DlbvsModel>,
    dlbvs_alpha: f64,
    dlbvs_max_step_mm: f64,
    frame: Vec<u8>,
    active_occluders: Vec<Occluder>,
    q_mm: TendonMm,
    frame_seq: u64,
}

impl Lockstep {
    /// Prepares a run towards `target_q_mm`; renders and analyses the target view once.
    pub fn new(scenario: &Scenario, target_q_mm: TendonMm) -> Result<Self, SimError> {
        let cfg = &scenario.config;
        let robot = Tdcr::from_config(&cfg.robot);
        let camera = PinholeCamera::from_config(&cfg.camera);
        let scene = Scene::from_config(&cfg.scene, robot.length_mm);
        let mut renderer = Renderer::new(scene, camera);
        let mut detector = FeatureDetector::new(
            FeatureParams::from(&cfg.controller.features),
            camera.width_px,
            camera.height_px,
        );
        let light = Light::from(&cfg.scene.light);
        let mut target_rgb = vec![0; renderer.frame_len()];
        renderer.render(&robot.camera_pose(&target_q_mm), &light, &mut target_rgb);
        let target_corners = match detector.detect(&target_rgb) {
            Ok(c) => Some(c),
            Err(reason) if scenario.spec.method == Method::Ibvs => {
                return Err(SimError::TargetFeatures {
                    target_q_mm: [target_q_mm.x, target_q_mm.y],
                    reason,
                })
            }
            Err(_) => None,
        };
        let dlbvs = match scenario.spec.method {
            Method::Dlbvs => Some(DlbvsModel::load(
                &cfg.dir.join(&cfg.controller.dlbvs.model_card),
                camera.width_px,
                camera.height_px,
            )?),
            Method::Ibvs => None,
        };
        let frame = vec![0; renderer.frame_len()];
        Ok(Self {
            ibvs: Ibvs::new(&cfg.controller.ibvs, camera),
            robot,
            camera,
            renderer,
            detector,
            light,
            occlusions: scenario.spec.occlusions.clone(),
            method: scenario.spec.method,
            target_rgb,
            target_corners,
            dlbvs,
            dlbvs_alpha: cfg.controller.dlbvs.alpha,
            dlbvs_max_step_mm: cfg.controller.dlbvs.max_step_mm,
            frame,
            active_occluders: Vec::with_capacity(scenario.spec.occlusions.len()),
            q_mm: TendonMm::zeros(),
            frame_seq: 0,
        })
    }

    /// Starts (or restarts) the robot at `q_mm`.
    pub fn reset(&mut self, q_mm: TendonMm) {
        self.q_mm = self.robot.clamp_to_limits(&q_mm);
        self.frame_seq = 0;
    }

    pub fn q_mm(&self) -> TendonMm {
        self.q_mm
    }

    /// One lockstep iteration at simulated time `t_s` (iteration is 1-based).
    pub fn step(&mut self, iteration: u32, t_s: f64) -> TelemetryRow {
        let q = self.q_mm;
        self.frame_seq += 1;
        self.renderer
            .render(&self.robot.camera_pose(&q), &self.light, &mut self.frame);
        self.active_occluders.clear();
        self.active_occluders.extend(
            self.occlusions
                .iter()
                .filter(|o| (o.from_iteration..=o.to_iteration).contains(&iteration))
                .map(Occluder::from),
        );
        apply_occluders(&self.camera, &mut self.frame, &self.active_occluders);

        let sad = sad(&self.target_rgb, &self.frame);
        let detection = self.detector.detect(&self.frame);
        let features_found = detection.is_ok();
        let mut feature_error_px = f64::NAN;
        let (applied, reason, detail, dq) = match (self.method, &mut self.dlbvs) {
            (Method::Dlbvs, Some(model)) => {
                match model.estimate_error_mm(&self.target_rgb, &self.frame) {
                    Ok(Some(error_mm)) => (
                        Applied::Dlbvs,
                        Reason::Preferred,
                        "",
                        limit_step(
                            dlbvs::control_law(&error_mm, self.dlbvs_alpha),
                            self.dlbvs_max_step_mm,
                        ),
                    ),
                    Ok(None) => (
                        Applied::None,
                        Reason::Hold,
                        "dlbvs-invalid",
                        Vector2::zeros(),
                    ),
                    Err(_) => (
                        Applied::None,
                        Reason::Hold,
                        "dlbvs-failed",
                        Vector2::zeros(),
                    ),
                }
            }
            (Method::Dlbvs, None) => (
                Applied::None,
                Reason::Hold,
                "dlbvs-missing",
                Vector2::zeros(),
            ),
            (Method::Ibvs, _) => match (detection, &self.target_corners) {
                (Ok(corners), Some(target_corners)) => {
                    match self.ibvs.step(&self.robot, &q, &corners, target_corners) {
                        Ok(out) => {
                            feature_error_px = out.error_rms_px;
                            (Applied::Ibvs, Reason::Preferred, "", out.dq_mm)
                        }
                        Err(_) => (
                            Applied::None,
                            Reason::Hold,
                            "ibvs-degenerate",
                            Vector2::zeros(),
                        ),
                    }
                }
                (Err(e), _) => (Applied::None, Reason::Hold, e.code(), Vector2::zeros()),
                (Ok(_), None) => (
                    Applied::None,
                    Reason::Hold,
                    "no-target-features",
                    Vector2::zeros(),
                ),
            },
        };
        // The step never leaves the tendon limits and is never non-finite.
        let next = self.robot.clamp_to_limits(&(q + dq));
        let (next, dq) = if next.iter().all(|v| v.is_finite()) {
            (next, next - q)
        } else {
            (q, Vector2::zeros())
        };
        self.q_mm = next;
        TelemetryRow {
            iteration,
            t_s,
            frame_seq: self.frame_seq,
            q_mm: [q.x, q.y],
            dq_mm: [dq.x, dq.y],
            sad,
            features_found,
            feature_error_px,
            applied,
            reason,
            detail,
        }
    }
}

/// One start of a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSpec {
    /// Short name, used as the run's folder when a scenario has several.
    pub index: usize,
    pub start_q_mm: TendonMm,
    pub target_q_mm: TendonMm,
}

/// The runs a scenario asks for: the fixed starts, then the seeded random ones.
pub fn run_specs(scenario: &Scenario) -> Vec<RunSpec> {
    let spec = &scenario.spec;
    let target = TendonMm::from(spec.target_q_mm);
    let mut pairs: Vec<(TendonMm, TendonMm)> = spec
        .start_q_mm
        .iter()
        .map(|s| (TendonMm::from(*s), target))
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.seed);
    if let Some(r) = &spec.random_starts {
        for _ in 0..r.count {
            pairs.push((target + uniform_disk(&mut rng, r.max_radius_mm), target));
        }
    }
    if let Some(r) = &spec.random_pairs {
        for _ in 0..r.count {
            let t = uniform_disk(&mut rng, r.target_radius_mm);
            pairs.push((uniform_disk(&mut rng, r.start_radius_mm), t));
        }
    }
    pairs
        .into_iter()
        .enumerate()
        .map(|(index, (start_q_mm, target_q_mm))| RunSpec {
            index,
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
    pub spec: RunSpec,
    pub rows: Vec<TelemetryRow>,
    /// Wall-clock compute time of each iteration (not deterministic; kept out of telemetry).
    pub compute_time_s: Vec<f64>,
    pub final_q_mm: TendonMm,
    pub metrics: RunMetrics,
}

impl RunResult {
    pub fn mean_iteration_time_s(&self) -> f64 {
        if self.compute_time_s.is_empty() {
            0.0
        } else {
            self.compute_time_s.iter().sum::<f64>() / self.compute_time_s.len() as f64
        }
    }
}

/// Runs one start of a scenario to completion; `progress` is called after every iteration.
pub fn run(
    scenario: &Scenario,
    run: &RunSpec,
    mut progress: impl FnMut(u32),
) -> Result<RunResult, SimError> {
    let mut sim = Lockstep::new(scenario, run.target_q_mm)?;
    sim.reset(run.start_q_mm);
    let n = scenario.spec.iterations;
    let mut rows = Vec::with_capacity(n as usize);
    let mut compute_time_s = Vec::with_capacity(n as usize);
    let mut samples = Vec::with_capacity(n as usize);
    for iteration in 1..=n {
        let t_s = f64::from(iteration - 1) * scenario.spec.period_s;
        let started = std::time::Instant::now();
        let row = sim.step(iteration, t_s);
        compute_time_s.push(started.elapsed().as_secs_f64());
        samples.push(IterationSample {
            sad: row.sad,
            dq_mm: row.dq_mm,
            q_error_after_mm: (sim.q_mm() - run.target_q_mm).amax(),
        });
        rows.push(row);
        progress(iteration);
    }
    let m = &scenario.config.controller.metrics;
    Ok(RunResult {
        spec: *run,
        metrics: metrics::compute(&samples, m.sad_converged, m.completion_tolerance_mm),
        rows,
        compute_time_s,
        final_q_mm: sim.q_mm(),
    })
}
