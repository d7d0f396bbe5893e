//! The lockstep simulator: one iteration captures the frame at the robot's pose, runs the
//! estimators, and lets the same control task as `hvs control` ([`ControlTask`]) decide and
//! move the setpoint, `q_{k+1} = q_k + dq_k` (paper Sec. 3.2, Algorithm 1).
//!
//! Time is simulated and passed in; nothing is read from a clock or a file. Frame k is captured
//! at `t_k = (k - 1) period` at the task's interpolated command; its estimates reach the task at
//! `t_k` plus each estimator's modelled latency (zero by default, `latency_ms` in the scenario);
//! the task cycles at its control rate from `t_k` until the next frame, so its deadline, fallback,
//! miss and safe-stop rules decide exactly as in the runtime, and a scenario with latencies
//! exercises them deterministically. HVS computes the preferred estimate, and the other one only
//! when the preferred one is unusable or modelled late, which gives the same decisions as
//! computing both.

use std::borrow::Cow;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::{ms_to_ns, period_ns, Method, OcclusionConfig, Scenario};
use crate::core::control::{ControlTask, ControlTiming, Decided};
use crate::core::estimators::{Computed, Estimators};
use crate::core::features::NotDetected;
use crate::core::frame_faults::{FrameFaults, PlannedFault};
use crate::core::hybrid::{ArbiterConfig, Estimate, MethodId, Policy, Rejection};
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::lens::LensCamera;
use crate::core::plant::{Impact, LockstepPlant};
use crate::core::render::{
    add_sensor_noise, appearance::Appearance, apply_occluders, light_at, Light, LightSwitch,
    Occluder, Renderer,
};
use crate::core::telemetry::DecisionRow;
use crate::io::model::{load_estimators, ModelError};
use crate::sim::runs::{run_seed, RunSpec};

/// The lockstep camera's one capture run.
const SIM_EPOCH: u64 = 1;
/// Mixed into a run's seed for its frame faults' stream.
const FRAME_FAULT_STREAM: u64 = 0x6661_756c_7473;

/// A decision of the simulated control task: its telemetry and the setpoint it left.
#[derive(Debug, Clone, PartialEq)]
pub struct SimDecision {
    pub row: DecisionRow,
    pub setpoint_after_mm: TendonMm,
    /// The control cycle that took it (simulated time).
    pub t_decision_ns: u64,
}

/// Errors that prevent a simulation from starting.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Mjpeg(#[from] crate::sim::mjpeg::MjpegCameraError),
    #[error(
        "the target view at q* = {target_q_mm:?} mm does not show the feature block; IBVS alone \
         cannot servo to it"
    )]
    TargetFeatures {
        target_q_mm: [f64; 2],
        #[source]
        reason: NotDetected,
    },
}

/// The simulated clock of a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimTiming {
    /// Between two frames (the scenario's `period_s`).
    pub frame_period_ns: u64,
    /// Between two cycles of the control task.
    pub control_period_ns: u64,
    pub deadline_ns: u64,
    /// Modelled compute latency of IBVS and DLBVS.
    pub latency_ns: [u64; 2],
}

impl SimTiming {
    pub fn of(scenario: &Scenario) -> Self {
        let s = &scenario.spec;
        Self {
            frame_period_ns: (s.period_s * 1e9).round() as u64,
            control_period_ns: period_ns(s.control_rate_hz).max(1),
            deadline_ns: ms_to_ns(s.estimate_deadline_ms),
            latency_ns: [ms_to_ns(s.latency_ms.ibvs), ms_to_ns(s.latency_ms.dlbvs)],
        }
    }

    fn latency(&self, m: MethodId) -> u64 {
        self.latency_ns[m.slot()]
    }
}

/// The disturbances of a scenario, by iteration.
#[derive(Debug)]
struct Disturbances {
    base_light: Light,
    light_switches: Vec<LightSwitch>,
    occlusions: Vec<OcclusionConfig>,
    image_noise_sigma_dn: f64,
    appearance: Appearance,
    /// The appearance's blur buffer.
    scratch: Vec<f32>,
    /// A camera streaming MJPEG (the scenario's `jpeg_quality`).
    mjpeg: Option<crate::sim::mjpeg::MjpegCamera>,
}

/// Everything a lockstep run needs, with its buffers allocated once; reused across runs.
pub struct Lockstep {
    pub robot: Tdcr,
    pub camera: LensCamera,
    renderer: Renderer,
    estimators: Estimators,
    method: Method,
    arbiter: ArbiterConfig,
    timing: SimTiming,
    disturbances: Disturbances,
    impacts: Vec<Impact>,
    actuator_noise_sigma_mm: f64,
    frame_faults: Vec<PlannedFault>,
    seed: u64,
    frame: Vec<u8>,
}

impl Lockstep {
    /// Builds the renderer, detector and estimators `method` needs (the DLBVS model is loaded
    /// and optimised here, once). Each run starts with [`Lockstep::start`].
    pub fn new(scenario: &Scenario, method: Method) -> Result<Self, SimError> {
        let cfg = &scenario.config;
        let spec = &scenario.spec;
        let renderer = cfg.renderer();
        let frame = vec![0; renderer.frame_len()];
        let camera = cfg.camera.lens();
        Ok(Self {
            robot: Tdcr::from(&cfg.robot),
            camera,
            renderer,
            estimators: load_estimators(cfg, method.uses_dlbvs())?,
            method,
            arbiter: cfg.arbiter_config(method),
            timing: SimTiming::of(scenario),
            disturbances: Disturbances {
                base_light: cfg.light(),
                light_switches: spec.light_changes.iter().map(LightSwitch::from).collect(),
                occlusions: spec.occlusions.clone(),
                image_noise_sigma_dn: spec.image_noise_sigma_dn,
                appearance: spec.appearance,
                scratch: Vec::new(),
                mjpeg: match spec.jpeg_quality {
                    Some(q) => Some(crate::sim::mjpeg::MjpegCamera::new(
                        (camera.width_px, camera.height_px),
                        q,
                    )?),
                    None => None,
                },
            },
            impacts: spec.impacts.iter().map(Impact::from).collect(),
            actuator_noise_sigma_mm: spec.actuator_noise_sigma_mm,
            frame_faults: spec.frame_faults.iter().map(PlannedFault::from).collect(),
            seed: spec.seed,
            frame,
        })
    }

    pub fn method(&self) -> Method {
        self.method
    }

    pub fn timing(&self) -> SimTiming {
        self.timing
    }

    /// Starts a run: renders and analyses the target view (under the scene's light), puts the
    /// robot at the start and starts a new control task and noise stream.
    pub fn start(&mut self, run: &RunSpec) -> Result<LockstepRun<'_>, SimError> {
        let seed = run_seed(self.seed, run.index);
        // Image noise has its own stream so that it does not shift the actuator noise.
        let mut image_rng = ChaCha8Rng::seed_from_u64(!seed);
        let (renderer, robot, d) = (&mut self.renderer, &self.robot, &mut self.disturbances);
        let width_px = self.camera.width_px as usize;
        let mut jpeg = Ok(());
        let target = self.estimators.set_target(|rgb| {
            renderer.render(&robot.camera_pose(&run.target_q_mm), &d.base_light, rgb);
            d.appearance.apply(rgb, width_px, &mut d.scratch);
            add_sensor_noise(rgb, d.image_noise_sigma_dn, &mut image_rng);
            if let Some(m) = d.mjpeg.as_mut() {
                jpeg = m.round_trip(rgb);
            }
        });
        jpeg?;
        if let Err(reason) = target {
            if self.method == Method::Ibvs {
                return Err(SimError::TargetFeatures {
                    target_q_mm: run.target_q_mm.into(),
                    reason,
                });
            }
        }
        let plant = LockstepPlant::new(
            self.actuator_noise_sigma_mm,
            &self.impacts,
            self.robot.tendon_limit_mm,
            seed,
        );
        let task_timing = ControlTiming {
            frame_period_ns: self.timing.frame_period_ns,
            deadline_ns: self.timing.deadline_ns,
        };
        let start = self.robot.clamp_to_limits(&run.start_q_mm);
        Ok(LockstepRun {
            task: ControlTask::new(self.arbiter, task_timing, start),
            plant,
            image_rng,
            frame_seq: 0,
            frames: Vec::new(),
            newest_frame: FrameRecord::none(),
            pending: Vec::new(),
            next_tick_ns: 0,
            // Its own stream, so that a plan does not shift the noise.
            faults: FrameFaults::new(&self.frame_faults, seed ^ FRAME_FAULT_STREAM),
            sim: self,
        })
    }
}

/// What the simulator knows of a captured frame until the control task has decided it.
#[derive(Debug, Clone, Copy)]
struct FrameRecord {
    iteration: u32,
    t_ns: u64,
    q_plant_mm: TendonMm,
    q_rest_mm: TendonMm,
    light_intensity: f64,
    occluded: bool,
    sad: f64,
    features_found: bool,
    feature_error_px: f64,
    /// Why each method's estimate of the frame was invalid (empty if valid or not computed).
    detail: [&'static str; 2],
    /// The fault plan's faults that hit the frame (bit k: its fault k).
    faults: u16,
}

impl FrameRecord {
    fn none() -> Self {
        Self {
            iteration: 0,
            t_ns: 0,
            q_plant_mm: TendonMm::zeros(),
            q_rest_mm: TendonMm::zeros(),
            light_intensity: f64::NAN,
            occluded: false,
            sad: f64::NAN,
            features_found: false,
            feature_error_px: f64::NAN,
            detail: [""; 2],
            faults: 0,
        }
    }
}

/// An estimate on its way to the control task.
#[derive(Debug, Clone, Copy)]
struct Pending {
    arrives_ns: u64,
    estimate: Estimate,
}

/// One run in progress: the control task, the plant's noise and the frames in flight.
pub struct LockstepRun<'a> {
    sim: &'a mut Lockstep,
    task: ControlTask,
    plant: LockstepPlant,
    image_rng: ChaCha8Rng,
    frame_seq: u64,
    frames: Vec<FrameRecord>,
    /// The last frame captured (decided or not).
    newest_frame: FrameRecord,
    pending: Vec<Pending>,
    /// The control task's next cycle.
    next_tick_ns: u64,
    /// The scenario's frame faults (a fault plan), seeded per run.
    faults: FrameFaults,
}

impl LockstepRun<'_> {
    /// The setpoint the control task's decisions lead to.
    pub fn setpoint_mm(&self) -> TendonMm {
        self.task.setpoint_mm()
    }

    /// The control task (its arbiter's counts, late estimates).
    pub fn task(&self) -> &ControlTask {
        &self.task
    }

    /// Frames the fault plan's faults hit so far (summed over its faults).
    pub fn faults_injected(&self) -> u64 {
        self.faults.injected().iter().sum()
    }

    /// Where the robot rests at `iteration` for `setpoint_mm` (impacts, no noise).
    pub fn rest_pose_mm(&self, setpoint_mm: &TendonMm, iteration: u32) -> TendonMm {
        self.plant.rest_pose(setpoint_mm, iteration)
    }

    /// Frames captured so far.
    pub fn frames(&self) -> u64 {
        self.frame_seq
    }

    /// The newest frame as the camera took it (RGB8 of the camera's size) and its simulated
    /// capture time.
    pub fn newest_frame(&self) -> (u64, &[u8]) {
        (self.newest_frame.t_ns, &self.sim.frame)
    }

    /// The simulated camera takes the next frame at its capture time: the robot's pose at the
    /// task's command under this iteration's disturbances, rendered, noised and occluded.
    pub fn capture(&mut self) -> Result<(), SimError> {
        self.frame_seq += 1;
        let iteration = self.frame_seq as u32;
        let t_ns = (self.frame_seq - 1) * self.sim.timing.frame_period_ns;
        let pose = self.plant.pose(&self.task.command_at(t_ns), iteration);
        let sim = &mut *self.sim;
        let d = &mut sim.disturbances;
        let light = light_at(&d.base_light, &d.light_switches, iteration);
        let camera_pose = sim.robot.camera_pose(&pose.q_mm);
        sim.renderer.render(&camera_pose, &light, &mut sim.frame);
        let width_px = sim.camera.width_px as usize;
        d.appearance.apply(&mut sim.frame, width_px, &mut d.scratch);
        add_sensor_noise(&mut sim.frame, d.image_noise_sigma_dn, &mut self.image_rng);
        let mut occluded = false;
        for o in &d.occlusions {
            if (o.from_iteration..=o.to_iteration).contains(&iteration) {
                apply_occluders(&sim.camera, &mut sim.frame, &[Occluder::from(o)]);
                occluded = true;
            }
        }
        if let Some(m) = d.mjpeg.as_mut() {
            m.round_trip(&mut sim.frame)?;
        }
        self.newest_frame = FrameRecord {
            iteration,
            t_ns,
            q_plant_mm: pose.q_mm,
            q_rest_mm: pose.q_rest_mm,
            light_intensity: light.intensity,
            occluded,
            sad: f64::NAN,
            features_found: false,
            feature_error_px: f64::NAN,
            detail: [""; 2],
            faults: 0,
        };
        self.frames.push(self.newest_frame);
        Ok(())
    }

    /// The controller on the newest frame: SAD, features, the preferred estimate (and the other
    /// one if needed) sent on their way, then the control task's cycles until the next frame is
    /// due. Returns the telemetry of the decisions taken (one per frame unless estimates are
    /// modelled late).
    pub fn control(&mut self) -> Vec<SimDecision> {
        self.estimate_frame();
        let next_frame_ns = self.frame_seq * self.sim.timing.frame_period_ns;
        let rows = self.run_task_until(next_frame_ns);
        // The camera triggers the control clock: its cycles restart at each capture.
        self.next_tick_ns = next_frame_ns;
        rows
    }

    /// After the last frame: the control task runs until every frame is decided and every
    /// estimate delivered (at most the last frame's deadline or its latest estimate). Returns the
    /// telemetry of those decisions.
    pub fn finish(&mut self) -> Vec<SimDecision> {
        let t_last = self.frames.last().map_or(0, |f| f.t_ns);
        // One control period more: the cycle that notices the last deadline or arrival.
        let wait = self.sim.timing.deadline_ns.max(self.latest_arrival(t_last));
        let end = t_last + wait + self.sim.timing.control_period_ns;
        let mut rows = Vec::new();
        while (!self.frames.is_empty() || !self.pending.is_empty()) && self.next_tick_ns < end {
            let until = self.next_tick_ns + 1;
            rows.extend(self.run_task_until(until));
        }
        rows
    }

    fn latest_arrival(&self, t_ns: u64) -> u64 {
        self.pending
            .iter()
            .map(|p| p.arrives_ns.saturating_sub(t_ns))
            .max()
            .unwrap_or(0)
    }

    fn estimate_frame(&mut self) {
        let sim = &mut *self.sim;
        let Some(record) = self
            .frames
            .last_mut()
            .filter(|f| u64::from(f.iteration) == self.frame_seq)
        else {
            return; // control() without a new capture: nothing to estimate.
        };
        self.faults.begin_frame(record.iteration);
        record.faults = self.faults.hits();
        self.newest_frame.faults = record.faults;
        let q = self.task.command_at(record.t_ns);
        let obs = sim.estimators.observe(&sim.frame);
        record.sad = obs.sad;
        record.features_found = obs.detection.is_ok();
        let base = Estimate {
            method: MethodId::Dlbvs,
            epoch: SIM_EPOCH,
            frame_seq: self.frame_seq,
            t_capture_ns: record.t_ns,
            // No process hop in the lockstep loop: the frame is "published" as it is taken.
            t_published_ns: record.t_ns,
            t_received_ns: record.t_ns,
            t_done_ns: record.t_ns,
            unit_step_mm: [0.0; 2],
            dq_mm: [0.0; 2],
            sad: obs.sad,
            features_found: record.features_found,
            valid: false,
        };
        let preferred = self.task.arbiter().preferred(Some(&base));
        let mut send = |m: MethodId, record: &mut FrameRecord| -> Computed {
            let done = record.t_ns + sim.timing.latency(m);
            let base = Estimate {
                t_done_ns: done,
                ..base
            };
            let c = sim.estimators.estimate(m, &q, &sim.frame, &obs, base);
            record.detail[m.slot()] = c.detail;
            if m == MethodId::Ibvs {
                record.feature_error_px = c.feature_error_px;
            }
            for (arrives_ns, estimate) in self.faults.apply(done, c.estimate) {
                self.pending.push(Pending {
                    arrives_ns,
                    estimate,
                });
            }
            c
        };
        let first = send(preferred, record);
        let modelled_late = sim.timing.latency_ns.iter().any(|&l| l > 0);
        let unusable = self
            .task
            .arbiter()
            .check(Some(&first.estimate), record.t_ns, &self.task.setpoint_mm())
            .is_err();
        if self.task.arbiter().cfg.policy == Policy::Hybrid && (unusable || modelled_late) {
            send(preferred.other(), record);
        }
    }

    /// Cycles the control task at its rate from the next tick up to (not including) `until_ns`;
    /// estimates are offered in the first cycle at or after their arrival.
    fn run_task_until(&mut self, until_ns: u64) -> Vec<SimDecision> {
        let mut rows = Vec::new();
        while self.next_tick_ns < until_ns {
            let now = self.next_tick_ns;
            self.pending.sort_by_key(|p| p.arrives_ns);
            let due = self.pending.partition_point(|p| p.arrives_ns <= now);
            for p in self.pending.drain(..due) {
                self.task.offer(p.estimate, now);
            }
            if let Some(decided) = self.task.cycle(now).decided {
                rows.push(SimDecision {
                    row: self.row(&decided, now),
                    setpoint_after_mm: decided.decision.q_mm,
                    t_decision_ns: now,
                });
            }
            self.next_tick_ns = now + self.sim.timing.control_period_ns;
        }
        rows
    }

    /// The telemetry of one decision, from the record of the frame it decided.
    fn row(&mut self, decided: &Decided, now_ns: u64) -> DecisionRow {
        let d = &decided.decision;
        // The frame by its capture time (its sequence number may be a faulted one).
        let frame = decided.frame.and_then(|key| {
            let k = self
                .frames
                .iter()
                .position(|f| f.t_ns == key.t_capture_ns)?;
            // Frames up to the decided one are done with (older ones can no longer be decided).
            self.frames.drain(..=k).next_back()
        });
        let f = frame.unwrap_or_else(|| FrameRecord {
            t_ns: now_ns,
            q_plant_mm: self.task.command_at(now_ns),
            q_rest_mm: self.task.command_at(now_ns),
            sad: f64::NAN,
            features_found: false,
            feature_error_px: f64::NAN,
            detail: [""; 2],
            ..self.newest_frame
        });
        let detail = match d.preferred_rejection {
            None if d.step_scale < 1.0 => "bumpless",
            None => "",
            Some(Rejection::Invalid) => f.detail[d.preferred.slot()],
            Some(r) => r.name(),
        };
        DecisionRow {
            iteration: f.iteration,
            t_s: f.t_ns as f64 * 1e-9,
            frame_seq: decided.frame_seq.unwrap_or(0),
            q_mm: decided.setpoint_before_mm.into(),
            q_plant_mm: f.q_plant_mm.into(),
            q_rest_mm: f.q_rest_mm.into(),
            dq_mm: (d.q_mm - decided.setpoint_before_mm).into(),
            sad: f.sad,
            features_found: f.features_found,
            feature_error_px: f.feature_error_px,
            light_intensity: f.light_intensity,
            occluded: f.occluded,
            preferred: d.preferred,
            applied: d.applied.map(|e| e.method),
            reason: d.reason,
            detail: Cow::Borrowed(detail),
            faults: f.faults,
            noise_sigma_mm: d.bands.sigma_mm,
            band_factor: d.bands.factor,
            ..DecisionRow::default()
        }
    }
}
