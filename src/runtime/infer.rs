//! `hvs infer --method ibvs|dlbvs`: one estimator process. For every new frame, read in place
//! from shared memory, the method's estimate (with the frame's SAD and feature flag for
//! Algorithm 1) is published on `estimate-<method>`.

use std::path::Path;

use super::fault_log::{planned_faults, write_through, FaultLog, FaultLogFile};
use super::ports::{topic, EstimateMsg, Frame};
use super::rt;
use super::runner;
use super::task::{Clock, Monotonic, Task};
use super::{RuntimeError, RuntimeSetup, WAKEUP_TIMEOUT};
use crate::core::estimators::Estimators;
use crate::core::frame_faults::FrameFaults;
use crate::core::frozen_frame::FrozenFrameDetector;
use crate::core::hybrid::{Estimate, FrameKey, MethodId};
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::io::model::load_estimators;

/// The estimators of `method` with the target view at rt.toml's q* rendered once.
fn estimators(rt_cfg: &RuntimeSetup, method: MethodId) -> Result<Estimators, RuntimeError> {
    let cfg = &rt_cfg.config;
    let robot = Tdcr::from(&cfg.robot);
    let mut renderer = cfg.renderer();
    let mut est = load_estimators(cfg, method == MethodId::Dlbvs)?;
    let target_q = TendonMm::from(rt_cfg.rt.target_q_mm);
    let light = cfg.light();
    let target = est.set_target(|rgb| renderer.render(&robot.camera_pose(&target_q), &light, rgb));
    match target {
        Err(reason) if method == MethodId::Ibvs => Err(RuntimeError::TargetFeatures {
            file: rt_cfg.file.clone(),
            target_q_mm: rt_cfg.rt.target_q_mm,
            reason,
        }),
        _ => Ok(est),
    }
}

/// Why an estimator passed over a frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Refused {
    /// Not newer than the last one (repeated or reordered).
    pub stale: u64,
    pub wrong_size: u64,
    /// Its pose is not finite or beyond the limits.
    pub implausible: u64,
    /// The same pixels while the robot moved (a frozen camera).
    pub frozen: u64,
    /// Stamped after this process's own clock (CLOCK_MONOTONIC, shared by the processes).
    pub future: u64,
}

/// What `hvs infer` did: estimates published, frames refused, faults injected.
#[derive(Debug, Clone)]
pub struct InferReport {
    pub estimates: u64,
    pub log: FaultLog,
}

/// One estimator as a task: each frame (read in place) gives an estimate to publish, or none
/// when the frame is refused. Frames stamped in the future, not newer than the last, wrongly
/// sized, at an implausible pose or frozen (rt.toml's `frozen_frame_motion_mm`) are refused and
/// counted; rt.toml's estimate faults (fault plans) hit the estimates it gives.
pub struct InferTask {
    method: MethodId,
    robot: Tdcr,
    est: Estimators,
    frozen: Option<FrozenFrameDetector>,
    faults: Option<(FrameFaults, Vec<&'static str>)>,
    last: FrameKey,
    pub refused: Refused,
    pub estimates: u64,
    log: FaultLog,
}

impl InferTask {
    /// The estimators of `method` with the target view at rt.toml's q* rendered once.
    pub fn new(rt_cfg: &RuntimeSetup, method: MethodId) -> Result<Self, RuntimeError> {
        let est = estimators(rt_cfg, method)?;
        Ok(Self {
            method,
            robot: Tdcr::from(&rt_cfg.config.robot),
            frozen: rt_cfg
                .rt
                .frozen_frame_motion_mm
                .map(|m| FrozenFrameDetector::new(est.target_rgb().len(), m)),
            est,
            faults: planned_faults(&rt_cfg.rt, false),
            last: FrameKey::default(),
            refused: Refused::default(),
            estimates: 0,
            log: FaultLog::new(&format!("infer-{}", method.name())),
        })
    }

    /// The counter of why `frame` is refused at `now_ns`, if it is. Ordered by capture run and
    /// time: a new run starts fresh (see `FrameKey`).
    fn refusal(&mut self, frame: &Frame, now_ns: u64) -> Option<&mut u64> {
        let rgb = frame.rgb();
        let r = &mut self.refused;
        if frame.t_capture_ns > now_ns {
            Some(&mut r.future)
        } else if frame.key() <= self.last {
            Some(&mut r.stale)
        } else if rgb.len() != self.est.target_rgb().len() {
            Some(&mut r.wrong_size)
        } else if !self.robot.within_limits(&TendonMm::from(frame.q_mm)) {
            Some(&mut r.implausible)
        } else if self
            .frozen
            .as_mut()
            .is_some_and(|d| d.is_frozen(rgb, frame.q_mm))
        {
            Some(&mut r.frozen)
        } else {
            None
        }
    }

    /// The estimates refused and the faults injected so far (what the fault log's file is
    /// rewritten on).
    pub fn fault_count(&self) -> u64 {
        let r = &self.refused;
        let injected: u64 = (self.faults.iter()).flat_map(|(f, _)| f.injected()).sum();
        injected + r.stale + r.wrong_size + r.implausible + r.frozen + r.future
    }

    /// The log so far: what was injected, what was refused.
    pub fn fault_log(&self) -> FaultLog {
        let mut log = self.log.clone();
        if let Some((f, names)) = &self.faults {
            log.add_injected(f, names);
        }
        let r = self.refused;
        log.detect("stale_frames", r.stale);
        log.detect("wrong_size_frames", r.wrong_size);
        log.detect("implausible_frames", r.implausible);
        log.detect("frozen_frames", r.frozen);
        log.detect("future_dated_frames", r.future);
        log
    }

    /// What the estimator did.
    pub fn report(self) -> InferReport {
        if self.refused.frozen > 0 {
            tracing::warn!(
                "infer {}: refused {} frozen frame(s)",
                self.method.name(),
                self.refused.frozen
            );
        }
        InferReport {
            estimates: self.estimates,
            log: self.fault_log(),
        }
    }
}

impl Task for InferTask {
    /// The newest frame, read in place from shared memory.
    type Input<'i> = &'i Frame;
    /// Its estimate, or None when the frame was refused.
    type Output = Option<EstimateMsg>;

    fn process(&mut self, clock: &impl Clock, frame: &Frame) -> Option<EstimateMsg> {
        let t_received_ns = clock.now_ns();
        if let Some(n) = self.refusal(frame, clock.now_ns()) {
            *n += 1;
            return None;
        }
        self.last = frame.key();
        let rgb = frame.rgb();
        let obs = self.est.observe(rgb);
        let base = Estimate {
            method: self.method,
            epoch: frame.epoch,
            frame_seq: frame.seq,
            t_capture_ns: frame.t_capture_ns,
            t_published_ns: frame.t_published_ns,
            t_received_ns,
            t_done_ns: 0,
            unit_step_mm: [0.0; 2],
            dq_mm: [0.0; 2],
            sad: obs.sad,
            features_found: obs.detection.is_ok(),
            valid: false,
        };
        let q = TendonMm::from(frame.q_mm);
        let mut e = self.est.estimate(self.method, &q, rgb, &obs, base).estimate;
        e.t_done_ns = clock.now_ns();
        self.estimates += 1;
        if let Some((f, names)) = self.faults.as_mut() {
            // A fault plan's estimate faults (non-finite, absurd) hit this estimate.
            let count = self.estimates;
            f.begin_frame(u32::try_from(count).unwrap_or(u32::MAX));
            self.log.note_hits(f, names, count, clock.now_ns());
            e = f.apply(0, e).first().map_or(e, |(_, e)| *e);
        }
        Some(EstimateMsg::from(&e))
    }
}

/// Runs the estimator for `max_estimates` (or until SIGINT/SIGTERM), woken by each frame; its
/// faults and refusals written through to `fault_log` (if given).
pub fn infer(
    rt_cfg: &RuntimeSetup,
    method: MethodId,
    max_estimates: Option<u64>,
    fault_log: Option<&Path>,
) -> Result<InferReport, RuntimeError> {
    let mut log_file = FaultLogFile::at(fault_log);
    let mut task = InferTask::new(rt_cfg, method)?;
    let status = rt::setup(&rt_cfg.rt.infer);
    super::log_rt_status(&format!("infer {}", method.name()), &status);
    let (ports, _) = rt_cfg.join()?;
    let frames = ports.subscriber(topic::FRAMES)?;
    let publ = ports.publisher(topic::estimate(method))?;
    let wakeup = ports.listener(topic::FRAMES)?;
    runner::on_samples(&frames, &wakeup, WAKEUP_TIMEOUT, max_estimates, |sample| {
        let estimate = task.process(&Monotonic, sample.payload());
        write_through(&mut log_file, task.fault_count(), || task.fault_log());
        let Some(e) = estimate else {
            return Ok(false);
        };
        publ.send(e)?;
        Ok::<_, RuntimeError>(true)
    })?;
    let report = task.report();
    if let Some(f) = log_file.as_mut() {
        f.write(&report.log)?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::task::SimClock;

    const MS: u64 = 1_000_000;

    fn rt_cfg() -> RuntimeSetup {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config");
        RuntimeSetup::load(&dir.join("rt.toml")).expect("rt.toml loads")
    }

    /// A frame of `seq` captured at `t_capture_ns`, showing the view at `q_mm`.
    fn frame(cfg: &RuntimeSetup, seq: u64, t_capture_ns: u64, q_mm: [f64; 2]) -> Box<Frame> {
        // SAFETY: every field of Frame is an integer, a float or a byte array: all zeros is a
        // valid value of each.
        let mut f = unsafe { Box::<Frame>::new_zeroed().assume_init() };
        let robot = Tdcr::from(&cfg.config.robot);
        let mut renderer = cfg.config.renderer();
        let n = renderer.frame_len();
        let pose = robot.camera_pose(&TendonMm::from(q_mm));
        renderer.render(&pose, &cfg.config.light(), &mut f.pixels[..n]);
        (f.epoch, f.seq, f.t_capture_ns, f.t_published_ns) = (1, seq, t_capture_ns, t_capture_ns);
        (f.width_px, f.height_px) = (cfg.config.camera.width_px, cfg.config.camera.height_px);
        f.q_mm = q_mm;
        f
    }

    #[test]
    fn an_estimate_carries_its_frame_and_the_clock_and_bad_frames_are_refused_and_counted() {
        let cfg = rt_cfg();
        let mut task = InferTask::new(&cfg, MethodId::Ibvs).unwrap();
        let clock = SimClock::ticking(100 * MS, MS);
        let near = [cfg.rt.target_q_mm[0] + 0.4, cfg.rt.target_q_mm[1] - 0.3];
        let first = frame(&cfg, 1, 90 * MS, near);
        let e = task.process(&clock, &first).expect("an estimate");
        assert_eq!((e.epoch, e.frame_seq, e.t_capture_ns), (1, 1, 90 * MS));
        // Received at the clock's first reading, done at a later one.
        assert_eq!(e.t_received_ns, 100 * MS);
        assert!(e.t_done_ns > e.t_received_ns);
        assert!(e.features_found != 0 && e.valid != 0, "{e:?}");
        // IBVS steps towards the target: against the offset on both tendons.
        assert!(e.dq_mm[0] < 0.0 && e.dq_mm[1] > 0.0, "{:?}", e.dq_mm);
        // The same frame again: stale.
        assert!(task.process(&clock, &first).is_none());
        // Stamped after the estimator's clock: future-dated.
        assert!(task
            .process(&clock, &frame(&cfg, 2, 900 * MS, near))
            .is_none());
        // A pose beyond the tendon limits: implausible.
        let wild = [2.0 * cfg.config.robot.tendon_limit_mm, 0.0];
        assert!(task
            .process(&clock, &frame(&cfg, 3, 101 * MS, wild))
            .is_none());
        // Another size than the target view: wrongly sized.
        let mut small = frame(&cfg, 4, 101 * MS, near);
        small.width_px /= 2;
        assert!(task.process(&clock, &small).is_none());
        // A newer good frame is estimated again.
        assert!(task
            .process(&clock, &frame(&cfg, 5, 102 * MS, near))
            .is_some());
        assert_eq!(task.estimates, 2);
        let log = task.report().log;
        for what in [
            "stale_frames",
            "future_dated_frames",
            "implausible_frames",
            "wrong_size_frames",
        ] {
            assert_eq!(log.detected[what], 1, "{what}");
        }
    }

    #[test]
    fn a_frozen_camera_is_refused_once_the_robot_has_moved() {
        let mut cfg = rt_cfg();
        cfg.rt.frozen_frame_motion_mm = Some(0.5);
        let mut task = InferTask::new(&cfg, MethodId::Ibvs).unwrap();
        let clock = SimClock::ticking(1_000 * MS, MS);
        let q = [cfg.rt.target_q_mm[0] + 0.4, cfg.rt.target_q_mm[1] - 0.3];
        let seen = frame(&cfg, 1, 990 * MS, q);
        assert!(task.process(&clock, &seen).is_some());
        // The same pixels with a fresh stamp while the robot stands still: a still robot.
        let mut again = frame(&cfg, 2, 991 * MS, q);
        again.pixels = seen.pixels;
        assert!(task.process(&clock, &again).is_some());
        // The same pixels once the robot moved 1 mm: frozen.
        let mut frozen = frame(&cfg, 3, 992 * MS, q);
        frozen.pixels = seen.pixels;
        frozen.q_mm = [q[0] + 1.0, q[1]];
        assert!(task.process(&clock, &frozen).is_none());
        assert_eq!(task.refused.frozen, 1);
    }
}
