//! Configuration from `rt-config/` (TOML). Every file is parsed with unknown fields rejected and
//! every value range-checked, so nothing starts with a bad config. Errors name the file, the field
//! and the offending value.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

use crate::core::estimators::EstimatorParams;
use crate::core::features::FeatureParams;
use crate::core::hybrid::ArbiterConfig;
use crate::core::ibvs::IbvsParams;
use crate::core::kinematics::Tdcr;
use crate::core::render::{Light, Renderer, Scene, SceneParams};

mod calibrate;
mod camera;
mod controller;
mod dataset;
mod doctor;
mod faults;
mod robot;
mod runtime;
mod scenario;
mod scene;
mod soak;
mod v4l2;

pub use self::calibrate::CalibrationConfig;
pub use self::camera::{CameraConfig, CameraModel};
pub use self::controller::{
    AdaptiveGainConfig, ControllerConfig, DlbvsConfig, FeatureConfig, HybridConfig, IbvsConfig,
    InteractionAt, MetricsConfig,
};
pub use self::dataset::{AugmentConfig, ConditionedConfig, DatasetConfig, SpiralConfig};
pub use self::doctor::DoctorConfig;
pub use self::faults::{
    plan_mode, PlanMode, ProcessFaultConfig, ProcessFaultKind, RtPlanFile, PROCESSES,
};
pub use self::robot::{RobotConfig, ServoConfig};
pub use self::runtime::{
    Actuator, DynamixelConfig, PlantConfig, RuntimeConfig, SchedConfig, SupervisorConfig,
    TimedImpact, TELEMETRY_RING,
};
pub use self::scenario::{
    FrameFaultConfig, FrameFaultKind, ImpactConfig, LatencyConfig, LightChangeConfig, Method,
    OcclusionConfig, RandomPairsConfig, RandomStartsConfig, Scenario, ScenarioFile,
};
pub use self::scene::{LightConfig, PropConfig, SceneConfig, MAX_PROPS};
pub use self::soak::SoakConfig;
pub use self::v4l2::V4l2Settings;

/// A configuration file could not be used. Every variant names the file; parse and range errors
/// also name the field and the value.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read file")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: field `{field}`: {message}")]
    Parse {
        file: PathBuf,
        field: String,
        message: String,
    },
    #[error("{file}: field `calibration`: the calibration file cannot be used")]
    Calibration {
        file: PathBuf,
        #[source]
        source: crate::io::calibration::CalibrationError,
    },
    #[error("{file}: field `{field}` = {value} is out of range (allowed: {allowed})")]
    Range {
        file: PathBuf,
        field: String,
        value: String,
        allowed: String,
    },
}

/// Reads and deserialises one TOML file, reporting the failing field path.
pub fn load_toml<T: DeserializeOwned>(file: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(file).map_err(|source| ConfigError::Io {
        file: file.to_path_buf(),
        source,
    })?;
    parse_toml(file, &text)
}

/// Deserialises TOML text that came from `file` (used for error messages only).
pub fn parse_toml<T: DeserializeOwned>(file: &Path, text: &str) -> Result<T, ConfigError> {
    let de = toml::Deserializer::parse(text).map_err(|e| parse_error(file, text, ".".into(), e))?;
    serde_path_to_error::deserialize(de).map_err(|err| {
        let path = err.path().to_string();
        parse_error(file, text, path, err.into_inner())
    })
}

/// A TOML syntax or type error at `path`, with the field named and the line of its span.
fn parse_error(file: &Path, text: &str, path: String, inner: toml::de::Error) -> ConfigError {
    let line = inner
        .span()
        .map(|span| text[..span.start.min(text.len())].lines().count().max(1));
    let mut message = inner.message().to_string();
    // serde reports an unknown key at its parent; name the key itself as the field.
    let field = match unknown_field_name(&message) {
        Some(key) if path == "." => key,
        Some(key) if !path.ends_with(&key) => format!("{path}.{key}"),
        _ => path,
    };
    if let Some(line) = line {
        message.push_str(&format!(" (line {line})"));
    }
    ConfigError::Parse {
        file: file.to_path_buf(),
        field,
        message,
    }
}

fn unknown_field_name(message: &str) -> Option<String> {
    let rest = message.strip_prefix("unknown field `")?;
    Some(rest.split('`').next()?.to_string())
}

/// Range checks that produce [`ConfigError::Range`] naming the file and the field.
pub struct Checker<'a> {
    pub file: &'a Path,
}

impl Checker<'_> {
    /// `min <= value <= max` and finite.
    pub fn range(&self, field: &str, value: f64, min: f64, max: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value >= min && value <= max {
            Ok(())
        } else {
            Err(self.error(field, value, format!("{min} ..= {max}")))
        }
    }

    /// `min < value <= max` and finite.
    pub fn range_open_min(
        &self,
        field: &str,
        value: f64,
        min: f64,
        max: f64,
    ) -> Result<(), ConfigError> {
        if value.is_finite() && value > min && value <= max {
            Ok(())
        } else {
            Err(self.error(field, value, format!("{min} < value <= {max}")))
        }
    }

    pub fn range_u64(
        &self,
        field: &str,
        value: u64,
        min: u64,
        max: u64,
    ) -> Result<(), ConfigError> {
        if (min..=max).contains(&value) {
            Ok(())
        } else {
            Err(self.error(field, value, format!("{min} ..= {max}")))
        }
    }

    /// A name that is safe as a folder and a service segment ([`valid_name`]).
    pub fn name(&self, field: &str, value: &str) -> Result<(), ConfigError> {
        if valid_name(value) {
            Ok(())
        } else {
            Err(self.error(field, format!("{value:?}"), "non-empty [A-Za-z0-9_-]"))
        }
    }

    /// Any other violated rule, with a sentence saying what is allowed.
    pub fn error(
        &self,
        field: &str,
        value: impl std::fmt::Display,
        allowed: impl Into<String>,
    ) -> ConfigError {
        ConfigError::Range {
            file: self.file.to_path_buf(),
            field: field.to_string(),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }
}

/// Implemented by every config section: checks ranges after parsing.
pub trait Validate {
    fn validate(&self, check: &Checker<'_>) -> Result<(), ConfigError>;
}

/// Loads a file and validates it.
pub fn load_validated<T: DeserializeOwned + Validate>(file: &Path) -> Result<T, ConfigError> {
    let value: T = load_toml(file)?;
    value.validate(&Checker { file })?;
    Ok(value)
}

// The configuration directory

/// Robot, camera, scene and controller configuration, loaded from one directory.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// The directory the files were read from (relative paths inside them start here).
    pub dir: PathBuf,
    pub robot: RobotConfig,
    pub camera: CameraConfig,
    pub scene: SceneConfig,
    pub controller: ControllerConfig,
}

impl Config {
    /// The renderer of this robot's camera in this scene.
    pub fn renderer(&self) -> Renderer {
        let robot = Tdcr::from(&self.robot);
        Renderer::new(
            Scene::new(&SceneParams::from(&self.scene), robot.length_mm),
            self.camera.lens(),
        )
    }

    /// What the estimators are built from (robot, camera, detector, IBVS and DLBVS gains).
    pub fn estimator_params(&self) -> EstimatorParams {
        EstimatorParams {
            robot: Tdcr::from(&self.robot),
            camera: self.camera.ibvs_lens(),
            features: FeatureParams::from(&self.controller.features),
            ibvs: IbvsParams::from(&self.controller.ibvs),
            dlbvs_alpha: self.controller.dlbvs.alpha,
            dlbvs_max_step_mm: self.controller.dlbvs.max_step_mm,
        }
    }

    /// The arbiter limits of `method` (the same in the lockstep simulator and `hvs control`).
    pub fn arbiter_config(&self, method: Method) -> ArbiterConfig {
        self.controller
            .hybrid
            .arbiter(method.policy(), self.robot.tendon_limit_mm)
    }

    /// The scene's own light (no light changes).
    pub fn light(&self) -> Light {
        Light::from(&self.scene.light)
    }

    /// Loads `robot.toml`, `camera.toml`, `scene.toml` and `controller.toml` from `dir`.
    pub fn load_dir(dir: &Path) -> Result<Self, ConfigError> {
        Ok(Self {
            dir: dir.to_path_buf(),
            robot: load_validated(&dir.join("robot.toml"))?,
            camera: CameraConfig::load(&dir.join("camera.toml"))?,
            scene: load_validated(&dir.join("scene.toml"))?,
            controller: load_validated(&dir.join("controller.toml"))?,
        })
    }
}

/// A name that is safe as a folder and a shared-memory service segment: non-empty `[A-Za-z0-9_-]`.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_')
}

/// A duration in (validated, non-negative) milliseconds as whole nanoseconds.
pub fn ms_to_ns(ms: f64) -> u64 {
    (ms * 1e6).round() as u64
}

/// A rate as a whole-nanosecond period.
pub fn period_ns(rate_hz: f64) -> u64 {
    (1e9 / rate_hz).round() as u64
}
