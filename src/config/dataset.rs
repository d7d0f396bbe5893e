//! `rt-config/dataset.toml`: the DLBVS training set's generation.

use serde::{Deserialize, Serialize};

use super::{Checker, ConfigError, Validate};

/// `rt-config/dataset.toml`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    pub seed: u64,
    /// k of the label mapping tanh(k (q - q*)), q in metres (paper eq. (11): 10).
    pub label_k_per_m: f64,
    /// Fraction of samples held out for evaluation (chosen per sample from the seed).
    pub heldout_fraction: f64,
    pub spiral: SpiralConfig,
    pub conditioned: ConditionedConfig,
    pub augment: AugmentConfig,
}

/// The paper's spiral, eq. (9): q1 = (A/n) x cos(2 pi P x / n), q2 = (A/n) x sin(2 pi P x / n).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpiralConfig {
    pub n: u32,
    pub amplitude_mm: f64,
    pub periods: f64,
}

/// Random targets and current configurations around them.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ConditionedConfig {
    /// Number of distinct random targets.
    pub targets: u32,
    /// Samples per target.
    pub samples_per_target: u32,
    /// Targets are uniform in the disk |q*| <= this (the target view must show the block).
    pub target_radius_mm: f64,
    /// Current configurations are uniform in the disk |q| <= this (the farthest start).
    pub workspace_radius_mm: f64,
    /// Fraction of samples drawn close to the target instead, uniform in |q - q*| <= near_radius_mm.
    pub near_fraction: f64,
    pub near_radius_mm: f64,
}

/// Moving-light shadows and black occlusion rectangles (paper Sec. 2.2.3).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Light position drawn uniformly in this box (base frame, mm).
    pub light_min_mm: [f64; 3],
    pub light_max_mm: [f64; 3],
    pub intensity_range: [f64; 2],
    pub ambient_range: [f64; 2],
    /// Probability that a sample gets one black rectangle.
    pub occlusion_probability: f64,
    /// Rectangle side range in pixels.
    pub occluder_size_px: [u32; 2],
}

impl Validate for DatasetConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range("label_k_per_m", self.label_k_per_m, 0.1, 1000.0)?;
        c.range("heldout_fraction", self.heldout_fraction, 0.0, 0.9)?;
        c.range_u64("spiral.n", self.spiral.n.into(), 1, 1_000_000)?;
        c.range("spiral.amplitude_mm", self.spiral.amplitude_mm, 0.0, 15.0)?;
        c.range("spiral.periods", self.spiral.periods, 0.0, 1000.0)?;
        let cd = &self.conditioned;
        c.range_u64("conditioned.targets", cd.targets.into(), 0, 100_000)?;
        c.range_u64(
            "conditioned.samples_per_target",
            cd.samples_per_target.into(),
            0,
            100_000,
        )?;
        c.range(
            "conditioned.target_radius_mm",
            cd.target_radius_mm,
            0.0,
            15.0,
        )?;
        c.range(
            "conditioned.workspace_radius_mm",
            cd.workspace_radius_mm,
            0.0,
            15.0,
        )?;
        c.range("conditioned.near_fraction", cd.near_fraction, 0.0, 1.0)?;
        c.range("conditioned.near_radius_mm", cd.near_radius_mm, 0.0, 15.0)?;
        let a = &self.augment;
        for k in 0..3 {
            c.range(
                &format!("augment.light_min_mm[{k}]"),
                a.light_min_mm[k],
                -10_000.0,
                10_000.0,
            )?;
            c.range(
                &format!("augment.light_max_mm[{k}]"),
                a.light_max_mm[k],
                a.light_min_mm[k],
                10_000.0,
            )?;
        }
        c.range("augment.intensity_range[0]", a.intensity_range[0], 0.0, 4.0)?;
        c.range(
            "augment.intensity_range[1]",
            a.intensity_range[1],
            a.intensity_range[0],
            4.0,
        )?;
        c.range("augment.ambient_range[0]", a.ambient_range[0], 0.0, 2.0)?;
        c.range(
            "augment.ambient_range[1]",
            a.ambient_range[1],
            a.ambient_range[0],
            2.0,
        )?;
        c.range(
            "augment.occlusion_probability",
            a.occlusion_probability,
            0.0,
            1.0,
        )?;
        c.range_u64(
            "augment.occluder_size_px[0]",
            a.occluder_size_px[0].into(),
            1,
            4096,
        )?;
        c.range_u64(
            "augment.occluder_size_px[1]",
            a.occluder_size_px[1].into(),
            a.occluder_size_px[0].into(),
            4096,
        )
    }
}
