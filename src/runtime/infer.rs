//! `hvs infer --method ibvs|dlbvs`: one estimator process. For every new frame, read in place
//! from shared memory, the method's estimate (with the frame's SAD and feature flag for
//! Algorithm 1) is published on `estimate-<method>`.

use super::fault_log::{planned_faults, FaultLog};
use super::ports::{self, EstimateMsg, Frame};
use super::rt;
use super::{Runtime, RuntimeError, WAKEUP_TIMEOUT};
use crate::core::estimators::Estimators;
use crate::core::frozen_frame::FrozenFrameDetector;
use crate::core::hybrid::{Estimate, FrameKey, MethodId};
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::io::model::load_estimators;

/// The estimators of `method` with the target view at rt.toml's q* rendered once.
fn estimators(rt_cfg: &Runtime, method: MethodId) -> Result<Estimators, RuntimeError> {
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
#[derive(Debug, Clone, Copy, Default)]
struct Refused {
    /// Not newer than the last one (repeated or reordered).
    stale: u64,
    wrong_size: u64,
    /// Its pose is not finite or beyond the limits.
    implausible: u64,
    /// The same pixels while the robot moved (a frozen camera).
    frozen: u64,
    /// Stamped after this process's own clock (CLOCK_MONOTONIC, shared by the processes).
    future: u64,
}

/// What `hvs infer` did: estimates published, frames refused, faults injected.
#[derive(Debug, Clone)]
pub struct InferReport {
    pub estimates: u64,
    pub log: FaultLog,
}

/// Runs the estimator for `max_estimates` (or until SIGINT/SIGTERM). Frames stamped in the
/// future, not newer than the last, wrongly sized, at an implausible pose or frozen (rt.toml's
/// `frozen_frame_motion_mm`) are refused and counted; rt.toml's estimate faults (fault plans)
/// hit the estimates it publishes.
pub fn infer(
    rt_cfg: &Runtime,
    method: MethodId,
    max_estimates: Option<u64>,
) -> Result<InferReport, RuntimeError> {
    let robot = Tdcr::from(&rt_cfg.config.robot);
    let mut est = estimators(rt_cfg, method)?;
    let mut frozen = rt_cfg
        .rt
        .frozen_frame_motion_mm
        .map(|m| FrozenFrameDetector::new(est.target_rgb().len(), m));
    let mut faults = planned_faults(&rt_cfg.rt, false);
    let status = rt::setup(&rt_cfg.rt.infer);
    super::log_rt_status(&format!("infer {}", method.name()), &status);
    let (node, _) = ports::node()?;
    let frames_name = rt_cfg.service("frames");
    let estimate_name = rt_cfg.service(&format!("estimate-{}", method.name()));
    let sub = ports::subscriber(
        &ports::latest_only::<Frame>(&node, &frames_name)?,
        &frames_name,
    )?;
    let publ = ports::publisher(
        &ports::latest_only::<EstimateMsg>(&node, &estimate_name)?,
        &estimate_name,
    )?;
    let frames_ready = ports::wakeup(&node, &frames_name)?;
    let frames_event = ports::wakeup_name(&frames_name);
    let listener = ports::listener(&frames_ready, &frames_event)?;
    let mut last = FrameKey::default();
    let mut count = 0u64;
    let mut refused = Refused::default();
    let mut log = FaultLog::new(&format!("infer-{}", method.name()));
    while ports::keep_running(&node) && max_estimates.is_none_or(|n| count < n) {
        let Some(sample) = ports::receive(&sub, &frames_name)? else {
            // Sleep until capture announces a frame; the timeout keeps SIGINT/SIGTERM prompt.
            ports::wait_for_event(&listener, &frames_event, WAKEUP_TIMEOUT)?;
            continue;
        };
        let t_received_ns = rt::monotonic_ns();
        let frame: &Frame = sample.payload();
        let q = TendonMm::from(frame.q_mm);
        let rgb = frame.rgb();
        // Future-dated, repeated, reordered, wrongly sized, implausible or frozen frames never
        // reach the estimator (ordered by capture run and time: a new run starts fresh, see `FrameKey`).
        let counter = if frame.t_capture_ns > rt::monotonic_ns() {
            Some(&mut refused.future)
        } else if frame.key() <= last {
            Some(&mut refused.stale)
        } else if rgb.len() != est.target_rgb().len() {
            Some(&mut refused.wrong_size)
        } else if !robot.within_limits(&q) {
            Some(&mut refused.implausible)
        } else if frozen
            .as_mut()
            .is_some_and(|d| d.is_frozen(rgb, frame.q_mm))
        {
            Some(&mut refused.frozen)
        } else {
            None
        };
        if let Some(n) = counter {
            *n += 1;
            continue;
        }
        last = frame.key();
        let obs = est.observe(rgb);
        let base = Estimate {
            method,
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
        let mut e = est.estimate(method, &q, rgb, &obs, base).estimate;
        e.t_done_ns = rt::monotonic_ns();
        count += 1;
        if let Some((f, names)) = faults.as_mut() {
            // A fault plan's estimate faults (non-finite, absurd) hit this estimate.
            f.begin_frame(u32::try_from(count).unwrap_or(u32::MAX));
            log.note_hits(f, names, count, rt::monotonic_ns());
            e = f.apply(0, e).first().map_or(e, |(_, e)| *e);
        }
        ports::send(&publ, EstimateMsg::from(&e), &estimate_name)?;
    }
    if let Some((f, names)) = &faults {
        log.add_injected(f, names);
    }
    log.detect("stale_frames", refused.stale);
    log.detect("wrong_size_frames", refused.wrong_size);
    log.detect("implausible_frames", refused.implausible);
    log.detect("frozen_frames", refused.frozen);
    log.detect("future_dated_frames", refused.future);
    if refused.frozen > 0 {
        tracing::warn!(
            "infer {}: refused {} frozen frame(s)",
            method.name(),
            refused.frozen
        );
    }
    Ok(InferReport {
        estimates: count,
        log,
    })
}
