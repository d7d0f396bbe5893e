//! `rt-config/controller.toml: estimator gains, the hybrid arbiter, feature detection, metrics`.

use std::path::PathBuf;

use serde::Deserialize;

use super::{Checker, ConfigError, Validate};
use crate::core::estimators::StepLaw;
use crate::core::features::FeatureParams;
use crate::core::handover::HandoverParams;
use crate::core::hybrid::{ArbiterConfig, Policy};
use crate::core::ibvs::{self, AdaptiveGain, IbvsParams};
use crate::core::noise_band::NoiseBandParams;

/// Gains and thresholds of the estimators and of the convergence metrics.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    pub ibvs: IbvsConfig,
    pub dlbvs: DlbvsConfig,
    pub hybrid: HybridConfig,
    pub features: FeatureConfig,
    pub metrics: MetricsConfig,
}

/// The hybrid switch (paper Algorithm 1) and the freshness arbiter (DESIGN.md "HVS switching
/// and the deadline").
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HybridConfig {
    /// Algorithm 1: IBVS while SAD < sad_threshold and the features are detected (`hvs
    /// calibrate` measures it).
    pub sad_threshold: f64,
    /// Oldest frame (capture time before the deadline) whose estimate may still be applied.
    pub max_age_ms: f64,
    /// Largest step the arbiter applies (|dq|_inf); at least each estimator's own step limit.
    pub max_step_mm: f64,
    /// Misses (deadlines without a usable estimate) in a row before the safe stop.
    pub max_consecutive_misses: u32,
    /// Bumpless switch DLBVS -> IBVS (`src/core/hybrid.rs`): IBVS's steps after a switch are no
    /// larger than the last DLBVS step, nor smaller than this floor. Absent = off.
    #[serde(default)]
    pub bumpless_floor_mm: Option<f64>,
    /// A safe stop lasts at least this long before a usable estimate ends it (0, the default:
    /// the first usable estimate ends it, as in the paper's runs).
    #[serde(default)]
    pub safe_stop_latch_ms: f64,
    /// `[hybrid.noise_band]`: noise-aware step scaling (`src/core/noise_band.rs`). Absent = off.
    #[serde(default)]
    pub noise_band: Option<NoiseBandConfig>,
    /// `[hybrid.handover]`: DLBVS re-referenced to IBVS at the switch (`src/core/handover.rs`).
    /// Absent = off.
    #[serde(default)]
    pub handover: Option<HandoverConfig>,
}

impl HybridConfig {
    /// The arbiter limits these settings give (the policy and tendon limit come from elsewhere).
    pub fn arbiter(&self, policy: Policy, tendon_limit_mm: f64) -> ArbiterConfig {
        ArbiterConfig {
            policy,
            sad_threshold: self.sad_threshold,
            max_age_ns: super::ms_to_ns(self.max_age_ms),
            max_step_mm: self.max_step_mm,
            tendon_limit_mm,
            max_consecutive_misses: self.max_consecutive_misses,
            bumpless_floor_mm: self.bumpless_floor_mm,
            stop_latch_ns: super::ms_to_ns(self.safe_stop_latch_ms),
            noise_band: self.noise_band.map(NoiseBandParams::from),
            handover: self.handover.map(HandoverParams::from),
        }
    }
}

/// `[hybrid.noise_band]`: noise-aware servoing (`src/core/noise_band.rs`): each method's step
/// falls per tendon once its error is inside the noise it shows, estimated online.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NoiseBandConfig {
    /// Weight of one innovation in the noise variance estimate, in (0, 1].
    pub noise_weight: f64,
    /// The band's half-width in estimated standard deviations.
    pub band_sigmas: f64,
    /// The factor at zero error, in (0, 1].
    pub min_scale: f64,
    /// After the warm-up, an innovation beyond this many standard deviations counts as this many.
    pub clip_sigmas: f64,
    /// Innovations before the clip applies.
    pub warmup: u32,
    /// Innovations are learnt only across setpoint moves no larger than this (|dS|inf, mm).
    pub learn_max_step_mm: f64,
    /// Weight of one frame in the filtered error the factor is taken from (absent: each
    /// frame's own error).
    #[serde(default)]
    pub error_weight: Option<f64>,
}

impl From<NoiseBandConfig> for NoiseBandParams {
    fn from(c: NoiseBandConfig) -> Self {
        Self {
            noise_weight: c.noise_weight,
            band_sigmas: c.band_sigmas,
            min_scale: c.min_scale,
            clip_sigmas: c.clip_sigmas,
            warmup: c.warmup,
            learn_max_step_mm: c.learn_max_step_mm,
            error_weight: c.error_weight.unwrap_or(0.0),
        }
    }
}

/// `[hybrid.handover]`: DLBVS re-referenced to IBVS's last estimate when HVS hands over to it
/// (`src/core/handover.rs`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HandoverConfig {
    /// The last IBVS estimate counts if its frame is at most this much older than the first
    /// DLBVS frame of the segment (ms).
    pub max_gap_ms: f64,
    /// The largest offset taken as the network's (|offset|inf, mm).
    pub max_offset_mm: f64,
    /// A tendon's offset within this many standard deviations of the disagreement's noise is
    /// not taken (absent: every offset up to `max_offset_mm` is).
    #[serde(default)]
    pub offset_sigmas: Option<f64>,
}

impl From<HandoverConfig> for HandoverParams {
    fn from(c: HandoverConfig) -> Self {
        Self {
            max_gap_ms: c.max_gap_ms,
            max_offset_mm: c.max_offset_mm,
            offset_sigmas: c.offset_sigmas.unwrap_or(0.0),
        }
    }
}

impl ControllerConfig {
    /// How the estimators' steps are made from their unit-gain steps.
    pub fn step_law(&self) -> StepLaw {
        StepLaw {
            ibvs: IbvsParams::from(&self.ibvs),
            dlbvs_alpha: self.dlbvs.alpha,
            dlbvs_max_step_mm: self.dlbvs.max_step_mm,
        }
    }
}

/// Which feature set the interaction matrix is evaluated at.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum InteractionAt {
    /// Current features (the paper's choice).
    Current,
    /// Desired features.
    Desired,
    /// Mean of the two interaction matrices.
    Mean,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IbvsConfig {
    /// lambda of eq. (5).
    pub gain: f64,
    /// Constant feature depth z of eq. (1), from the camera to the block top at the target.
    pub depth_mm: f64,
    /// Singular values below `svd_cutoff * sigma_max` are dropped in the pseudo-inverse.
    pub svd_cutoff: f64,
    /// Largest tendon step per iteration (|dq|_inf); larger steps are scaled down.
    pub max_step_mm: f64,
    pub interaction: InteractionAt,
    /// When set, lambda varies with the error instead of being `gain` (ViSP's adaptive gain).
    #[serde(default)]
    pub adaptive_gain: Option<AdaptiveGainConfig>,
}

/// lambda(x) = (at_zero - at_infinity) exp(-slope_at_zero x / (at_zero - at_infinity)) +
/// at_infinity, x = |L_e^+ (s - s*)|_inf (mm): large near the target (fast final convergence), small
/// far from it (no jump when IBVS takes over from a slower DLBVS).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AdaptiveGainConfig {
    pub at_zero: f64,
    pub at_infinity: f64,
    /// -d lambda / dx at x = 0 (1/mm).
    pub slope_at_zero_per_mm: f64,
}

/// DLBVS, paper eqs. (6)-(7).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DlbvsConfig {
    /// Model card (JSON), relative to the configuration directory. Loaded only when a scenario
    /// uses DLBVS.
    pub model_card: PathBuf,
    /// alpha of eq. (7): dq = -alpha dq*.
    pub alpha: f64,
    /// Largest tendon step per iteration (|dq|_inf); larger steps are scaled down.
    pub max_step_mm: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FeatureConfig {
    /// Blueness (B - (R + G) / 2, 0..255) a pixel needs to belong to the block.
    pub min_blueness: f64,
    /// Smallest blob area accepted as the block.
    pub min_area_px: u32,
    /// Largest RMS distance of edge points from their fitted lines.
    pub max_fit_rms_px: f64,
    /// Largest relative mismatch between blob area and fitted quadrilateral area.
    pub max_area_mismatch: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MetricsConfig {
    /// SAD below which the paper counts an iteration as converged (0.06).
    pub sad_converged: f64,
    /// Task completed when |q - q*|_inf at the end is below this.
    pub completion_tolerance_mm: f64,
}

impl Validate for ControllerConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        self.check_ibvs(c)?;
        self.check_features_and_metrics(c)?;
        self.check_dlbvs_and_hybrid(c)
    }
}

impl ControllerConfig {
    /// `[ibvs]`: gain (or the adaptive gain), depth, cutoff, step limit.
    fn check_ibvs(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_open_min("ibvs.gain", self.ibvs.gain, 0.0, 2.0)?;
        c.range("ibvs.depth_mm", self.ibvs.depth_mm, 1.0, 10_000.0)?;
        c.range_open_min("ibvs.svd_cutoff", self.ibvs.svd_cutoff, 0.0, 0.5)?;
        c.range_open_min("ibvs.max_step_mm", self.ibvs.max_step_mm, 0.0, 20.0)?;
        if let Some(a) = &self.ibvs.adaptive_gain {
            c.range_open_min("ibvs.adaptive_gain.at_zero", a.at_zero, 0.0, 2.0)?;
            c.range_open_min(
                "ibvs.adaptive_gain.at_infinity",
                a.at_infinity,
                0.0,
                a.at_zero,
            )?;
            c.range_open_min(
                "ibvs.adaptive_gain.slope_at_zero_per_mm",
                a.slope_at_zero_per_mm,
                0.0,
                1_000.0,
            )?;
            // The step lambda(x) x must grow with x (a smaller error never asks for a larger
            // step): its slope is smallest at k x = 2, where it is at_inf - (at_0 - at_inf) e^-2.
            let min_slope = a.at_infinity - (a.at_zero - a.at_infinity) * (-2.0f64).exp();
            if min_slope <= 0.0 {
                return Err(c.error(
                    "ibvs.adaptive_gain.at_infinity",
                    a.at_infinity,
                    format!(
                        "> (at_zero - at_infinity) e^-2, i.e. at least {:.4} for at_zero {}, so that the step shrinks with the error",
                        a.at_zero / (1.0 + (2.0f64).exp()),
                        a.at_zero
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `[features]` and `[metrics]`.
    fn check_features_and_metrics(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range(
            "features.min_blueness",
            self.features.min_blueness,
            1.0,
            255.0,
        )?;
        c.range_u64(
            "features.min_area_px",
            self.features.min_area_px.into(),
            4,
            1 << 24,
        )?;
        c.range_open_min(
            "features.max_fit_rms_px",
            self.features.max_fit_rms_px,
            0.0,
            10.0,
        )?;
        c.range_open_min(
            "features.max_area_mismatch",
            self.features.max_area_mismatch,
            0.0,
            1.0,
        )?;
        c.range_open_min(
            "metrics.sad_converged",
            self.metrics.sad_converged,
            0.0,
            1.0,
        )?;
        c.range_open_min(
            "metrics.completion_tolerance_mm",
            self.metrics.completion_tolerance_mm,
            0.0,
            10.0,
        )?;
        Ok(())
    }

    /// `[dlbvs]` and `[hybrid]`: gains, step limits that agree, the bumpless floor.
    fn check_dlbvs_and_hybrid(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_open_min("dlbvs.alpha", self.dlbvs.alpha, 0.0, 2.0)?;
        c.range_open_min("dlbvs.max_step_mm", self.dlbvs.max_step_mm, 0.0, 20.0)?;
        c.range_open_min("hybrid.sad_threshold", self.hybrid.sad_threshold, 0.0, 1.0)?;
        c.range_open_min("hybrid.max_age_ms", self.hybrid.max_age_ms, 0.0, 60_000.0)?;
        let steps = self.ibvs.max_step_mm.max(self.dlbvs.max_step_mm);
        if !(self.hybrid.max_step_mm.is_finite()
            && self.hybrid.max_step_mm >= steps
            && self.hybrid.max_step_mm <= 20.0)
        {
            return Err(c.error(
                "hybrid.max_step_mm",
                self.hybrid.max_step_mm,
                format!(
                    "{steps} ..= 20 (at least ibvs.max_step_mm and dlbvs.max_step_mm, or every step \
                     of those estimators would be rejected)"
                ),
            ));
        }
        if let Some(floor) = self.hybrid.bumpless_floor_mm {
            c.range_open_min(
                "hybrid.bumpless_floor_mm",
                floor,
                0.0,
                self.hybrid.max_step_mm,
            )?;
        }
        c.range(
            "hybrid.safe_stop_latch_ms",
            self.hybrid.safe_stop_latch_ms,
            0.0,
            600_000.0,
        )?;
        if let Some(b) = &self.hybrid.noise_band {
            let key = |f: &str| format!("hybrid.noise_band.{f}");
            c.range_open_min(&key("noise_weight"), b.noise_weight, 0.0, 1.0)?;
            c.range_open_min(&key("band_sigmas"), b.band_sigmas, 0.0, 100.0)?;
            c.range_open_min(&key("min_scale"), b.min_scale, 0.0, 1.0)?;
            c.range(&key("clip_sigmas"), b.clip_sigmas, 1.0, 100.0)?;
            c.range_u64(&key("warmup"), b.warmup.into(), 0, 1_000_000)?;
            c.range(&key("learn_max_step_mm"), b.learn_max_step_mm, 0.0, 20.0)?;
            if let Some(w) = b.error_weight {
                c.range_open_min(&key("error_weight"), w, 0.0, 1.0)?;
            }
        }
        if let Some(h) = &self.hybrid.handover {
            c.range("hybrid.handover.max_gap_ms", h.max_gap_ms, 0.0, 10_000.0)?;
            c.range("hybrid.handover.max_offset_mm", h.max_offset_mm, 0.0, 20.0)?;
            if let Some(k) = h.offset_sigmas {
                c.range("hybrid.handover.offset_sigmas", k, 0.0, 100.0)?;
            }
        }
        c.range_u64(
            "hybrid.max_consecutive_misses",
            self.hybrid.max_consecutive_misses.into(),
            1,
            1_000_000,
        )
    }
}

impl From<&FeatureConfig> for FeatureParams {
    fn from(c: &FeatureConfig) -> Self {
        Self {
            min_blueness: c.min_blueness,
            min_area_px: c.min_area_px,
            max_fit_rms_px: c.max_fit_rms_px,
            max_area_mismatch: c.max_area_mismatch,
        }
    }
}

impl From<&IbvsConfig> for IbvsParams {
    fn from(c: &IbvsConfig) -> Self {
        Self {
            gain: c.gain,
            adaptive_gain: c.adaptive_gain.map(|a| AdaptiveGain {
                at_zero: a.at_zero,
                at_infinity: a.at_infinity,
                slope_at_zero_per_mm: a.slope_at_zero_per_mm,
            }),
            depth_mm: c.depth_mm,
            svd_cutoff: c.svd_cutoff,
            max_step_mm: c.max_step_mm,
            interaction: match c.interaction {
                InteractionAt::Current => ibvs::InteractionAt::Current,
                InteractionAt::Desired => ibvs::InteractionAt::Desired,
                InteractionAt::Mean => ibvs::InteractionAt::Mean,
            },
        }
    }
}
