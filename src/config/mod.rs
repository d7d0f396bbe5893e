//! Configuration from `rt-config/` (TOML). Every file is parsed with unknown fields rejected and
//! every value range-checked, so nothing starts with a bad config. Errors name the file, the field
//! and the offending value.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Deserialize;

/// A configuration file could not be used. Every variant names the file; parse and range errors
/// also name the field and the value.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read file: {source}")]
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
    let de = toml::Deserializer::new(text);
    serde_path_to_error::deserialize(de).map_err(|err| {
        let path = err.path().to_string();
        let inner = err.into_inner();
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
    })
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

// ---------------------------------------------------------------------------------------------
// robot.toml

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

// ---------------------------------------------------------------------------------------------
// camera.toml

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

// ---------------------------------------------------------------------------------------------
// scene.toml

/// The rendered world: target plane with the blue block, props, textured room, light.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    /// Distance of the target plane beyond the tip of the straight robot.
    pub target_distance_mm: f64,
    /// Edge of the blue square block (its top-face corners are the IBVS features).
    pub block_size_mm: f64,
    pub block_height_mm: f64,
    /// Walls stand this far from the robot axis; the ceiling is at the robot base.
    pub room_half_width_mm: f64,
    /// Seed of the procedural textures (part of the scene, not of a run).
    pub texture_seed: u64,
    /// Supersampling grid (n x n rays) on pixels that straddle an edge.
    pub edge_supersampling: u32,
    pub light: LightConfig,
    /// Grey boxes on the target plane that cast shadows and give DLBVS content.
    #[serde(default)]
    pub props: Vec<PropConfig>,
}

/// Point light with cast shadows plus an ambient term.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LightConfig {
    /// Position in the base frame (z along the straight robot, from the base).
    pub position_mm: [f64; 3],
    /// Diffuse intensity of the point light (0 = off).
    pub intensity: f64,
    /// Ambient level.
    pub ambient: f64,
}

/// An axis-aligned box standing on the target plane.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PropConfig {
    pub center_mm: [f64; 2],
    pub size_mm: [f64; 3],
    /// Albedo, each channel 0..1 (blue may not dominate: blue is reserved for the block).
    pub color: [f64; 3],
}

/// The renderer culls boxes with a 32-bit mask: the block plus at most 31 props.
pub const MAX_PROPS: usize = 31;

impl Validate for LightConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        for (i, v) in self.position_mm.iter().enumerate() {
            c.range(&format!("light.position_mm[{i}]"), *v, -10_000.0, 10_000.0)?;
        }
        c.range("light.intensity", self.intensity, 0.0, 4.0)?;
        c.range("light.ambient", self.ambient, 0.0, 2.0)
    }
}

impl Validate for SceneConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range("target_distance_mm", self.target_distance_mm, 20.0, 2000.0)?;
        c.range("block_size_mm", self.block_size_mm, 5.0, 500.0)?;
        c.range("block_height_mm", self.block_height_mm, 0.5, 100.0)?;
        if self.block_height_mm >= self.target_distance_mm {
            return Err(c.error(
                "block_height_mm",
                self.block_height_mm,
                "less than target_distance_mm",
            ));
        }
        c.range(
            "room_half_width_mm",
            self.room_half_width_mm,
            100.0,
            10_000.0,
        )?;
        c.range_u64("edge_supersampling", self.edge_supersampling.into(), 1, 8)?;
        self.light.validate(c)?;
        if self.props.len() > MAX_PROPS {
            return Err(c.error(
                "props",
                format!("{} entries", self.props.len()),
                format!("at most {MAX_PROPS} props"),
            ));
        }
        for (i, p) in self.props.iter().enumerate() {
            for k in 0..2 {
                c.range(
                    &format!("props[{i}].center_mm[{k}]"),
                    p.center_mm[k],
                    -self.room_half_width_mm,
                    self.room_half_width_mm,
                )?;
            }
            for k in 0..3 {
                c.range(
                    &format!("props[{i}].size_mm[{k}]"),
                    p.size_mm[k],
                    1.0,
                    1000.0,
                )?;
                c.range(&format!("props[{i}].color[{k}]"), p.color[k], 0.0, 1.0)?;
            }
            if p.color[2] > 0.5 * (p.color[0] + p.color[1]) {
                return Err(c.error(
                    &format!("props[{i}].color"),
                    format!("{:?}", p.color),
                    "blue <= mean(red, green): blue is reserved for the feature block",
                ));
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// controller.toml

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
    /// Bumpless switch DLBVS -> IBVS (`src/hybrid.rs`): IBVS's steps after a switch are no
    /// larger than the last DLBVS step, nor smaller than this floor. Absent = off.
    #[serde(default)]
    pub bumpless_floor_mm: Option<f64>,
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
        c.range_u64(
            "hybrid.max_consecutive_misses",
            self.hybrid.max_consecutive_misses.into(),
            1,
            1_000_000,
        )
    }
}

// ---------------------------------------------------------------------------------------------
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
    /// Loads `robot.toml`, `camera.toml`, `scene.toml` and `controller.toml` from `dir`.
    pub fn load_dir(dir: &Path) -> Result<Self, ConfigError> {
        Ok(Self {
            dir: dir.to_path_buf(),
            robot: load_validated(&dir.join("robot.toml"))?,
            camera: load_validated(&dir.join("camera.toml"))?,
            scene: load_validated(&dir.join("scene.toml"))?,
            controller: load_validated(&dir.join("controller.toml"))?,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// scenarios/*.toml

/// Which controller a scenario runs.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// IBVS alone (paper Sec. 2.1).
    Ibvs,
    /// DLBVS alone (paper Sec. 2.2).
    Dlbvs,
    /// The hybrid of Algorithm 1 (paper Sec. 2.3).
    Hvs,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Hvs, Method::Dlbvs, Method::Ibvs];

    pub fn name(self) -> &'static str {
        match self {
            Method::Ibvs => "ibvs",
            Method::Dlbvs => "dlbvs",
            Method::Hvs => "hvs",
        }
    }

    pub fn uses_ibvs(self) -> bool {
        self != Method::Dlbvs
    }

    pub fn uses_dlbvs(self) -> bool {
        self != Method::Ibvs
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown method `{s}` (expected hvs, dlbvs or ibvs)"))
    }
}

/// An image-space black rectangle shown during an inclusive iteration range.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OcclusionConfig {
    pub from_iteration: u32,
    pub to_iteration: u32,
    /// x, y, width, height in pixels (top-left origin).
    pub rect_px: [u32; 4],
}

/// Lights switched between the scene's light and another level: within the inclusive iteration
/// range the light alternates every `period_iterations / 2` iterations, starting switched.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LightChangeConfig {
    pub from_iteration: u32,
    pub to_iteration: u32,
    /// Full on/off cycle in iterations (>= 2).
    pub period_iterations: u32,
    /// Point-light intensity and ambient level while switched (0 = off; above the scene's =
    /// overexposed).
    pub intensity: f64,
    pub ambient: f64,
}

/// A physical impact: from `iteration` on, the robot sits displaced by `displacement_mm` from
/// where the actuators put it (the controller must servo the view back).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ImpactConfig {
    pub iteration: u32,
    pub displacement_mm: [f64; 2],
}

/// Random starts: `count` starts drawn uniformly in the disk `|q - q*| <= max_radius_mm`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RandomStartsConfig {
    pub count: u32,
    pub max_radius_mm: f64,
}

/// Random (start, target) pairs: targets uniform in `|q*| <= target_radius_mm`, starts uniform in
/// `|q| <= start_radius_mm`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RandomPairsConfig {
    pub count: u32,
    pub target_radius_mm: f64,
    pub start_radius_mm: f64,
}

/// One scenario: what to run, from where, for how long, with which disturbances.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Controllers to run; every start is run with each of them.
    pub methods: Vec<Method>,
    pub iterations: u32,
    /// Simulated time between two iterations (the frame period of the lockstep loop).
    pub period_s: f64,
    pub seed: u64,
    pub target_q_mm: [f64; 2],
    /// Fixed starts; each one is a run.
    #[serde(default)]
    pub start_q_mm: Vec<[f64; 2]>,
    /// Seeded random starts around the target, in addition to the fixed ones.
    pub random_starts: Option<RandomStartsConfig>,
    /// Seeded random start/target pairs, in addition to the above.
    pub random_pairs: Option<RandomPairsConfig>,
    #[serde(default)]
    pub occlusions: Vec<OcclusionConfig>,
    #[serde(default)]
    pub light_changes: Vec<LightChangeConfig>,
    /// Standard deviation of white noise on the actuated tendon displacements (paper Sec. 3.3.3).
    #[serde(default)]
    pub actuator_noise_sigma_mm: f64,
    #[serde(default)]
    pub impacts: Vec<ImpactConfig>,
    /// Camera sensor noise (standard deviation, digital numbers 0..255) on every frame and on the
    /// target image, as a real camera adds it.
    #[serde(default)]
    pub image_noise_sigma_dn: f64,
    /// Directory of robot/camera/scene/controller.toml, relative to this file.
    #[serde(default = "default_config_dir")]
    pub config_dir: PathBuf,
}

fn default_config_dir() -> PathBuf {
    PathBuf::from("..")
}

/// A validated scenario together with the configuration it runs on.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub file: PathBuf,
    pub spec: ScenarioFile,
    pub config: Config,
}

impl Scenario {
    /// Loads and validates a scenario file and the configuration directory it names.
    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        let spec: ScenarioFile = load_toml(file)?;
        let dir = file
            .parent()
            .unwrap_or(Path::new("."))
            .join(&spec.config_dir);
        let config = Config::load_dir(&dir)?;
        spec.validate_against(&Checker { file }, &config)?;
        Ok(Self {
            file: file.to_path_buf(),
            spec,
            config,
        })
    }
}

/// A name that is safe as a folder and an iceoryx2 service segment: non-empty `[A-Za-z0-9_-]`.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_')
}

impl ScenarioFile {
    fn validate_against(&self, c: &Checker<'_>, config: &Config) -> Result<(), ConfigError> {
        if !valid_name(&self.name) {
            return Err(c.error(
                "name",
                format!("{:?}", self.name),
                "non-empty [A-Za-z0-9_-]",
            ));
        }
        if self.methods.is_empty() {
            return Err(c.error(
                "methods",
                "[]",
                "one or more of \"hvs\", \"dlbvs\", \"ibvs\"",
            ));
        }
        for (i, m) in self.methods.iter().enumerate() {
            if self.methods[..i].contains(m) {
                return Err(c.error(&format!("methods[{i}]"), m.name(), "each method once"));
            }
        }
        c.range_u64("iterations", self.iterations.into(), 1, 100_000)?;
        c.range_open_min("period_s", self.period_s, 0.0, 10.0)?;
        let limit = config.robot.tendon_limit_mm;
        for k in 0..2 {
            c.range(
                &format!("target_q_mm[{k}]"),
                self.target_q_mm[k],
                -limit,
                limit,
            )?;
        }
        for (i, s) in self.start_q_mm.iter().enumerate() {
            for (k, v) in s.iter().enumerate() {
                c.range(&format!("start_q_mm[{i}][{k}]"), *v, -limit, limit)?;
            }
        }
        if let Some(r) = &self.random_starts {
            c.range_u64("random_starts.count", r.count.into(), 1, 100_000)?;
            c.range_open_min("random_starts.max_radius_mm", r.max_radius_mm, 0.0, limit)?;
        }
        if let Some(r) = &self.random_pairs {
            c.range_u64("random_pairs.count", r.count.into(), 1, 100_000)?;
            c.range(
                "random_pairs.target_radius_mm",
                r.target_radius_mm,
                0.0,
                limit,
            )?;
            c.range(
                "random_pairs.start_radius_mm",
                r.start_radius_mm,
                0.0,
                limit,
            )?;
        }
        if self.start_q_mm.is_empty() && self.random_starts.is_none() && self.random_pairs.is_none()
        {
            return Err(c.error(
                "start_q_mm",
                "[]",
                "at least one start (start_q_mm or random_starts)",
            ));
        }
        for (i, o) in self.occlusions.iter().enumerate() {
            if o.to_iteration < o.from_iteration {
                return Err(c.error(
                    &format!("occlusions[{i}].to_iteration"),
                    o.to_iteration,
                    format!(">= from_iteration ({})", o.from_iteration),
                ));
            }
            let [x, y, w, h] = o.rect_px;
            if w == 0 || h == 0 || x + w > config.camera.width_px || y + h > config.camera.height_px
            {
                return Err(c.error(
                    &format!("occlusions[{i}].rect_px"),
                    format!("{:?}", o.rect_px),
                    format!(
                        "a non-empty rectangle inside the {}x{} image",
                        config.camera.width_px, config.camera.height_px
                    ),
                ));
            }
        }
        for (i, l) in self.light_changes.iter().enumerate() {
            if l.to_iteration < l.from_iteration {
                return Err(c.error(
                    &format!("light_changes[{i}].to_iteration"),
                    l.to_iteration,
                    format!(">= from_iteration ({})", l.from_iteration),
                ));
            }
            c.range_u64(
                &format!("light_changes[{i}].period_iterations"),
                l.period_iterations.into(),
                2,
                100_000,
            )?;
            c.range(
                &format!("light_changes[{i}].intensity"),
                l.intensity,
                0.0,
                4.0,
            )?;
            c.range(&format!("light_changes[{i}].ambient"), l.ambient, 0.0, 2.0)?;
        }
        c.range(
            "actuator_noise_sigma_mm",
            self.actuator_noise_sigma_mm,
            0.0,
            1.0,
        )?;
        c.range("image_noise_sigma_dn", self.image_noise_sigma_dn, 0.0, 64.0)?;
        for (i, imp) in self.impacts.iter().enumerate() {
            c.range_u64(
                &format!("impacts[{i}].iteration"),
                imp.iteration.into(),
                1,
                self.iterations.into(),
            )?;
            for (k, v) in imp.displacement_mm.iter().enumerate() {
                c.range(
                    &format!("impacts[{i}].displacement_mm[{k}]"),
                    *v,
                    -limit,
                    limit,
                )?;
            }
        }
        Ok(())
    }
}
