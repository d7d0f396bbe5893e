//! rt.toml's `[v4l2]`: the manual camera settings `hvs capture` sets when it opens a V4L2
//! camera, so that the image a SAD threshold and a network were tuned on does not drift with
//! the lab's lights (auto exposure and auto white balance off). Each is optional: one left out
//! stays as the driver has it.

use serde::Deserialize;

use super::{Checker, ConfigError};

/// rt.toml `[v4l2]`.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct V4l2Settings {
    /// Exposure time in 100 µs units (V4L2_CID_EXPOSURE_ABSOLUTE); auto exposure off.
    pub exposure_100us: Option<i64>,
    /// Gain in the driver's units (V4L2_CID_GAIN).
    pub gain: Option<i64>,
    /// White balance temperature in kelvin (V4L2_CID_WHITE_BALANCE_TEMPERATURE); auto white
    /// balance off.
    pub white_balance_k: Option<i64>,
    /// Focus position in the driver's units (V4L2_CID_FOCUS_ABSOLUTE); autofocus off.
    pub focus: Option<i64>,
    /// Stream MJPEG when the camera offers it (USB cameras send their full resolution at frame
    /// rate only so); otherwise YUYV, else RGB24, else MJPEG.
    #[serde(default)]
    pub prefer_mjpeg: bool,
}

/// Bounds no camera's driver goes beyond (each driver's own range is checked when the camera
/// opens): a second of exposure, a 16-bit gain or focus, 1000–20000 K.
pub fn check_v4l2(c: &Checker<'_>, s: &V4l2Settings) -> Result<(), ConfigError> {
    let within = |field: &str, v: Option<i64>, min: i64, max: i64| match v {
        Some(v) if !(min..=max).contains(&v) => {
            Err(c.error(&format!("v4l2.{field}"), v, format!("{min} ..= {max}")))
        }
        _ => Ok(()),
    };
    within("exposure_100us", s.exposure_100us, 1, 10_000)?;
    within("gain", s.gain, 0, 65_535)?;
    within("white_balance_k", s.white_balance_k, 1_000, 20_000)?;
    within("focus", s.focus, 0, 65_535)
}
