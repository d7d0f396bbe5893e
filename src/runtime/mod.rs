//! The processes of the real-time deployment (`hvs capture`, ...), the imperative shell around
//! the same core the lockstep simulator calls. Each process opens the iceoryx2 services of its
//! instance, runs its loop on the monotonic clock, and stops cleanly on SIGINT/SIGTERM (iceoryx2's
//! node registers the handlers and `Node::wait` reports the request).

pub mod ports;
pub mod rt;

use std::path::{Path, PathBuf};
use std::time::Duration;

use self::ports::{Frame, FrameHeader, IpcError, PlantStateMsg};
use self::rt::Periodic;
use crate::config::{self, Checker, Config, ConfigError, RuntimeConfig};
use crate::core::camera::PinholeCamera;
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::render::{Light, Renderer, Scene};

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
            checker.range(
                &format!("target_q_mm[{k}]"),
                rt.target_q_mm[k],
                -limit,
                limit,
            )?;
        }
        ports::check_frame_size(config.camera.width_px, config.camera.height_px)?;
        Ok(Self {
            file: file.to_path_buf(),
            rt,
            config,
        })
    }

    pub fn service(&self, topic: &str) -> String {
        ports::service_name(&self.rt.instance, topic)
    }
}

/// Late cycles whose index and latency the control loop keeps (in preallocated space).
pub const LATE_CYCLES_KEPT: usize = 1024;

/// How often the telemetry thread drains the control loop's ring. Decisions come at camera
/// rate, so the ring (TELEMETRY_RING deep) holds tens of seconds; rare wake-ups keep the other
/// CPU quiet (on a VM every busy vCPU competes with the control loop's for the host).
const TELEMETRY_POLL: Duration = Duration::from_millis(20);

/// Longest a waiting consumer sleeps on its wake-up event before it checks for a stop request.
const WAKEUP_TIMEOUT: Duration = Duration::from_millis(50);

/// A rate as a whole-nanosecond period.
pub fn period_ns(rate_hz: f64) -> u64 {
    (1e9 / rate_hz).round() as u64
}

fn port_err(what: &str) -> impl FnOnce(String) -> RuntimeError + '_ {
    move |e| RuntimeError::Other(format!("{what}: {e}"))
}

/// Where `hvs capture` gets its frames.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureSource {
    /// Render the view at the newest plant state (the simulated camera).
    Render,
    /// Publish a recording of `hvs capture --record` again, at camera rate, with its pixels and
    /// poses; sequence numbers as recorded, capture times from this clock (so the control loop
    /// judges their freshness as live frames). Stops after the last frame.
    Replay(PathBuf),
    /// A V4L2 camera (`/dev/videoN`; the binary must be built with `--features v4l2`), paced
    /// by the camera; frames carry the driver's capture time and the newest plant state.
    V4l2(PathBuf),
}

/// The camera side of one frame: fills the pixels and completes the header.
enum Camera {
    Render {
        renderer: Box<Renderer>,
        light: Light,
    },
    Replay(crate::io::replay::FrameReplay),
    #[cfg(feature = "v4l2")]
    V4l2(crate::io::v4l2::V4l2Camera),
}

impl Camera {
    fn open(rt_cfg: &Runtime, source: &CaptureSource) -> Result<Self, RuntimeError> {
        let cfg = &rt_cfg.config;
        let camera = PinholeCamera::from_config(&cfg.camera);
        match source {
            CaptureSource::Render => {
                let robot = Tdcr::from_config(&cfg.robot);
                Ok(Self::Render {
                    renderer: Box::new(Renderer::new(
                        Scene::from_config(&cfg.scene, robot.length_mm),
                        camera,
                    )),
                    light: Light::from(&cfg.scene.light),
                })
            }
            CaptureSource::Replay(path) => {
                let r = crate::io::replay::FrameReplay::open(path)
                    .map_err(|e| RuntimeError::Other(e.to_string()))?;
                if (r.width_px, r.height_px) != (camera.width_px, camera.height_px) {
                    return Err(RuntimeError::Other(format!(
                        "{}: frames of {} x {} px, but camera.toml has {} x {} px",
                        path.display(),
                        r.width_px,
                        r.height_px,
                        camera.width_px,
                        camera.height_px
                    )));
                }
                Ok(Self::Replay(r))
            }
            #[cfg(feature = "v4l2")]
            CaptureSource::V4l2(device) => Ok(Self::V4l2(
                crate::io::v4l2::V4l2Camera::open(device, camera.width_px, camera.height_px, 4)
                    .map_err(|e| RuntimeError::Other(e.to_string()))?,
            )),
            #[cfg(not(feature = "v4l2"))]
            CaptureSource::V4l2(device) => Err(RuntimeError::Other(format!(
                "{}: this hvs was built without V4L2 support (cargo build --release --features v4l2)",
                device.display()
            ))),
        }
    }

    /// Whether the source paces itself (a real camera) or needs the camera_fps clock.
    fn self_paced(&self) -> bool {
        match self {
            Self::Render { .. } | Self::Replay(_) => false,
            #[cfg(feature = "v4l2")]
            Self::V4l2(_) => true,
        }
    }

    /// Fills `rgb` (width x height x 3) and the header's pose and time; `Ok(false)` when the
    /// source has no more frames.
    fn fill(
        &mut self,
        robot: &Tdcr,
        header: &mut FrameHeader,
        rgb: &mut [u8],
    ) -> Result<bool, RuntimeError> {
        match self {
            Self::Render { renderer, light } => {
                // The exposure is the moment the pose was sampled, before the render.
                header.t_capture_ns = rt::monotonic_ns();
                let pose = robot.camera_pose(&TendonMm::from(header.q_mm));
                renderer.render(&pose, light, rgb);
                Ok(true)
            }
            Self::Replay(r) => match r.next_into(rgb) {
                Ok(Some(f)) => {
                    header.seq = f.seq;
                    header.q_mm = f.q_mm;
                    header.t_capture_ns = rt::monotonic_ns();
                    Ok(true)
                }
                Ok(None) => Ok(false),
                Err(e) => Err(RuntimeError::Other(e.to_string())),
            },
            #[cfg(feature = "v4l2")]
            Self::V4l2(cam) => {
                let f = cam
                    .capture_into(rgb, header.width_px, header.height_px, V4L2_TIMEOUT_MS)
                    .map_err(|e| RuntimeError::Other(e.to_string()))?;
                header.t_capture_ns = f.t_capture_ns;
                Ok(true)
            }
        }
    }
}

/// Longest wait for a V4L2 frame before capture reports the camera as stalled.
#[cfg(feature = "v4l2")]
const V4L2_TIMEOUT_MS: i32 = 1_000;

/// `hvs capture`: every frame (camera_fps, or the camera's own pace) the source writes straight
/// into a loaned shared-memory frame, which is published and announced on the frames event.
/// Optionally every published frame is also appended to a recording (`record`). Stops after
/// `max_frames`, at the end of a replay, or on SIGINT/SIGTERM. Returns the frames published.
pub fn capture(
    rt_cfg: &Runtime,
    source: &CaptureSource,
    record: Option<&Path>,
    max_frames: Option<u64>,
) -> Result<u64, RuntimeError> {
    let cfg = &rt_cfg.config;
    let robot = Tdcr::from_config(&cfg.robot);
    let camera = PinholeCamera::from_config(&cfg.camera);
    let mut cam = Camera::open(rt_cfg, source)?;
    let mut recorder = record
        .map(|p| crate::io::replay::FrameRecorder::create(p, camera.width_px, camera.height_px))
        .transpose()
        .map_err(|e| RuntimeError::Other(e.to_string()))?;
    let status = rt::setup(&rt_cfg.rt.capture);
    tracing::info!("capture: {}", status.describe());

    let (node, cleaned) = ports::node()?;
    if cleaned > 0 {
        tracing::warn!("capture: removed the resources of {cleaned} dead node(s)");
    }
    let frames = ports::latest_only::<Frame>(&node, &rt_cfg.service("frames"))?;
    let plant = ports::latest_only::<PlantStateMsg>(&node, &rt_cfg.service("plant"))?;
    let publisher = publisher(&frames, "frames publisher")?;
    let subscriber = subscriber(&plant, "plant subscriber")?;
    let frames_ready = ports::wakeup(&node, &rt_cfg.service("frames"))?;
    let notifier = frames_ready
        .notifier_builder()
        .create()
        .map_err(|e| port_err("frames notifier")(format!("{e:?}")))?;

    let mut q_mm = TendonMm::from(rt_cfg.rt.plant.start_q_mm);
    let frame_len = camera.width_px as usize * camera.height_px as usize * 3;
    let mut clock = Periodic::new(rt::monotonic_ns(), period_ns(rt_cfg.rt.camera_fps));
    let mut published = 0u64;
    while node.wait(Duration::ZERO).is_ok() && max_frames.is_none_or(|n| published < n) {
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
        let header = FrameHeader {
            seq: published + 1,
            t_capture_ns: 0,
            width_px: camera.width_px,
            height_px: camera.height_px,
            q_mm: q_mm.into(),
        };
        let sent = ports::publish_frame(&publisher, header, |h, pixels| {
            let rgb = &mut pixels[..frame_len];
            if !cam.fill(&robot, h, rgb)? {
                return Ok(false);
            }
            if let Some(r) = recorder.as_mut() {
                let f = crate::io::replay::RecordedFrame {
                    seq: h.seq,
                    t_capture_ns: h.t_capture_ns,
                    q_mm: h.q_mm,
                };
                r.append(&f, rgb)
                    .map_err(|e| RuntimeError::Other(e.to_string()))?;
            }
            Ok::<bool, RuntimeError>(true)
        })?;
        if sent.is_none() {
            tracing::info!("capture: end of the recording");
            break;
        }
        published += 1;
        notifier
            .notify()
            .map_err(|e| port_err("frames notify")(format!("{e:?}")))?;
        if !cam.self_paced() {
            rt::sleep_until_ns(clock.next_ns());
            clock.advance(rt::monotonic_ns());
        }
    }
    if let Some(r) = recorder {
        let n = r.finish().map_err(|e| RuntimeError::Other(e.to_string()))?;
        tracing::info!("capture: recorded {n} frames");
    }
    Ok(published)
}

fn publisher<T: iceoryx2::prelude::ZeroCopySend + core::fmt::Debug + 'static>(
    factory: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        iceoryx2::prelude::ipc::Service,
        T,
        (),
    >,
    what: &str,
) -> Result<
    iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, T, ()>,
    RuntimeError,
> {
    factory
        .publisher_builder()
        .create()
        .map_err(|e| port_err(what)(format!("{e:?}")))
}

fn subscriber<T: iceoryx2::prelude::ZeroCopySend + core::fmt::Debug + 'static>(
    factory: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        iceoryx2::prelude::ipc::Service,
        T,
        (),
    >,
    what: &str,
) -> Result<
    iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, T, ()>,
    RuntimeError,
> {
    factory
        .subscriber_builder()
        .create()
        .map_err(|e| port_err(what)(format!("{e:?}")))
}

type CommandReader = (
    ports::CommandBoard,
    iceoryx2::port::reader::Reader<iceoryx2::prelude::ipc::Service, u64>,
    iceoryx2::port::reader::EntryHandle<iceoryx2::prelude::ipc::Service, u64, ports::CommandMsg>,
);

fn open_command_reader(
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    name: &str,
) -> Option<CommandReader> {
    let board = ports::open_command_board(node, name).ok()?;
    let reader = board.reader_builder().create().ok()?;
    let entry = reader
        .entry::<ports::CommandMsg>(&ports::COMMAND_KEY)
        .ok()?;
    Some((board, reader, entry))
}

/// `hvs plant`: the simulated TDCR. Position-controlled servos follow the newest command with a
/// first-order lag; actuator noise and impacts are added as in the lockstep simulator
/// ([`crate::core::plant::LockstepPlant`], clocked by plant cycles); the pose is published at
/// `plant.rate_hz`. Commands that are not finite or outside the tendon limits are refused (the
/// servos keep their last setpoint).
pub fn plant(rt_cfg: &Runtime, max_cycles: Option<u64>) -> Result<u64, RuntimeError> {
    let robot = Tdcr::from_config(&rt_cfg.config.robot);
    let (node, _) = ports::node()?;
    let states = ports::latest_only::<PlantStateMsg>(&node, &rt_cfg.service("plant"))?;
    let publ = publisher(&states, "plant publisher")?;
    // The command blackboard appears when the control process starts; until then (and if it
    // never does) the servos hold the start pose.
    let mut board: Option<CommandReader> = None;
    let mut last_cycle = 0u64;
    let mut q = TendonMm::from(rt_cfg.rt.plant.start_q_mm);
    let mut setpoint = q;
    let period = period_ns(rt_cfg.rt.plant.rate_hz);
    let tau_ns = rt_cfg.rt.plant.servo_time_constant_ms * 1e6;
    // Exact discretisation of the first-order lag over one period.
    let blend = if tau_ns > 0.0 {
        1.0 - (-(period as f64) / tau_ns).exp()
    } else {
        1.0
    };
    let pc = &rt_cfg.rt.plant;
    let mut disturbances = crate::core::plant::LockstepPlant::new(
        pc.actuator_noise_sigma_mm,
        &pc.impacts_by_cycle(),
        robot.tendon_limit_mm,
        pc.noise_seed,
    );
    let mut clock = Periodic::new(rt::monotonic_ns(), period);
    let mut cycles = 0u64;
    let mut refused = 0u64;
    while node.wait(Duration::ZERO).is_ok() && max_cycles.is_none_or(|n| cycles < n) {
        if board.is_none() && cycles.is_multiple_of(50) {
            board = open_command_reader(&node, &rt_cfg.service("command"));
        }
        if let Some((_, _, entry)) = &board {
            let c: ports::CommandMsg = *entry.get();
            if c.cycle != last_cycle {
                last_cycle = c.cycle;
                let cmd = TendonMm::from(c.q_mm);
                if robot.within_limits(&cmd) {
                    setpoint = cmd;
                } else {
                    refused += 1;
                }
            }
        }
        q += (setpoint - q) * blend;
        let cycle = u32::try_from(cycles + 1).unwrap_or(u32::MAX);
        let pose = disturbances.pose(&q, cycle);
        publ.send_copy(PlantStateMsg {
            t_ns: rt::monotonic_ns(),
            q_mm: pose.q_mm.into(),
            q_rest_mm: pose.q_rest_mm.into(),
        })
        .map_err(|e| port_err("plant send")(format!("{e:?}")))?;
        cycles += 1;
        rt::sleep_until_ns(clock.next_ns());
        clock.advance(rt::monotonic_ns());
    }
    if refused > 0 {
        tracing::warn!("plant: refused {refused} invalid command(s)");
    }
    Ok(cycles)
}

/// `hvs infer --method ibvs|dlbvs`: for every new frame, read in place from shared memory, the
/// method's estimate (with the frame's SAD and feature flag for Algorithm 1) is published on
/// `estimate-<method>`. Returns the number of estimates.
pub fn infer(
    rt_cfg: &Runtime,
    method: crate::core::hybrid::MethodId,
    max_estimates: Option<u64>,
) -> Result<u64, RuntimeError> {
    use crate::core::estimators::Estimators;
    use crate::core::hybrid::Estimate;
    let cfg = &rt_cfg.config;
    let robot = Tdcr::from_config(&cfg.robot);
    let camera = PinholeCamera::from_config(&cfg.camera);
    let mut renderer = Renderer::new(Scene::from_config(&cfg.scene, robot.length_mm), camera);
    let mut est = Estimators::new(cfg, method == crate::core::hybrid::MethodId::Dlbvs)
        .map_err(|e| RuntimeError::Other(e.to_string()))?;
    let target_q = TendonMm::from(rt_cfg.rt.target_q_mm);
    renderer.render(
        &robot.camera_pose(&target_q),
        &Light::from(&cfg.scene.light),
        est.target_rgb_mut(),
    );
    if let Err(reason) = est.refresh_target() {
        if method == crate::core::hybrid::MethodId::Ibvs {
            return Err(RuntimeError::Other(format!(
                "{}: the target view at q* = {:?} mm does not show the feature block ({reason})",
                rt_cfg.file.display(),
                rt_cfg.rt.target_q_mm
            )));
        }
    }
    let status = rt::setup(&rt_cfg.rt.infer);
    tracing::info!("infer {}: {}", method.name(), status.describe());
    let (node, _) = ports::node()?;
    let frames = ports::latest_only::<Frame>(&node, &rt_cfg.service("frames"))?;
    let topic = format!("estimate-{}", method.name());
    let estimates = ports::latest_only::<ports::EstimateMsg>(&node, &rt_cfg.service(&topic))?;
    let sub = subscriber(&frames, "frames subscriber")?;
    let publ = publisher(&estimates, "estimate publisher")?;
    let frames_ready = ports::wakeup(&node, &rt_cfg.service("frames"))?;
    let frames_event = ports::wakeup_name(&rt_cfg.service("frames"));
    let listener = frames_ready
        .listener_builder()
        .create()
        .map_err(|e| port_err("frames listener")(format!("{e:?}")))?;
    let mut last_seq = 0u64;
    let mut count = 0u64;
    while node.wait(Duration::ZERO).is_ok() && max_estimates.is_none_or(|n| count < n) {
        let Some(sample) = sub
            .receive()
            .map_err(|e| port_err("frames receive")(format!("{e:?}")))?
        else {
            // Sleep until capture announces a frame; the timeout keeps SIGINT/SIGTERM prompt.
            ports::wait_for_event(&listener, &frames_event, WAKEUP_TIMEOUT)?;
            continue;
        };
        let frame: &Frame = sample.payload();
        let q = TendonMm::from(frame.q_mm);
        let rgb = frame.rgb();
        if frame.seq <= last_seq || rgb.len() != est.target_rgb().len() || !robot.within_limits(&q)
        {
            // Repeated, reordered, wrongly sized or implausible frames never reach the estimator.
            continue;
        }
        last_seq = frame.seq;
        let obs = est.observe(rgb);
        let base = Estimate {
            method,
            frame_seq: frame.seq,
            t_capture_ns: frame.t_capture_ns,
            t_done_ns: 0,
            dq_mm: [0.0; 2],
            sad: obs.sad,
            features_found: obs.detection.is_ok(),
            valid: false,
        };
        let mut e = est.estimate(method, &q, rgb, &obs, base).estimate;
        e.t_done_ns = rt::monotonic_ns();
        publ.send_copy(ports::EstimateMsg::from(&e))
            .map_err(|err| port_err("estimate send")(format!("{err:?}")))?;
        count += 1;
    }
    Ok(count)
}

/// A cycle woken later than one period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct LateCycle {
    /// Its index among the cycles run.
    pub cycle: u64,
    /// When it was scheduled (CLOCK_MONOTONIC, ns) and how late it woke.
    pub target_ns: u64,
    pub latency_ns: u64,
}

/// Timing of a control-loop run (`control-timing.json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoopTiming {
    pub cycles: u64,
    pub period_ns: u64,
    /// Cycles woken later than one period (missed periods were skipped).
    pub overruns: u64,
    /// The first of them ([`LATE_CYCLES_KEPT`]).
    pub late_cycles_at: Vec<LateCycle>,
    pub wake_latency_us: LatencySummary,
    pub cycle_time_us: LatencySummary,
    pub rt_status: String,
    pub sched_fifo_priority: Option<i32>,
    pub bad_estimates: u64,
    /// Telemetry samples the ring to the publisher thread could not take.
    pub telemetry_dropped: u64,
}

/// cyclictest-style figures of a histogram (microseconds).
#[derive(Debug, Clone, serde::Serialize)]
pub struct LatencySummary {
    pub min: f64,
    pub mean: f64,
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub overflow: u64,
}

impl LatencySummary {
    pub fn of(h: &rt::Histogram) -> Self {
        Self {
            min: h.min_ns() as f64 / 1e3,
            mean: h.mean_ns() / 1e3,
            p50: h.percentile_us(50.0),
            p99: h.percentile_us(99.0),
            p999: h.percentile_us(99.9),
            max: h.max_ns() as f64 / 1e3,
            overflow: h.overflow(),
        }
    }
}

/// Histogram range of the loop's latency figures (larger values are counted as overflow).
/// Latency histograms cover 0..100 ms in 1 us bins (cyclictest is run with the same `-h`).
pub const HISTOGRAM_RANGE_US: usize = 100_000;

type Sub<T> = iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, T, ()>;

pub use crate::config::TELEMETRY_RING;

/// Publishes the control loop's telemetry from a non-real-time thread: iceoryx2 0.10 allocates a
/// small block per loaned sample, so samples are loaned here, never in the loop.
struct TelemetryThread {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Drop for TelemetryThread {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn telemetry_thread(
    service: String,
    depth: usize,
    mut ring: heapless::spsc::Consumer<'static, ports::TelemetryMsg, TELEMETRY_RING>,
    control_cpu: Option<usize>,
) -> Result<TelemetryThread, RuntimeError> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let flag = stop.clone();
    let handle = std::thread::Builder::new()
        .name("telemetry".into())
        .spawn(move || {
            // Not on the control loop's CPU: its wake-ups and system calls would land in the
            // loop's cycles.
            if let Some(cpu) = control_cpu {
                if let Err(e) = rt::avoid_cpu(cpu) {
                    tracing::warn!("telemetry thread: {e}; it may share the control CPU");
                }
            }
            let setup = || -> Result<_, IpcError> {
                let node = iceoryx2::prelude::NodeBuilder::new()
                    .signal_handling_mode(iceoryx2::prelude::SignalHandlingMode::Disabled)
                    .create::<iceoryx2::prelude::ipc::Service>()
                    .map_err(|e| IpcError::Service {
                        service: service.clone(),
                        message: format!("{e:?}"),
                    })?;
                let factory = ports::queued::<ports::TelemetryMsg>(&node, &service, depth)?;
                let publ = factory
                    .publisher_builder()
                    .create()
                    .map_err(|e| IpcError::Service {
                        service: service.clone(),
                        message: format!("{e:?}"),
                    })?;
                let ready = ports::wakeup(&node, &service)?;
                let notifier =
                    ready
                        .notifier_builder()
                        .create()
                        .map_err(|e| IpcError::Service {
                            service: format!("{service}/ready"),
                            message: format!("{e:?}"),
                        })?;
                Ok((node, factory, publ, ready, notifier))
            };
            let (_node, _factory, publ, _ready, notifier) = match setup() {
                Ok(v) => {
                    let _ = ready_tx.send(Ok(()));
                    v
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e.to_string()));
                    return;
                }
            };
            loop {
                let stopping = flag.load(std::sync::atomic::Ordering::Acquire);
                let mut sent = 0usize;
                while let Some(m) = ring.dequeue() {
                    match publ.send_copy(m) {
                        Ok(_) => sent += 1,
                        Err(e) => tracing::error!("telemetry: send failed: {e:?}"),
                    }
                }
                if sent > 0 {
                    if let Err(e) = notifier.notify() {
                        tracing::error!("telemetry: notify failed: {e:?}");
                    }
                }
                if stopping {
                    return;
                }
                std::thread::sleep(TELEMETRY_POLL);
            }
        })
        .map_err(|e| RuntimeError::Other(format!("telemetry thread: {e}")))?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(TelemetryThread {
            stop,
            handle: Some(handle),
        }),
        Ok(Err(e)) => Err(RuntimeError::Other(e)),
        Err(_) => Err(RuntimeError::Other("telemetry thread died".into())),
    }
}

/// The control process's loop body with everything it touches allocated up front: ports,
/// control task, histograms, the telemetry ring. [`ControlLoop::cycle`] allocates nothing
/// (tests/zero_alloc.rs): commands are written in place into the command blackboard, telemetry
/// goes through a lock-free ring to a publisher thread.
pub struct ControlLoop {
    _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    /// SIGINT/SIGTERM arrived before the first cycle.
    stop_requested: bool,
    sub_ibvs: Sub<ports::EstimateMsg>,
    sub_dlbvs: Sub<ports::EstimateMsg>,
    command: iceoryx2::port::writer::EntryHandleMut<
        iceoryx2::prelude::ipc::Service,
        u64,
        ports::CommandMsg,
    >,
    _command_writer: iceoryx2::port::writer::Writer<iceoryx2::prelude::ipc::Service, u64>,
    _command_board: ports::CommandBoard,
    telemetry: heapless::spsc::Producer<'static, ports::TelemetryMsg, TELEMETRY_RING>,
    /// Decisions the ring could not take (the publisher thread fell behind).
    pub telemetry_dropped: u64,
    _telemetry_thread: TelemetryThread,
    task: crate::core::control::ControlTask,
    pub period_ns: u64,
    /// Wake-up phase within the period (rt.toml `control.phase_us`).
    phase_ns: Option<u64>,
    wake: rt::Histogram,
    compute: rt::Histogram,
    overruns: u64,
    late_at: heapless::Vec<LateCycle, LATE_CYCLES_KEPT>,
    bad: u64,
    cycles: u64,
    decisions: u64,
}

impl ControlLoop {
    /// Opens the services and builds the control task, starting from the plant's newest state
    /// (waits up to 0.5 s for one, else rt.toml's start).
    pub fn new(rt_cfg: &Runtime, method: crate::config::Method) -> Result<Self, RuntimeError> {
        use crate::core::control::{ControlTask, ControlTiming};
        let cfg = &rt_cfg.config;
        let arbiter = crate::sim::lockstep::arbiter_config(cfg, method);
        let timing = ControlTiming {
            frame_period_ns: period_ns(rt_cfg.rt.camera_fps),
            deadline_ns: (rt_cfg.rt.estimate_deadline_ms * 1e6).round() as u64,
        };
        let (node, _) = ports::node()?;
        let est_ibvs =
            ports::latest_only::<ports::EstimateMsg>(&node, &rt_cfg.service("estimate-ibvs"))?;
        let est_dlbvs =
            ports::latest_only::<ports::EstimateMsg>(&node, &rt_cfg.service("estimate-dlbvs"))?;
        let plant_states = ports::latest_only::<PlantStateMsg>(&node, &rt_cfg.service("plant"))?;
        let sub_plant = subscriber(&plant_states, "plant subscriber")?;
        let mut start = TendonMm::from(rt_cfg.rt.plant.start_q_mm);
        let t_wait = rt::monotonic_ns();
        while rt::monotonic_ns() - t_wait < 500_000_000 {
            if let Ok(Some(s)) = sub_plant.receive() {
                start = TendonMm::from(s.q_rest_mm);
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let board = ports::create_command_board(
            &node,
            &rt_cfg.service("command"),
            ports::CommandMsg {
                cycle: 0,
                t_ns: rt::monotonic_ns(),
                q_mm: start.into(),
            },
        )?;
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| port_err("command writer")(format!("{e:?}")))?;
        let command = writer
            .entry::<ports::CommandMsg>(&ports::COMMAND_KEY)
            .map_err(|e| port_err("command entry")(format!("{e:?}")))?;
        // One ring per control loop, alive for the process (the producer needs 'static).
        let ring: &'static mut heapless::spsc::Queue<ports::TelemetryMsg, TELEMETRY_RING> =
            Box::leak(Box::new(heapless::spsc::Queue::new()));
        let (producer, consumer) = ring.split();
        let thread = telemetry_thread(
            rt_cfg.service("telemetry"),
            rt_cfg.rt.telemetry_depth,
            consumer,
            rt_cfg.rt.control.cpu,
        )?;
        let sub_ibvs = subscriber(&est_ibvs, "IBVS estimate subscriber")?;
        let sub_dlbvs = subscriber(&est_dlbvs, "DLBVS estimate subscriber")?;
        // Warm-up: the first call of each port operation initialises lazily (allocates); do it
        // here, before the loop, so that no cycle allocates.
        // (The stop check initialises iceoryx2's signal handler; a request already pending is
        // kept for the first cycle.)
        let stop_requested = ports::take_stop_request();
        let _ = sub_ibvs.receive();
        let _ = sub_dlbvs.receive();
        command.update_with_copy(ports::CommandMsg {
            cycle: 0,
            t_ns: rt::monotonic_ns(),
            q_mm: start.into(),
        });
        Ok(Self {
            sub_ibvs,
            sub_dlbvs,
            command,
            _command_writer: writer,
            _command_board: board,
            telemetry: producer,
            telemetry_dropped: 0,
            _telemetry_thread: thread,
            _node: node,
            stop_requested,
            task: ControlTask::new(arbiter, timing, start),
            period_ns: period_ns(rt_cfg.rt.control_rate_hz),
            phase_ns: rt_cfg.rt.control.phase_us.map(|us| u64::from(us) * 1_000),
            wake: rt::Histogram::new(HISTOGRAM_RANGE_US),
            compute: rt::Histogram::new(HISTOGRAM_RANGE_US),
            overruns: 0,
            late_at: heapless::Vec::new(),
            bad: 0,
            cycles: 0,
            decisions: 0,
        })
    }

    /// One cycle woken at `woke_ns`, `latency_ns` after its scheduled time. Returns false when
    /// SIGINT/SIGTERM asked the process to stop.
    pub fn cycle(&mut self, woke_ns: u64, latency_ns: u64) -> Result<bool, RuntimeError> {
        use crate::core::hybrid::{Estimate, Reason};
        self.wake.record_ns(latency_ns);
        if latency_ns > self.period_ns {
            self.overruns += 1;
            // Full after LATE_CYCLES_KEPT: the count goes on, the list stops.
            let _ = self.late_at.push(LateCycle {
                cycle: self.cycles,
                target_ns: woke_ns.saturating_sub(latency_ns),
                latency_ns,
            });
        }
        if self.stop_requested || ports::take_stop_request() {
            self.stop_requested = true;
            return Ok(false);
        }
        for sub in [&self.sub_ibvs, &self.sub_dlbvs] {
            while let Some(s) = sub
                .receive()
                .map_err(|e| port_err("estimate receive")(format!("{e:?}")))?
            {
                match Estimate::try_from(s.payload()) {
                    Ok(e) => self.task.offer(e),
                    Err(_) => self.bad += 1,
                }
            }
        }
        let out = self.task.cycle(woke_ns);
        self.command.update_with_copy(ports::CommandMsg {
            cycle: self.cycles + 1,
            t_ns: woke_ns,
            q_mm: out.command_mm.into(),
        });
        if let Some(d) = out.decision {
            self.decisions += 1;
            let applied = d.applied;
            let msg = ports::TelemetryMsg {
                seq: self.decisions,
                t_ns: woke_ns,
                frame_seq: applied.map_or(0, |e| e.frame_seq),
                t_capture_ns: applied.map_or(0, |e| e.t_capture_ns),
                t_estimate_done_ns: applied.map_or(0, |e| e.t_done_ns),
                q_target_mm: d.q_mm.into(),
                dq_mm: applied.map_or([0.0; 2], |e| e.dq_mm),
                // When holding, the SAD of the newest frame seen (NaN before any).
                sad: applied.or(self.task.newest()).map_or(f64::NAN, |e| e.sad),
                total_misses: self.task.arbiter().total_misses(),
                wake_latency_ns: latency_ns,
                cycle_time_ns: rt::monotonic_ns().saturating_sub(woke_ns),
                features_found: applied.map_or(0, |e| u8::from(e.features_found)),
                preferred: d.preferred as u8,
                applied: applied.map_or(0, |e| e.method as u8),
                reason: match d.reason {
                    Reason::Preferred => 0,
                    Reason::Fallback => 1,
                    Reason::Hold => 2,
                    Reason::Stop => 3,
                },
                _reserved: [0; 4],
            };
            if self.telemetry.enqueue(msg).is_err() {
                self.telemetry_dropped += 1;
            }
        }
        self.compute
            .record_ns(rt::monotonic_ns().saturating_sub(woke_ns));
        self.cycles += 1;
        Ok(true)
    }

    /// The periodic loop: an absolute wake-up every period (sleep, then spin the last
    /// `spin_ns`), one [`Self::cycle`] each, while `keep_going(cycles_run, now_ns)` and no stop
    /// request. Missed periods are skipped.
    pub fn run_periodic(
        &mut self,
        spin_ns: u64,
        mut keep_going: impl FnMut(u64, u64) -> bool,
    ) -> Result<(), RuntimeError> {
        let mut now = rt::monotonic_ns();
        let mut clock = match self.phase_ns {
            Some(phase_ns) => Periodic::aligned(now, self.period_ns, phase_ns),
            None => Periodic::new(now, self.period_ns),
        };
        let mut n = 0u64;
        while keep_going(n, now) {
            let woke = rt::wait_until_ns(clock.next_ns(), spin_ns);
            if !self.cycle(woke, woke.saturating_sub(clock.next_ns()))? {
                break;
            }
            n += 1;
            // One clock read per cycle serves the schedule and the stop test.
            now = rt::monotonic_ns();
            clock.advance(now);
        }
        Ok(())
    }

    /// The loop's timing so far.
    pub fn timing(&self, status: &rt::RtStatus) -> LoopTiming {
        LoopTiming {
            cycles: self.cycles,
            period_ns: self.period_ns,
            overruns: self.overruns,
            late_cycles_at: self.late_at.to_vec(),
            wake_latency_us: LatencySummary::of(&self.wake),
            cycle_time_us: LatencySummary::of(&self.compute),
            rt_status: status.describe(),
            sched_fifo_priority: status.fifo_priority,
            bad_estimates: self.bad,
            telemetry_dropped: self.telemetry_dropped,
        }
    }
}

/// `hvs control`: the real-time loop. RT setup (mlockall, SCHED_FIFO, affinity), then every
/// period an absolute wake-up and one [`ControlLoop::cycle`].
pub fn control(
    rt_cfg: &Runtime,
    method: crate::config::Method,
    max_cycles: Option<u64>,
) -> Result<LoopTiming, RuntimeError> {
    let mut lp = ControlLoop::new(rt_cfg, method)?;
    let status = rt::setup(&rt_cfg.rt.control);
    if status.best_effort.is_empty() {
        tracing::info!("control: {}", status.describe());
    } else {
        tracing::warn!("control: {}", status.describe());
    }
    let spin_ns = u64::from(rt_cfg.rt.control.spin_us) * 1_000;
    lp.run_periodic(spin_ns, |n, _| max_cycles.is_none_or(|m| n < m))?;
    Ok(lp.timing(&status))
}

/// What `hvs run` recorded.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunRecord {
    pub method: String,
    pub duration_s: f64,
    pub decisions: u64,
    /// Telemetry samples missing from the sequence (0: nothing lost).
    pub telemetry_lost: u64,
    pub estimator_restarts: u64,
    pub start_q_mm: [f64; 2],
    pub target_q_mm: [f64; 2],
    pub final_plant_q_mm: [f64; 2],
    pub final_q_error_mm: f64,
    pub task_completed: bool,
    pub completion_tolerance_mm: f64,
    /// Capture -> decision latency of applied estimates per method (ms): p50, p99.
    pub capture_to_command_ms: Vec<(String, f64, f64)>,
    #[serde(flatten)]
    pub metrics: crate::core::metrics::RunMetrics,
    pub control_timing: Option<serde_json::Value>,
}

/// One process of the runtime under supervision.
struct Child {
    name: &'static str,
    args: Vec<String>,
    /// Estimators are restarted when they die; the others end the run.
    restart: bool,
    proc: std::process::Child,
}

fn spawn(exe: &Path, args: &[String]) -> Result<std::process::Child, RuntimeError> {
    std::process::Command::new(exe)
        .args(args)
        .spawn()
        .map_err(|e| {
            RuntimeError::Other(format!(
                "cannot start {} {}: {e}",
                exe.display(),
                args.join(" ")
            ))
        })
}

fn stop_child(c: &mut Child, within: Duration) {
    if c.proc.try_wait().ok().flatten().is_some() {
        return;
    }
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(c.proc.id() as i32, libc::SIGTERM) };
    let t0 = std::time::Instant::now();
    while t0.elapsed() < within {
        if c.proc.try_wait().ok().flatten().is_some() {
            return;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    tracing::warn!("{} did not stop within {within:?}; killing it", c.name);
    let _ = c.proc.kill();
    let _ = c.proc.wait();
}

/// `hvs run`: starts plant, capture, the estimators `method` needs and control as separate
/// processes of this binary, records the telemetry until `duration_s` passes or SIGINT/SIGTERM
/// arrives, restarts a crashed estimator, then stops everything (control first, so the robot
/// holds its last command) and writes telemetry.csv, summary.json and plot.png into `out`.
pub fn run(
    rt_cfg: &Runtime,
    method: crate::config::Method,
    duration_s: f64,
    out: &Path,
) -> Result<RunRecord, RuntimeError> {
    let exe = std::env::current_exe().map_err(|e| RuntimeError::Other(e.to_string()))?;
    std::fs::create_dir_all(out)
        .map_err(|e| RuntimeError::Other(format!("{}: {e}", out.display())))?;
    let (node, cleaned) = ports::node()?;
    if cleaned > 0 {
        tracing::warn!("run: removed the resources of {cleaned} dead node(s) of an earlier run");
    }
    let telemetry = ports::queued::<ports::TelemetryMsg>(
        &node,
        &rt_cfg.service("telemetry"),
        rt_cfg.rt.telemetry_depth,
    )?;
    let plant_states = ports::latest_only::<PlantStateMsg>(&node, &rt_cfg.service("plant"))?;
    let sub_t = subscriber(&telemetry, "telemetry subscriber")?;
    let sub_p = subscriber(&plant_states, "plant subscriber")?;
    let telemetry_ready = ports::wakeup(&node, &rt_cfg.service("telemetry"))?;
    let telemetry_event = ports::wakeup_name(&rt_cfg.service("telemetry"));
    let listener = telemetry_ready
        .listener_builder()
        .create()
        .map_err(|e| port_err("telemetry listener")(format!("{e:?}")))?;

    let base = |sub: &str| {
        vec![
            sub.to_string(),
            "--config".to_string(),
            rt_cfg.file.display().to_string(),
            "--instance".to_string(),
            rt_cfg.rt.instance.clone(),
        ]
    };
    let timing_path = out.join("control-timing.json");
    let mut specs: Vec<(&'static str, Vec<String>, bool)> = vec![
        ("plant", base("plant"), false),
        ("capture", base("capture"), false),
    ];
    if method.uses_ibvs() {
        let mut a = base("infer");
        a.extend(["--method".to_string(), "ibvs".to_string()]);
        specs.push(("infer-ibvs", a, true));
    }
    if method.uses_dlbvs() {
        let mut a = base("infer");
        a.extend(["--method".to_string(), "dlbvs".to_string()]);
        specs.push(("infer-dlbvs", a, true));
    }
    let mut a = base("control");
    a.extend([
        "--method".to_string(),
        method.name().to_string(),
        "--timing-out".to_string(),
        timing_path.display().to_string(),
    ]);
    specs.push(("control", a, false));
    let mut children = Vec::with_capacity(specs.len());
    for (name, args, restart) in specs {
        let proc = spawn(&exe, &args)?;
        children.push(Child {
            name,
            args,
            restart,
            proc,
        });
    }

    let t0 = rt::monotonic_ns();
    let mut rec = Recording::new(rt_cfg.rt.plant.start_q_mm);
    let mut restarts = 0u64;
    let mut failure = None;
    let drain = |rec: &mut Recording| {
        while let Ok(Some(s)) = sub_p.receive() {
            rec.plant_q_mm = s.q_rest_mm;
        }
        while let Ok(Some(s)) = sub_t.receive() {
            rec.push(*s.payload());
        }
    };
    while node.wait(Duration::ZERO).is_ok() && (rt::monotonic_ns() - t0) as f64 * 1e-9 < duration_s
    {
        // Woken by the control process's telemetry; the timeout bounds how late a crashed
        // child or SIGINT is noticed.
        ports::wait_for_event(&listener, &telemetry_event, WAKEUP_TIMEOUT)?;
        drain(&mut rec);
        for c in children.iter_mut() {
            if let Ok(Some(status)) = c.proc.try_wait() {
                if c.restart {
                    tracing::warn!("run: {} exited ({status}); restarting it", c.name);
                    c.proc = spawn(&exe, &c.args)?;
                    restarts += 1;
                } else if failure.is_none() {
                    failure = Some(format!("{} exited ({status})", c.name));
                }
            }
        }
        if failure.is_some() {
            break;
        }
    }
    // Control first: the plant keeps the last command it received.
    for name in ["control", "infer-ibvs", "infer-dlbvs", "capture", "plant"] {
        if let Some(c) = children.iter_mut().find(|c| c.name == name) {
            stop_child(c, Duration::from_secs(1));
        }
    }
    drain(&mut rec);
    let elapsed_s = (rt::monotonic_ns() - t0) as f64 * 1e-9;
    if let Some(f) = failure {
        return Err(RuntimeError::Other(format!("run stopped: {f}")));
    }
    record_run(rt_cfg, method, &rec, restarts, elapsed_s, &timing_path, out)
}

/// The recorder's copy of the control loop's telemetry, each sample beside the plant's
/// newest state when it arrived.
struct Recording {
    rows: Vec<ports::TelemetryMsg>,
    plant_at: Vec<[f64; 2]>,
    /// The plant's newest tendon displacements (mm).
    plant_q_mm: [f64; 2],
    /// Samples missing from the sequence.
    lost: u64,
}

impl Recording {
    fn new(start_q_mm: [f64; 2]) -> Self {
        Self {
            rows: Vec::new(),
            plant_at: Vec::new(),
            plant_q_mm: start_q_mm,
            lost: 0,
        }
    }

    fn push(&mut self, m: ports::TelemetryMsg) {
        let expected = self.rows.last().map_or(1, |r| r.seq + 1);
        self.lost += m.seq.saturating_sub(expected);
        self.rows.push(m);
        self.plant_at.push(self.plant_q_mm);
    }
}

fn record_run(
    rt_cfg: &Runtime,
    method: crate::config::Method,
    rec: &Recording,
    restarts: u64,
    duration_s: f64,
    timing_path: &Path,
    out: &Path,
) -> Result<RunRecord, RuntimeError> {
    let (rows, plant_at, final_q, lost) = (&rec.rows, &rec.plant_at, rec.plant_q_mm, rec.lost);
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e: std::io::Error| RuntimeError::Other(format!("{}: {e}", p.display()))
    };
    let target = TendonMm::from(rt_cfg.rt.target_q_mm);
    let name = |m: u8| match m {
        1 => "ibvs",
        2 => "dlbvs",
        _ => "none",
    };
    let reason = |r: u8| match r {
        0 => "preferred",
        1 => "fallback",
        2 => "hold",
        _ => "stop",
    };
    let mut csv = String::from(
        "seq,t_s,frame_seq,capture_to_decision_ms,q1_mm,q2_mm,dq1_mm,dq2_mm,sad,features_found,\
preferred,applied,reason,total_misses,wake_latency_us,cycle_time_us,q1_plant_mm,q2_plant_mm\n",
    );
    let t_first = rows.first().map_or(0, |r| r.t_ns);
    let mut samples = Vec::with_capacity(rows.len());
    let mut latency: Vec<(u8, f64)> = Vec::new();
    let mut plot_rows = Vec::with_capacity(rows.len());
    for (r, q_plant) in rows.iter().zip(plant_at) {
        let lat_ms = if r.applied != 0 {
            (r.t_ns.saturating_sub(r.t_capture_ns)) as f64 * 1e-6
        } else {
            f64::NAN
        };
        if r.applied != 0 {
            latency.push((r.applied, lat_ms));
        }
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.seq,
            (r.t_ns - t_first) as f64 * 1e-9,
            r.frame_seq,
            lat_ms,
            r.q_target_mm[0],
            r.q_target_mm[1],
            r.dq_mm[0],
            r.dq_mm[1],
            r.sad,
            r.features_found,
            name(r.preferred),
            name(r.applied),
            reason(r.reason),
            r.total_misses,
            r.wake_latency_ns as f64 * 1e-3,
            r.cycle_time_ns as f64 * 1e-3,
            q_plant[0],
            q_plant[1],
        ));
        samples.push(crate::core::metrics::IterationSample {
            sad: r.sad,
            dq_mm: r.dq_mm,
            q_error_after_mm: (TendonMm::from(*q_plant) - target).amax(),
        });
        plot_rows.push(crate::io::report::PlotRow {
            iteration: r.seq as u32,
            sad: r.sad,
            q_mm: *q_plant,
            dq_mm: r.dq_mm,
            applied: match r.applied {
                1 => Some(crate::core::hybrid::MethodId::Ibvs),
                2 => Some(crate::core::hybrid::MethodId::Dlbvs),
                _ => None,
            },
        });
    }
    let csv_path = out.join("telemetry.csv");
    std::fs::write(&csv_path, csv).map_err(io(&csv_path))?;
    let m = &rt_cfg.config.controller.metrics;
    let metrics =
        crate::core::metrics::compute(&samples, m.sad_converged, m.completion_tolerance_mm);
    let final_err = (TendonMm::from(final_q) - target).amax();
    let mut per_method = Vec::new();
    for (id, label) in [(1u8, "ibvs"), (2u8, "dlbvs")] {
        let mut v: Vec<f64> = latency.iter().filter(|l| l.0 == id).map(|l| l.1).collect();
        if !v.is_empty() {
            v.sort_by(f64::total_cmp);
            per_method.push((
                label.to_string(),
                crate::io::report::percentile(&v, 50.0),
                crate::io::report::percentile(&v, 99.0),
            ));
        }
    }
    let control_timing = std::fs::read_to_string(timing_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let record = RunRecord {
        method: method.name().to_string(),
        duration_s,
        decisions: rows.len() as u64,
        telemetry_lost: lost,
        estimator_restarts: restarts,
        start_q_mm: rt_cfg.rt.plant.start_q_mm,
        target_q_mm: rt_cfg.rt.target_q_mm,
        final_plant_q_mm: final_q,
        final_q_error_mm: final_err,
        task_completed: final_err < m.completion_tolerance_mm,
        completion_tolerance_mm: m.completion_tolerance_mm,
        capture_to_command_ms: per_method,
        metrics,
        control_timing,
    };
    crate::io::report::write_json(&out.join("summary.json"), &record)
        .map_err(|e| RuntimeError::Other(e.to_string()))?;
    let run = crate::io::report::PlotRun {
        label: format!("{} (runtime)", method.name().to_uppercase()),
        target_q_mm: rt_cfg.rt.target_q_mm,
        rows: plot_rows,
    };
    crate::io::report::plot_runs(&out.join("plot.png"), "hvs run", &[run])
        .map_err(|e| RuntimeError::Other(e.to_string()))?;
    Ok(record)
}

/// What [`measure_control_latency`] measured.
pub struct LatencyRun {
    /// Wake-up latency of every cycle (the figure cyclictest measures).
    pub wake: rt::Histogram,
    /// CLOCK_MONOTONIC from the loop's start to its end (ns).
    pub window_ns: (u64, u64),
    /// The loop's own figures (late cycles, cycle time, RT status), as `hvs control` reports.
    pub timing: LoopTiming,
}

/// Runs the real control loop (real services, no estimators) at `control_rate_hz` for
/// `duration_s` on a thread scheduled per rt.toml's `[control]` section, and returns its wake-up
/// latency. With `start_at_ns` the loop starts at that CLOCK_MONOTONIC time (after its set-up),
/// so its window can be lined up with another measurement's.
pub fn measure_control_latency(
    rt_cfg: &Runtime,
    duration_s: f64,
    start_at_ns: Option<u64>,
) -> Result<LatencyRun, RuntimeError> {
    let rt_cfg = rt_cfg.clone();
    std::thread::spawn(move || -> Result<LatencyRun, RuntimeError> {
        let mut lp = ControlLoop::new(&rt_cfg, crate::config::Method::Hvs)?;
        let status = rt::setup(&rt_cfg.rt.control);
        if let Some(t) = start_at_ns {
            rt::sleep_until_ns(t);
        }
        let t_start = rt::monotonic_ns();
        let t_end = t_start + (duration_s * 1e9) as u64;
        let spin_ns = u64::from(rt_cfg.rt.control.spin_us) * 1_000;
        lp.run_periodic(spin_ns, |_, now| now < t_end)?;
        Ok(LatencyRun {
            window_ns: (t_start, t_end),
            timing: lp.timing(&status),
            wake: lp.wake,
        })
    })
    .join()
    .map_err(|_| RuntimeError::Other("latency thread panicked".into()))?
}
