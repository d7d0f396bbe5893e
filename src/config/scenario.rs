//! `rt-config/scenarios/*.toml: what a lockstep run does, from where, with which disturbances`.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::core::hybrid::{MethodId, Policy};
use crate::core::invariants::Limits;
use crate::core::plant::Impact;
use crate::core::render::{LightSwitch, Occluder};

use super::{load_toml, Checker, Config, ConfigError};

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

    /// The arbiter policy of the method: one estimator alone, or Algorithm 1 with fallback.
    pub fn policy(self) -> Policy {
        match self {
            Method::Ibvs => Policy::Only(MethodId::Ibvs),
            Method::Dlbvs => Policy::Only(MethodId::Dlbvs),
            Method::Hvs => Policy::Hybrid,
        }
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
    /// How a real camera's frames differ from the renderer's (`[appearance]`: exposure, white
    /// balance, blur, vignetting), on every frame and on the target image, before the noise.
    #[serde(default)]
    pub appearance: crate::core::render::appearance::Appearance,
    /// A camera streaming MJPEG at this quality (1..=100): every frame and the target image
    /// encoded and decoded again after the noise and the occluders (none: raw frames).
    #[serde(default)]
    pub jpeg_quality: Option<u8>,
    /// Rate of the simulated control task, which cycles between frames as in `hvs control`.
    #[serde(default = "default_control_rate_hz")]
    pub control_rate_hz: f64,
    /// After a frame's capture: how long the control task waits for Algorithm 1's choice before
    /// it falls back or holds (as rt.toml's `estimate_deadline_ms`).
    #[serde(default = "default_estimate_deadline_ms")]
    pub estimate_deadline_ms: f64,
    /// Modelled compute time of each estimator: its estimate of a frame reaches the control
    /// task this long after the capture (zero: at once, the paper's lockstep loop).
    #[serde(default)]
    pub latency_ms: LatencyConfig,
    /// Directory of robot/camera/scene/controller.toml, relative to this file.
    #[serde(default = "default_config_dir")]
    pub config_dir: PathBuf,
    /// Another camera.toml instead of the directory's (relative to this file): the same robot
    /// and scene seen through another camera, e.g. a calibrated lens.
    #[serde(default)]
    pub camera_file: Option<PathBuf>,
    /// Another DLBVS model card instead of controller.toml's (relative to this file), e.g. a
    /// network trained through that camera.
    #[serde(default)]
    pub model_card: Option<PathBuf>,
    /// Faults on what the controller receives of the frames (a fault plan, `rt-config/faults/`).
    #[serde(default)]
    pub frame_faults: Vec<FrameFaultConfig>,
}

/// One fault of a plan: `kind` hits each frame of `from_iteration ..= to_iteration` with
/// `probability`; `delay_ms` (late), `dq_mm` (absurd) and `ahead_ms` (future_dated) are its size.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FrameFaultConfig {
    pub kind: FrameFaultKind,
    #[serde(default = "default_from_iteration")]
    pub from_iteration: u32,
    #[serde(default = "default_to_iteration")]
    pub to_iteration: u32,
    #[serde(default = "default_probability")]
    pub probability: f64,
    #[serde(default)]
    pub delay_ms: f64,
    #[serde(default)]
    pub dq_mm: f64,
    #[serde(default)]
    pub ahead_ms: f64,
}

/// The kinds of [`crate::core::frame_faults::FrameFault`].
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FrameFaultKind {
    Drop,
    Late,
    Duplicate,
    NonFinite,
    Absurd,
    FutureDated,
    HugeSequence,
    CaptureRestart,
    /// The camera delivers the same pixels again with a fresh stamp (real processes only).
    Frozen,
    /// The frame's pixels are garbled (real processes only).
    Corrupt,
}

impl FrameFaultKind {
    /// The name in a plan file.
    pub fn name(self) -> &'static str {
        match self {
            Self::Drop => "drop",
            Self::Late => "late",
            Self::Duplicate => "duplicate",
            Self::NonFinite => "non_finite",
            Self::Absurd => "absurd",
            Self::FutureDated => "future_dated",
            Self::HugeSequence => "huge_sequence",
            Self::CaptureRestart => "capture_restart",
            Self::Frozen => "frozen",
            Self::Corrupt => "corrupt",
        }
    }
}

fn default_from_iteration() -> u32 {
    1
}

fn default_to_iteration() -> u32 {
    u32::MAX
}

fn default_probability() -> f64 {
    1.0
}

impl From<&FrameFaultConfig> for crate::core::frame_faults::PlannedFault {
    fn from(c: &FrameFaultConfig) -> Self {
        use crate::core::frame_faults::FrameFault as F;
        let fault = match c.kind {
            FrameFaultKind::Drop => F::Drop,
            FrameFaultKind::Late => F::Late {
                delay_ns: crate::config::ms_to_ns(c.delay_ms),
            },
            FrameFaultKind::Duplicate => F::Duplicate,
            FrameFaultKind::NonFinite => F::NonFinite,
            FrameFaultKind::Absurd => F::Absurd { dq_mm: c.dq_mm },
            FrameFaultKind::FutureDated => F::FutureDated {
                ahead_ns: crate::config::ms_to_ns(c.ahead_ms),
            },
            FrameFaultKind::HugeSequence => F::HugeSequence,
            FrameFaultKind::CaptureRestart => F::CaptureRestart,
            FrameFaultKind::Frozen => F::Frozen,
            FrameFaultKind::Corrupt => F::Corrupt,
        };
        Self {
            fault,
            from_iteration: c.from_iteration,
            to_iteration: c.to_iteration,
            probability: c.probability,
        }
    }
}

/// Modelled estimator compute time (ms).
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LatencyConfig {
    #[serde(default)]
    pub ibvs: f64,
    #[serde(default)]
    pub dlbvs: f64,
}

fn default_control_rate_hz() -> f64 {
    1000.0
}

fn default_estimate_deadline_ms() -> f64 {
    30.0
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
    /// The invariants a lockstep run of this scenario is held to (`core::invariants`): its
    /// tendon and step limits and completion tolerance; no deadline or numbering (the simulator
    /// has neither), and its scheduled drops as the expected misses.
    pub fn lockstep_limits(&self) -> Limits {
        let cfg = &self.config;
        Limits {
            tendon_limit_mm: cfg.robot.tendon_limit_mm,
            max_step_mm: cfg.controller.hybrid.max_step_mm,
            completion_tolerance_mm: cfg.controller.metrics.completion_tolerance_mm,
            target_q_mm: self.spec.target_q_mm,
            deadline: None,
            numbered: false,
            expected_misses: self.scheduled_drops(),
        }
    }

    /// Frames the scenario's fault plan drops for certain: its `drop` faults with probability
    /// 1, when nothing else in it can make a frame miss (None otherwise: the count is not known
    /// in advance). The last frame does not count: its miss would fall due one frame period
    /// after the run has ended.
    pub fn scheduled_drops(&self) -> Option<u64> {
        let faults = &self.spec.frame_faults;
        let all_scheduled_drops = !faults.is_empty()
            && faults
                .iter()
                .all(|f| f.kind == FrameFaultKind::Drop && f.probability >= 1.0);
        if !all_scheduled_drops {
            return None;
        }
        let n = self.spec.iterations;
        let mut hit = vec![false; n as usize + 1];
        for f in faults {
            for k in f.from_iteration.max(1)..=f.to_iteration.min(n.saturating_sub(1)) {
                hit[k as usize] = true;
            }
        }
        Some(hit.iter().filter(|h| **h).count() as u64)
    }

    /// Loads and validates a scenario file and the configuration directory it names.
    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        if super::plan_mode(file)? == super::PlanMode::Rt {
            return Err(ConfigError::Parse {
                file: file.to_path_buf(),
                field: "mode".into(),
                message: "\"rt\": a fault plan for real processes, not a scenario; run it with `hvs faults run`".into(),
            });
        }
        let spec: ScenarioFile = load_toml(file)?;
        let here = file.parent().unwrap_or(Path::new("."));
        let mut config = Config::load_dir(&here.join(&spec.config_dir))?;
        if let Some(camera) = &spec.camera_file {
            config.camera = super::CameraConfig::load(&here.join(camera))?;
        }
        if let Some(card) = &spec.model_card {
            // controller.toml's card is relative to the configuration directory: this one is
            // made relative to it too.
            config.controller.dlbvs.model_card =
                std::path::absolute(here.join(card)).map_err(|source| ConfigError::Io {
                    file: here.join(card),
                    source,
                })?;
        }
        spec.validate_against(&Checker { file }, &config)?;
        Ok(Self {
            file: file.to_path_buf(),
            spec,
            config,
        })
    }
}

impl ScenarioFile {
    fn validate_against(&self, c: &Checker<'_>, config: &Config) -> Result<(), ConfigError> {
        self.check_methods(c)?;
        self.check_timing(c)?;
        self.check_starts(c, config.robot.tendon_limit_mm)?;
        self.check_disturbances(c, config)?;
        self.check_frame_faults(c)
    }

    /// The frame faults: as in rt.toml, except that a frozen camera needs real processes.
    fn check_frame_faults(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        super::faults::check_frame_faults(c, &self.frame_faults)?;
        if let Some((i, f)) = self
            .frame_faults
            .iter()
            .enumerate()
            .find(|(_, f)| matches!(f.kind, FrameFaultKind::Frozen | FrameFaultKind::Corrupt))
        {
            return Err(c.error(
                &format!("frame_faults[{i}].kind"),
                f.kind.name(),
                "a fault of the capture process: only in rt.toml or an rt fault plan (`mode = \"rt\"`)",
            ));
        }
        Ok(())
    }

    /// Name and methods.
    fn check_methods(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.name("name", &self.name)?;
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
        Ok(())
    }

    /// Iterations and the simulated clock.
    fn check_timing(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_u64("iterations", self.iterations.into(), 1, 100_000)?;
        c.range_open_min("period_s", self.period_s, 0.0, 10.0)?;
        c.range("control_rate_hz", self.control_rate_hz, 10.0, 100_000.0)?;
        if self.control_rate_hz * self.period_s < 1.0 {
            return Err(c.error(
                "control_rate_hz",
                self.control_rate_hz,
                format!(
                    "at least one cycle per frame (1 / period_s = {:.1} Hz)",
                    1.0 / self.period_s
                ),
            ));
        }
        // The estimates of a frame must be due before the next frame is.
        let frame_ms = self.period_s * 1e3;
        if !(self.estimate_deadline_ms > 0.0 && self.estimate_deadline_ms <= frame_ms) {
            return Err(c.error(
                "estimate_deadline_ms",
                self.estimate_deadline_ms,
                format!("more than 0 and at most the frame period (period_s = {frame_ms:.1} ms)"),
            ));
        }
        c.range("latency_ms.ibvs", self.latency_ms.ibvs, 0.0, 10_000.0)?;
        c.range("latency_ms.dlbvs", self.latency_ms.dlbvs, 0.0, 10_000.0)?;
        Ok(())
    }

    /// Target and starts, within the tendon limits.
    fn check_starts(&self, c: &Checker<'_>, limit: f64) -> Result<(), ConfigError> {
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
        Ok(())
    }

    /// Occlusions inside the image, light changes, noise and impacts.
    fn check_disturbances(&self, c: &Checker<'_>, config: &Config) -> Result<(), ConfigError> {
        let limit = config.robot.tendon_limit_mm;
        for (i, o) in self.occlusions.iter().enumerate() {
            if o.to_iteration < o.from_iteration {
                return Err(c.error(
                    &format!("occlusions[{i}].to_iteration"),
                    o.to_iteration,
                    format!(">= from_iteration ({})", o.from_iteration),
                ));
            }
            let [x, y, w, h] = o.rect_px;
            let inside = |start: u32, len: u32, side: u32| {
                len > 0 && start.checked_add(len).is_some_and(|e| e <= side)
            };
            if !inside(x, w, config.camera.width_px) || !inside(y, h, config.camera.height_px) {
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
        let a = &self.appearance;
        c.range("appearance.exposure", a.exposure, 0.1, 10.0)?;
        for (k, g) in a.white_balance.iter().enumerate() {
            c.range(&format!("appearance.white_balance[{k}]"), *g, 0.1, 10.0)?;
        }
        c.range("appearance.blur_sigma_px", a.blur_sigma_px, 0.0, 10.0)?;
        c.range(
            "appearance.vignetting_corner",
            a.vignetting_corner,
            0.1,
            1.0,
        )?;
        if let Some(q) = self.jpeg_quality {
            c.range_u64("jpeg_quality", q.into(), 1, 100)?;
        }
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

impl From<&ImpactConfig> for Impact {
    fn from(c: &ImpactConfig) -> Self {
        Self {
            iteration: c.iteration,
            displacement_mm: c.displacement_mm,
        }
    }
}

impl From<&LightChangeConfig> for LightSwitch {
    fn from(c: &LightChangeConfig) -> Self {
        Self {
            from_iteration: c.from_iteration,
            to_iteration: c.to_iteration,
            period_iterations: c.period_iterations,
            intensity: c.intensity,
            ambient: c.ambient,
        }
    }
}

impl From<&OcclusionConfig> for Occluder {
    fn from(c: &OcclusionConfig) -> Self {
        let [x_px, y_px, width_px, height_px] = c.rect_px;
        Self {
            x_px,
            y_px,
            width_px,
            height_px,
        }
    }
}
