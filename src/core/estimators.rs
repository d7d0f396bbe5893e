//! The two estimators of a frame, shared by the lockstep simulator and the real-time `infer`
//! processes (one data path): SAD and features of the frame against the target view, then the
//! IBVS step (paper eq. (5)) or the DLBVS step (eq. (7)) as an [`Estimate`].

use crate::core::dlbvs::{self, DlbvsModel};
use crate::core::features::{Corners, FeatureDetector, FeatureParams, NotDetected};
use crate::core::hybrid::{Estimate, MethodId};
use crate::core::ibvs::{gained_step, Ibvs, IbvsError, IbvsParams};
use crate::core::kinematics::{limit_step, Tdcr, TendonMm};
use crate::core::lens::LensCamera;
use crate::core::sad::sad;

/// How an estimator's unit-gain step becomes the step it proposes: eq. (5)'s lambda (or the
/// adaptive gain) for IBVS, eq. (7)'s alpha for DLBVS, each with its step limit. The estimators
/// use it, and a what-if replay re-applies it with other gains to recorded estimates.
#[derive(Debug, Clone, PartialEq)]
pub struct StepLaw {
    pub ibvs: IbvsParams,
    pub dlbvs_alpha: f64,
    pub dlbvs_max_step_mm: f64,
}

impl StepLaw {
    /// The step of `method` from its unit-gain step (IBVS `-L_e^+ e`, DLBVS `-dq*`).
    pub fn step(&self, method: MethodId, unit_step_mm: &TendonMm) -> TendonMm {
        match method {
            MethodId::Ibvs => gained_step(unit_step_mm, &self.ibvs),
            // eq. (7), dq = -alpha dq* = alpha (-dq*).
            MethodId::Dlbvs => limit_step(unit_step_mm * self.dlbvs_alpha, self.dlbvs_max_step_mm),
        }
    }
}

/// An estimator output with the cause of an invalid one and the IBVS feature error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Computed {
    pub estimate: Estimate,
    /// Why the estimate is invalid (empty when valid).
    pub detail: &'static str,
    /// RMS feature error (px) when IBVS ran on found features, NaN otherwise.
    pub feature_error_px: f64,
}

/// SAD and feature detection of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub sad: f64,
    pub detection: Result<Corners, NotDetected>,
}

/// What the estimators are built from.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorParams {
    pub robot: Tdcr,
    pub camera: LensCamera,
    pub features: FeatureParams,
    pub ibvs: IbvsParams,
    /// alpha of eq. (7) and DLBVS's step limit (|dq|_inf).
    pub dlbvs_alpha: f64,
    pub dlbvs_max_step_mm: f64,
}

/// Detector, IBVS, and (when given) the DLBVS network, with the target view.
pub struct Estimators {
    robot: Tdcr,
    detector: FeatureDetector,
    ibvs: Ibvs,
    dlbvs: Option<DlbvsModel>,
    law: StepLaw,
    target_rgb: Vec<u8>,
    target_corners: Option<Corners>,
}

impl Estimators {
    /// The estimators of `params`; `dlbvs` is the loaded network, if DLBVS is to run.
    pub fn new(params: EstimatorParams, dlbvs: Option<DlbvsModel>) -> Self {
        let camera = params.camera;
        Self {
            robot: params.robot,
            detector: FeatureDetector::for_camera(params.features, &camera),
            ibvs: Ibvs::new(params.ibvs, camera),
            dlbvs,
            law: StepLaw {
                ibvs: params.ibvs,
                dlbvs_alpha: params.dlbvs_alpha,
                dlbvs_max_step_mm: params.dlbvs_max_step_mm,
            },
            target_rgb: vec![0; camera.pixel_count() * 3],
            target_corners: None,
        }
    }

    /// Sets the target view: `fill` writes it in place (e.g. the renderer at q*), then the
    /// network's target reference is computed and its features are detected (IBVS needs them);
    /// the reason when the block is not seen.
    pub fn set_target(&mut self, fill: impl FnOnce(&mut [u8])) -> Result<(), NotDetected> {
        fill(&mut self.target_rgb);
        if let Some(model) = self.dlbvs.as_mut() {
            // A failure leaves the target unloaded: the first frame's estimate tries again and
            // is invalid with the cause if it fails again.
            let _ = model.set_target(&self.target_rgb);
        }
        let detected = self.detector.detect(&self.target_rgb);
        self.target_corners = detected.ok();
        detected.map(|_| ())
    }

    pub fn target_rgb(&self) -> &[u8] {
        &self.target_rgb
    }

    /// SAD against the target and the four features of `frame`.
    pub fn observe(&mut self, frame: &[u8]) -> Observation {
        Observation {
            sad: sad(&self.target_rgb, frame),
            detection: self.detector.detect(frame),
        }
    }

    /// The estimate of `method` for `frame`, taken at configuration `q_mm`; `base` carries the
    /// frame's sequence number, times, SAD and feature flag.
    pub fn estimate(
        &mut self,
        method: MethodId,
        q_mm: &TendonMm,
        frame: &[u8],
        obs: &Observation,
        base: Estimate,
    ) -> Computed {
        let mut out = Computed {
            estimate: Estimate {
                method,
                valid: false,
                dq_mm: [0.0; 2],
                unit_step_mm: [0.0; 2],
                ..base
            },
            detail: "",
            feature_error_px: f64::NAN,
        };
        match method {
            MethodId::Ibvs => match (&obs.detection, &self.target_corners) {
                (Ok(corners), Some(target)) => {
                    match self.ibvs.step(&self.robot, q_mm, corners, target) {
                        Ok(step) => {
                            out.estimate.dq_mm = step.dq_mm.into();
                            out.estimate.unit_step_mm = step.unit_step_mm.into();
                            out.estimate.valid = true;
                            out.feature_error_px = step.error_rms_px;
                        }
                        Err(IbvsError::Degenerate) => out.detail = "ibvs-degenerate",
                        Err(IbvsError::OutsideLens) => out.detail = "ibvs-outside-lens",
                    }
                }
                (Err(e), _) => out.detail = e.code(),
                (Ok(_), None) => out.detail = "no-target-features",
            },
            MethodId::Dlbvs => {
                let Some(model) = &mut self.dlbvs else {
                    out.detail = "dlbvs-missing";
                    return out;
                };
                match model.estimate_error_mm(&self.target_rgb, frame) {
                    Ok(Some(error_mm)) => {
                        let unit = dlbvs::control_law(&error_mm, 1.0);
                        out.estimate.dq_mm = self.law.step(MethodId::Dlbvs, &unit).into();
                        out.estimate.unit_step_mm = unit.into();
                        out.estimate.valid = true;
                    }
                    Ok(None) => out.detail = "dlbvs-invalid",
                    Err(_) => out.detail = "dlbvs-failed",
                }
            }
        }
        out
    }
}
