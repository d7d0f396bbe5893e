//! `rt-config/camera.toml: the tip camera (an ideal pinhole, or the lab's calibrated lens)`.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{load_validated, Checker, ConfigError, Validate};
use crate::core::camera::PinholeCamera;
use crate::core::lens::{Distortion, LensCamera};

/// camera.toml as written: the working image's size, and either an ideal pinhole's horizontal
/// field of view or a calibration file of the sensor behind the capture's crop.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    width_px: u32,
    height_px: u32,
    #[serde(default)]
    hfov_deg: Option<f64>,
    #[serde(default)]
    calibration: Option<PathBuf>,
    #[serde(default)]
    sensor_px: Option<[u32; 2]>,
}

const ONE_OF: &str = "one of `hfov_deg` (an ideal pinhole) or `calibration` (with `sensor_px`)";

impl Validate for CameraFile {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_u64("width_px", self.width_px.into(), 32, 4096)?;
        c.range_u64("height_px", self.height_px.into(), 32, 4096)?;
        if let Some(hfov) = self.hfov_deg {
            c.range("hfov_deg", hfov, 10.0, 170.0)?;
        }
        if let Some([w, h]) = self.sensor_px {
            c.range_u64("sensor_px[0]", w.into(), 32, 16384)?;
            c.range_u64("sensor_px[1]", h.into(), 32, 16384)?;
        }
        Ok(())
    }
}

/// The camera on the robot tip.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// The working image (the frames every process sees, after the capture's crop and resample).
    pub width_px: u32,
    pub height_px: u32,
    pub model: CameraModel,
    /// IBVS forms its features from the corners as detected, with the calibration's intrinsics
    /// and no distortion (a what-if, `hvs sim --ibvs-ignores-distortion`: what the lens costs
    /// when it is not modelled; never read from camera.toml).
    pub ibvs_ignores_distortion: bool,
}

/// What the working image's pixels are.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraModel {
    /// An ideal pinhole of this horizontal field of view across the working image.
    Pinhole { hfov_deg: f64 },
    /// The sensor of a calibration file (`file`, as camera.toml names it), cropped and
    /// resampled to the working image.
    Calibrated { file: PathBuf, sensor: LensCamera },
}

impl CameraConfig {
    /// Loads and validates `file`, then the calibration it names: the file's image size must be
    /// camera.toml's `sensor_px`.
    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        let raw: CameraFile = load_validated(file)?;
        let c = Checker { file };
        let model = match (raw.hfov_deg, raw.calibration, raw.sensor_px) {
            (Some(hfov_deg), None, None) => CameraModel::Pinhole { hfov_deg },
            (None, Some(rel), Some(sensor_px)) => CameraModel::Calibrated {
                sensor: load_sensor(file, &rel, sensor_px)?,
                file: rel,
            },
            (None, Some(_), None) => return Err(c.error("sensor_px", "absent", ONE_OF)),
            (None, None, Some(_)) => return Err(c.error("calibration", "absent", ONE_OF)),
            (Some(_), _, _) => {
                return Err(c.error(
                    "hfov_deg",
                    "given with `calibration` or `sensor_px`",
                    ONE_OF,
                ))
            }
            (None, None, None) => return Err(c.error("hfov_deg", "absent", ONE_OF)),
        };
        Ok(Self {
            width_px: raw.width_px,
            height_px: raw.height_px,
            model,
            ibvs_ignores_distortion: false,
        })
    }

    /// The camera of the working image: the ideal pinhole of `hfov_deg`, or the calibrated
    /// sensor through the capture's crop and resample ([`LensCamera::working_image`]).
    pub fn lens(&self) -> LensCamera {
        match &self.model {
            CameraModel::Pinhole { hfov_deg } => LensCamera::from_pinhole(
                &PinholeCamera::from_hfov(self.width_px, self.height_px, *hfov_deg),
            ),
            CameraModel::Calibrated { sensor, .. } => {
                sensor.working_image(self.width_px, self.height_px)
            }
        }
    }

    /// The calibrated sensor behind the working image (None for an ideal pinhole).
    pub fn sensor(&self) -> Option<&LensCamera> {
        match &self.model {
            CameraModel::Calibrated { sensor, .. } => Some(sensor),
            CameraModel::Pinhole { .. } => None,
        }
    }

    /// The camera IBVS undistorts the corners with: [`CameraConfig::lens`], or its intrinsics
    /// without the distortion when `ibvs_ignores_distortion`.
    pub fn ibvs_lens(&self) -> LensCamera {
        let lens = self.lens();
        if self.ibvs_ignores_distortion {
            return LensCamera {
                distortion: Distortion::None,
                ..lens
            };
        }
        lens
    }
}

/// The calibration `rel` (relative to camera.toml) of a sensor streaming `sensor_px`.
fn load_sensor(
    camera_toml: &Path,
    rel: &Path,
    sensor_px: [u32; 2],
) -> Result<LensCamera, ConfigError> {
    let path = camera_toml.parent().unwrap_or(Path::new(".")).join(rel);
    let sensor =
        crate::io::calibration::load(&path).map_err(|source| ConfigError::Calibration {
            file: camera_toml.to_path_buf(),
            source,
        })?;
    for (field, got, want) in [
        ("image_width", sensor.width_px, sensor_px[0]),
        ("image_height", sensor.height_px, sensor_px[1]),
    ] {
        if got != want {
            return Err(ConfigError::Range {
                file: path,
                field: field.to_string(),
                value: got.to_string(),
                allowed: format!("{want}, the sensor_px of {}", camera_toml.display()),
            });
        }
    }
    Ok(sensor)
}
