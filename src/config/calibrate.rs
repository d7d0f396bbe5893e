//! `rt-config/calibrate.toml`: `hvs calibrate`'s search for Algorithm 1's threshold.

use serde::Deserialize;

use super::{Checker, ConfigError, Validate};

/// `rt-config/calibrate.toml`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    /// IBVS scenario (target, iterations) relative to this file.
    pub scenario: std::path::PathBuf,
    pub directions: u32,
    pub step_mm: f64,
    pub max_radius_mm: f64,
    /// Safety factor on the measured SAD (0 < margin <= 1).
    pub margin: f64,
}

impl Validate for CalibrationConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_u64("directions", self.directions.into(), 1, 3600)?;
        c.range_open_min("step_mm", self.step_mm, 0.0, 15.0)?;
        c.range("max_radius_mm", self.max_radius_mm, self.step_mm, 15.0)?;
        c.range_open_min("margin", self.margin, 0.0, 1.0)
    }
}
