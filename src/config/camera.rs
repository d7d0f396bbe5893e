//! `rt-config/camera.toml: the tip camera, and the core pinhole model`.

use serde::Deserialize;

use super::{Checker, ConfigError, Validate};
use crate::core::camera::PinholeCamera;

/// Pinhole camera on the robot tip.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub width_px: u32,
    pub height_px: u32,
    pub hfov_deg: f64,
}

impl Validate for CameraConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_u64("width_px", self.width_px.into(), 32, 4096)?;
        c.range_u64("height_px", self.height_px.into(), 32, 4096)?;
        c.range("hfov_deg", self.hfov_deg, 10.0, 170.0)
    }
}

impl From<&CameraConfig> for PinholeCamera {
    fn from(cfg: &CameraConfig) -> Self {
        Self::from_hfov(cfg.width_px, cfg.height_px, cfg.hfov_deg)
    }
}
