//! `rt-config/robot.toml: the robot and its servo drive, and their core parameters`.

use serde::Deserialize;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use super::{Checker, ConfigError, Validate};
use crate::core::kinematics::{ServoMap, Tdcr};

/// The tendon-driven continuum robot (constant curvature) and its servo drive.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Backbone length L.
    pub length_mm: f64,
    /// Distance of each tendon from the backbone (opposite tendons are 2 d apart).
    pub tendon_radius_mm: f64,
    /// |q_i| limit for each tendon displacement; commands beyond it are never sent.
    pub tendon_limit_mm: f64,
    /// Step of the central finite differences for J_robot.
    pub jacobian_step_mm: f64,
    /// Tip-to-camera translation, in the tip frame.
    pub camera_offset_mm: [f64; 3],
    /// Tip-to-camera rotation as roll, pitch, yaw (XYZ, degrees).
    pub camera_rpy_deg: [f64; 3],
    pub servo: ServoConfig,
}

/// Tendon displacement to Dynamixel tick mapping.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    pub spool_radius_mm: f64,
    pub ticks_per_rev: u32,
    pub zero_tick: u32,
}

impl Validate for RobotConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range("length_mm", self.length_mm, 10.0, 5000.0)?;
        c.range("tendon_radius_mm", self.tendon_radius_mm, 0.5, 200.0)?;
        c.range("tendon_limit_mm", self.tendon_limit_mm, 0.1, 100.0)?;
        c.range_open_min("jacobian_step_mm", self.jacobian_step_mm, 0.0, 1.0)?;
        for (i, v) in self.camera_offset_mm.iter().enumerate() {
            c.range(&format!("camera_offset_mm[{i}]"), *v, -100.0, 100.0)?;
        }
        for (i, v) in self.camera_rpy_deg.iter().enumerate() {
            c.range(&format!("camera_rpy_deg[{i}]"), *v, -180.0, 180.0)?;
        }
        c.range(
            "servo.spool_radius_mm",
            self.servo.spool_radius_mm,
            1.0,
            100.0,
        )?;
        c.range_u64(
            "servo.ticks_per_rev",
            self.servo.ticks_per_rev.into(),
            16,
            1 << 20,
        )?;
        c.range_u64(
            "servo.zero_tick",
            self.servo.zero_tick.into(),
            0,
            u64::from(self.servo.ticks_per_rev),
        )?;
        // The whole tendon range must map into one servo revolution around the zero tick.
        let half_range_ticks = self.tendon_limit_mm
            / (2.0 * std::f64::consts::PI * self.servo.spool_radius_mm)
            * f64::from(self.servo.ticks_per_rev);
        let zero = f64::from(self.servo.zero_tick);
        if zero - half_range_ticks < 0.0
            || zero + half_range_ticks > f64::from(self.servo.ticks_per_rev)
        {
            return Err(c.error(
                "tendon_limit_mm",
                self.tendon_limit_mm,
                "a limit whose servo travel stays inside one revolution around servo.zero_tick",
            ));
        }
        Ok(())
    }
}

impl From<&RobotConfig> for Tdcr {
    fn from(cfg: &RobotConfig) -> Self {
        let [r, p, y] = cfg.camera_rpy_deg.map(f64::to_radians);
        let [tx, ty, tz] = cfg.camera_offset_mm;
        Self {
            length_mm: cfg.length_mm,
            tendon_radius_mm: cfg.tendon_radius_mm,
            tendon_limit_mm: cfg.tendon_limit_mm,
            jacobian_step_mm: cfg.jacobian_step_mm,
            tip_to_camera: Isometry3::from_parts(
                Translation3::new(tx, ty, tz),
                UnitQuaternion::from_euler_angles(r, p, y),
            ),
        }
    }
}

impl From<&RobotConfig> for ServoMap {
    fn from(cfg: &RobotConfig) -> Self {
        Self {
            spool_radius_mm: cfg.servo.spool_radius_mm,
            ticks_per_rev: cfg.servo.ticks_per_rev,
            zero_tick: cfg.servo.zero_tick,
            tendon_limit_mm: cfg.tendon_limit_mm,
        }
    }
}
