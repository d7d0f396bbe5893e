//! `hvs infer --method ibvs|dlbvs`: one estimator process. For every new frame, read in place
//! from shared memory, the method's estimate (with the frame's SAD and feature flag for
//! Algorithm 1) is published on `estimate-<method>`.

use super::ports::{self, EstimateMsg, Frame};
use super::rt;
use super::{Runtime, RuntimeError, WAKEUP_TIMEOUT};
use crate::core::estimators::Estimators;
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

/// Runs the estimator for `max_estimates` (or until SIGINT/SIGTERM); returns the estimates
/// published.
pub fn infer(
    rt_cfg: &Runtime,
    method: MethodId,
    max_estimates: Option<u64>,
) -> Result<u64, RuntimeError> {
    let robot = Tdcr::from(&rt_cfg.config.robot);
    let mut est = estimators(rt_cfg, method)?;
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
    while ports::keep_running(&node) && max_estimates.is_none_or(|n| count < n) {
        let Some(sample) = ports::receive(&sub, &frames_name)? else {
            // Sleep until capture announces a frame; the timeout keeps SIGINT/SIGTERM prompt.
            ports::wait_for_event(&listener, &frames_event, WAKEUP_TIMEOUT)?;
            continue;
        };
        let frame: &Frame = sample.payload();
        let q = TendonMm::from(frame.q_mm);
        let rgb = frame.rgb();
        if frame.key() <= last || rgb.len() != est.target_rgb().len() || !robot.within_limits(&q) {
            // Repeated, reordered, wrongly sized or implausible frames never reach the estimator
            // (ordered by capture run and time: a new run starts fresh, see `FrameKey`).
            continue;
        }
        last = frame.key();
        let obs = est.observe(rgb);
        let base = Estimate {
            method,
            epoch: frame.epoch,
            frame_seq: frame.seq,
            t_capture_ns: frame.t_capture_ns,
            t_done_ns: 0,
            dq_mm: [0.0; 2],
            sad: obs.sad,
            features_found: obs.detection.is_ok(),
            valid: false,
        };
        let mut e = est.estimate(method, &q, rgb, &obs, base).estimate;
        e.t_done_ns = rt::monotonic_ns();
        ports::send(&publ, EstimateMsg::from(&e), &estimate_name)?;
        count += 1;
    }
    Ok(count)
}
