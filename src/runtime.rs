//! The processes of the real-time deployment (`hvs capture`, ...), the imperative shell around
//! the same core the lockstep simulator calls. Each process opens the iceoryx2 services of its
//! instance, runs its loop on the monotonic clock, and stops cleanly on SIGINT/SIGTERM (iceoryx2's
//! node registers the handlers and `Node::wait` reports the request).

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::camera::PinholeCamera;
use crate::config::{self, Checker, Config, ConfigError, Validate};
use crate::ipc::{self, Frame, FrameHeader, IpcError, PlantStateMsg};
use crate::kinematics::{Tdcr, TendonMm};
use crate::render::{Light, Renderer, Scene};
use crate::rt::{self, Periodic, SchedConfig};

/// `rt-config/rt.toml`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    pub instance: String,
    pub config_dir: PathBuf,
    pub camera_fps: f64,
    pub control_rate_hz: f64,
    pub plant: PlantConfig,
    pub capture: SchedConfig,
    pub control: SchedConfig,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    pub start_q_mm: [f64; 2],
    pub rate_hz: f64,
}

fn check_sched(c: &Checker<'_>, section: &str, s: &SchedConfig) -> Result<(), ConfigError> {
    c.range_u64(
        &format!("{section}.fifo_priority"),
        s.fifo_priority.max(0) as u64,
        0,
        99,
    )?;
    if s.fifo_priority < 0 {
        return Err(c.error(
            &format!("{section}.fifo_priority"),
            s.fifo_priority,
            "0 ..= 99",
        ));
    }
    if let Some(cpu) = s.cpu {
        c.range_u64(&format!("{section}.cpu"), cpu as u64, 0, 1023)?;
    }
    Ok(())
}

impl Validate for RuntimeConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        if self.instance.is_empty()
            || !self
                .instance
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_')
        {
            return Err(c.error(
                "instance",
                format!("{:?}", self.instance),
                "non-empty [A-Za-z0-9_-]",
            ));
        }
        c.range_open_min("camera_fps", self.camera_fps, 0.0, 1000.0)?;
        c.range_open_min("control_rate_hz", self.control_rate_hz, 0.0, 20_000.0)?;
        c.range_open_min("plant.rate_hz", self.plant.rate_hz, 0.0, 20_000.0)?;
        for k in 0..2 {
            c.range(
                &format!("plant.start_q_mm[{k}]"),
                self.plant.start_q_mm[k],
                -100.0,
                100.0,
            )?;
        }
        check_sched(c, "capture", &self.capture)?;
        check_sched(c, "control", &self.control)
    }
}

/// Errors of the runtime processes.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("{0}")]
    Other(String),
}

/// A loaded runtime configuration with the robot/camera/scene/controller files it names.
#[derive(Debug, Clone)]
pub struct Runtime {
    pub file: PathBuf,
    pub rt: RuntimeConfig,
    pub config: Config,
}

impl Runtime {
    pub fn load(file: &Path) -> Result<Self, RuntimeError> {
        let rt: RuntimeConfig = config::load_validated(file)?;
        let dir = file.parent().unwrap_or(Path::new(".")).join(&rt.config_dir);
        let config = Config::load_dir(&dir)?;
        let limit = config.robot.tendon_limit_mm;
        let checker = Checker { file };
        for k in 0..2 {
            checker.range(
                &format!("plant.start_q_mm[{k}]"),
                rt.plant.start_q_mm[k],
                -limit,
                limit,
            )?;
        }
        ipc::check_frame_size(config.camera.width_px, config.camera.height_px)?;
        Ok(Self {
            file: file.to_path_buf(),
            rt,
            config,
        })
    }

    pub fn service(&self, topic: &str) -> String {
        ipc::service_name(&self.rt.instance, topic)
    }
}

fn period_ns(rate_hz: f64) -> u64 {
    (1e9 / rate_hz).round() as u64
}

fn port_err(what: &str) -> impl FnOnce(String) -> RuntimeError + '_ {
    move |e| RuntimeError::Other(format!("{what}: {e}"))
}

/// `hvs capture` with the renderer as the camera: every frame period, render the view at the
/// newest plant state straight into a loaned shared-memory frame and publish it. Stops after
/// `max_frames` (if given) or on SIGINT/SIGTERM. Returns the number of frames published.
pub fn capture_render(rt_cfg: &Runtime, max_frames: Option<u64>) -> Result<u64, RuntimeError> {
    let cfg = &rt_cfg.config;
    let robot = Tdcr::from_config(&cfg.robot);
    let camera = PinholeCamera::from_config(&cfg.camera);
    let mut renderer = Renderer::new(Scene::from_config(&cfg.scene, robot.length_mm), camera);
    let light = Light::from(&cfg.scene.light);
    let status = rt::setup(&rt_cfg.rt.capture);
    tracing::info!("capture: {}", status.describe());

    let (node, cleaned) = ipc::node()?;
    if cleaned > 0 {
        tracing::warn!("capture: removed the resources of {cleaned} dead node(s)");
    }
    let frames = ipc::latest_only::<Frame>(&node, &rt_cfg.service("frames"))?;
    let plant = ipc::latest_only::<PlantStateMsg>(&node, &rt_cfg.service("plant"))?;
    let publisher = frames
        .publisher_builder()
        .create()
        .map_err(|e| port_err("frames publisher")(format!("{e:?}")))?;
    let subscriber = plant
        .subscriber_builder()
        .create()
        .map_err(|e| port_err("plant subscriber")(format!("{e:?}")))?;

    let mut q_mm = TendonMm::from(rt_cfg.rt.plant.start_q_mm);
    let frame_len = renderer.frame_len();
    let mut clock = Periodic::new(rt::monotonic_ns(), period_ns(rt_cfg.rt.camera_fps));
    let mut seq = 0u64;
    while node.wait(Duration::ZERO).is_ok() && max_frames.is_none_or(|n| seq < n) {
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| port_err("plant receive")(format!("{e:?}")))?
        {
            let q = TendonMm::from(sample.q_mm);
            // A plant state that is not a finite pose inside the limits never reaches the camera.
            if robot.within_limits(&q) {
                q_mm = q;
            } else {
                tracing::warn!("capture: ignoring plant state {:?} mm", sample.q_mm);
            }
        }
        seq += 1;
        let header = FrameHeader {
            seq,
            t_capture_ns: rt::monotonic_ns(),
            width_px: camera.width_px,
            height_px: camera.height_px,
            q_mm: q_mm.into(),
        };
        let pose = robot.camera_pose(&q_mm);
        ipc::publish_frame(&publisher, header, |pixels| {
            renderer.render(&pose, &light, &mut pixels[..frame_len]);
        })?;
        rt::sleep_until_ns(clock.next_ns());
        clock.advance(rt::monotonic_ns());
    }
    Ok(seq)
}
