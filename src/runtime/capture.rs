//! `hvs capture`: the camera process. Every frame (camera_fps, or the camera's own pace) the
//! source writes straight into a loaned shared-memory frame, which is published and announced on
//! the frames event.

use std::path::{Path, PathBuf};

use super::fault_log::{planned_faults, FaultLog};
use super::ports::{self, Frame, FrameHeader, PlantStateMsg};
use super::rt::{self, Periodic};
use super::{Runtime, RuntimeError};
use crate::config::period_ns;
use crate::core::camera::PinholeCamera;
use crate::core::frame_faults::{CaptureEffects, FrameFaults};
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::render::{Light, Renderer};
use crate::io::replay::{FrameRecorder, FrameReplay, RecordedFrame};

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

/// Longest wait for a V4L2 frame before capture reports the camera as stalled.
#[cfg(feature = "v4l2")]
const V4L2_TIMEOUT_MS: i32 = 1_000;

/// The camera side of one frame: fills the pixels and completes the header.
enum Camera {
    Render {
        renderer: Box<Renderer>,
        light: Light,
    },
    Replay(FrameReplay),
    #[cfg(feature = "v4l2")]
    V4l2(crate::io::v4l2::V4l2Camera),
}

impl Camera {
    fn open(rt_cfg: &Runtime, source: &CaptureSource) -> Result<Self, RuntimeError> {
        let cfg = &rt_cfg.config;
        let camera = PinholeCamera::from(&cfg.camera);
        match source {
            CaptureSource::Render => Ok(Self::Render {
                renderer: Box::new(cfg.renderer()),
                light: cfg.light(),
            }),
            CaptureSource::Replay(path) => {
                let r = FrameReplay::open(path)?;
                if let Some(cut) = r.cut() {
                    tracing::warn!(
                        "capture: {cut}: replaying the {} whole frame(s) before it",
                        r.frames()
                    );
                }
                if (r.width_px, r.height_px) != (camera.width_px, camera.height_px) {
                    return Err(RuntimeError::ReplaySize {
                        path: path.clone(),
                        got_w: r.width_px,
                        got_h: r.height_px,
                        want_w: camera.width_px,
                        want_h: camera.height_px,
                    });
                }
                Ok(Self::Replay(r))
            }
            #[cfg(feature = "v4l2")]
            CaptureSource::V4l2(device) => Ok(Self::V4l2(crate::io::v4l2::V4l2Camera::open(
                device,
                camera.width_px,
                camera.height_px,
                4,
            )?)),
            #[cfg(not(feature = "v4l2"))]
            CaptureSource::V4l2(device) => Err(RuntimeError::NoV4l2 {
                device: device.clone(),
            }),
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
            Self::Replay(r) => match r.next_into(rgb)? {
                Some(f) => {
                    header.seq = f.seq;
                    header.q_mm = f.q_mm;
                    header.t_capture_ns = rt::monotonic_ns();
                    Ok(true)
                }
                None => Ok(false),
            },
            #[cfg(feature = "v4l2")]
            Self::V4l2(cam) => {
                let f =
                    cam.capture_into(rgb, header.width_px, header.height_px, V4L2_TIMEOUT_MS)?;
                header.t_capture_ns = f.t_capture_ns;
                Ok(true)
            }
        }
    }
}

/// The newest plant state that is a finite pose inside the limits (others never reach the
/// camera), or `q_mm` unchanged.
fn newest_pose(
    subscriber: &ports::Subscriber<PlantStateMsg>,
    robot: &Tdcr,
    mut q_mm: TendonMm,
) -> Result<TendonMm, RuntimeError> {
    while let Some(sample) = ports::receive(subscriber, "plant")? {
        let q = TendonMm::from(sample.q_mm);
        if robot.within_limits(&q) {
            q_mm = q;
        } else {
            tracing::warn!("capture: ignoring plant state {:?} mm", sample.q_mm);
        }
    }
    Ok(q_mm)
}

/// `hvs capture`: publishes frames of `source` until `max_frames`, the end of a replay, or
/// SIGINT/SIGTERM; optionally every published frame is also appended to a recording (`record`).
/// rt.toml's capture faults (fault plans) hit the frames it takes.
pub fn capture(
    rt_cfg: &Runtime,
    source: &CaptureSource,
    record: Option<&Path>,
    max_frames: Option<u64>,
) -> Result<CaptureReport, RuntimeError> {
    let cfg = &rt_cfg.config;
    let robot = Tdcr::from(&cfg.robot);
    let camera = PinholeCamera::from(&cfg.camera);
    let mut cam = Camera::open(rt_cfg, source)?;
    let mut recorder = record
        .map(|p| FrameRecorder::create(p, camera.width_px, camera.height_px))
        .transpose()?;
    let status = rt::setup(&rt_cfg.rt.capture);
    super::log_rt_status("capture", &status);

    let (node, cleaned) = ports::node()?;
    if cleaned > 0 {
        tracing::warn!("capture: removed the resources of {cleaned} dead node(s)");
    }
    let (frames_name, plant_name) = (rt_cfg.service("frames"), rt_cfg.service("plant"));
    let publisher = ports::publisher(
        &ports::latest_only::<Frame>(&node, &frames_name)?,
        &frames_name,
    )?;
    let subscriber = ports::subscriber(
        &ports::latest_only::<PlantStateMsg>(&node, &plant_name)?,
        &plant_name,
    )?;
    let frames_ready = ports::wakeup(&node, &frames_name)?;
    let notifier = ports::notifier(&frames_ready, &frames_name)?;

    let mut q_mm = TendonMm::from(rt_cfg.rt.plant.start_q_mm);
    let frame_len = camera.pixel_count() * 3;
    let mut clock = Periodic::new(rt::monotonic_ns(), period_ns(rt_cfg.rt.camera_fps));
    let mut faults = Injector::new(&rt_cfg.rt, frame_len);
    let mut published = 0u64;
    let mut numbering = Numbering::new(rt::monotonic_ns());
    while ports::keep_running(&node) && max_frames.is_none_or(|n| published < n) {
        q_mm = newest_pose(&subscriber, &robot, q_mm)?;
        let fx = faults.begin_frame(numbering.frames + 1);
        let (epoch, seq) = numbering.next(&fx, rt::monotonic_ns());
        let mut header = FrameHeader {
            epoch,
            seq,
            t_capture_ns: 0,
            t_published_ns: 0,
            width_px: camera.width_px,
            height_px: camera.height_px,
            q_mm: q_mm.into(),
        };
        let copies = if fx.dropped {
            0
        } else {
            1 + u32::from(fx.duplicated)
        };
        for copy in 0..copies {
            let first = copy == 0;
            let sent = ports::publish_frame(&publisher, header, |h, pixels| {
                let rgb = &mut pixels[..frame_len];
                if !first {
                    // The duplicate: the same frame again (header, stamp and pixels).
                    faults.pixels_into(rgb);
                    return Ok(true);
                }
                if !take(&mut cam, &robot, &mut faults, &fx, h, rgb)? {
                    return Ok(false);
                }
                if let Some(r) = recorder.as_mut() {
                    let f = RecordedFrame {
                        seq: h.seq,
                        t_capture_ns: h.t_capture_ns,
                        q_mm: h.q_mm,
                    };
                    r.append(&f, rgb)?;
                }
                if fx.delay_ns > 0 {
                    rt::sleep_until_ns(h.t_capture_ns.saturating_add(fx.delay_ns));
                }
                // The end of the capture stage (a duplicate keeps the original's stamps).
                h.t_published_ns = rt::monotonic_ns();
                Ok::<bool, RuntimeError>(true)
            })?;
            let Some(sent) = sent else {
                tracing::info!("capture: end of the recording");
                return finish(recorder, published, faults);
            };
            published += u64::from(first);
            header = sent;
            ports::notify(&notifier, &frames_name)?;
        }
        if !cam.self_paced() {
            rt::sleep_until_ns(clock.next_ns());
            clock.advance(rt::monotonic_ns());
        }
    }
    finish(recorder, published, faults)
}

/// Takes one frame into `rgb` and stamps `h`, as the frame's faults say: a frozen camera shows
/// the last pixels with a fresh stamp, a corrupt frame garbled pixels, a future-dated frame is
/// stamped ahead. `Ok(false)` when
/// the source has no more frames.
fn take(
    cam: &mut Camera,
    robot: &Tdcr,
    faults: &mut Injector,
    fx: &CaptureEffects,
    h: &mut FrameHeader,
    rgb: &mut [u8],
) -> Result<bool, RuntimeError> {
    if fx.frozen && faults.pixels_into(rgb) {
        h.t_capture_ns = rt::monotonic_ns();
    } else {
        if !cam.fill(robot, h, rgb)? {
            return Ok(false);
        }
        faults.keep(rgb);
    }
    if fx.corrupt {
        garble(rgb, h.seq);
    }
    h.t_capture_ns += fx.ahead_ns;
    Ok(true)
}

/// A corrupt transfer: every byte of the frame scrambled (deterministically, by its number).
fn garble(rgb: &mut [u8], seq: u64) {
    let mut x = seq | 1;
    for b in rgb.iter_mut() {
        // xorshift64: cheap, and no picture survives it.
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *b = x as u8;
    }
}

/// The frames' numbering of this capture process: a capture run (`epoch`, its start time, so
/// frames of a restarted or replaying capture are newer than any before) and a sequence number
/// from 1; a fault may restart the run or corrupt a number.
struct Numbering {
    epoch: u64,
    /// Frames taken so far.
    frames: u64,
    /// Frames taken before the current run.
    seq_base: u64,
}

impl Numbering {
    fn new(now_ns: u64) -> Self {
        Self {
            epoch: now_ns,
            frames: 0,
            seq_base: 0,
        }
    }

    /// (epoch, sequence number) of the next frame.
    fn next(&mut self, fx: &CaptureEffects, now_ns: u64) -> (u64, u64) {
        if fx.restart {
            self.epoch = now_ns;
            self.seq_base = self.frames;
        }
        self.frames += 1;
        let huge = if fx.huge_sequence { u64::MAX / 2 } else { 0 };
        (self.epoch, self.frames - self.seq_base + huge)
    }
}

/// Closes the recording; what capture published and injected.
fn finish(
    recorder: Option<FrameRecorder>,
    published: u64,
    faults: Injector,
) -> Result<CaptureReport, RuntimeError> {
    if let Some(r) = recorder {
        let n = r.finish()?;
        tracing::info!("capture: recorded {n} frames");
    }
    let mut log = faults.log;
    if let Some((f, names)) = &faults.plan {
        log.add_injected(f, names);
    }
    Ok(CaptureReport { published, log })
}

/// What `hvs capture` did: frames published, faults injected.
#[derive(Debug, Clone)]
pub struct CaptureReport {
    pub published: u64,
    pub log: FaultLog,
}

/// rt.toml's capture faults in progress, and the last pixels a frozen or duplicated frame
/// shows again (allocated once, only when the plan has such faults).
struct Injector {
    plan: Option<(FrameFaults, Vec<&'static str>)>,
    last_rgb: Vec<u8>,
    kept: bool,
    log: FaultLog,
}

impl Injector {
    fn new(rt: &crate::config::RuntimeConfig, frame_len: usize) -> Self {
        use crate::config::FrameFaultKind as K;
        let plan = planned_faults(rt, true);
        let shows_again = rt
            .frame_faults
            .iter()
            .any(|f| matches!(f.kind, K::Frozen | K::Duplicate));
        Self {
            plan,
            last_rgb: if shows_again {
                vec![0; frame_len]
            } else {
                Vec::new()
            },
            kept: false,
            log: FaultLog::new("capture"),
        }
    }

    /// The faults that hit frame `k` (1-based, every frame capture takes).
    fn begin_frame(&mut self, k: u64) -> CaptureEffects {
        let Some((f, names)) = self.plan.as_mut() else {
            return CaptureEffects::default();
        };
        f.begin_frame(u32::try_from(k).unwrap_or(u32::MAX));
        self.log.note_hits(f, names, k, rt::monotonic_ns());
        f.capture_effects()
    }

    fn keep(&mut self, rgb: &[u8]) {
        if self.last_rgb.len() == rgb.len() {
            self.last_rgb.copy_from_slice(rgb);
            self.kept = true;
        }
    }

    /// Copies the kept pixels into `rgb`; false when none are kept.
    fn pixels_into(&self, rgb: &mut [u8]) -> bool {
        if self.kept && self.last_rgb.len() == rgb.len() {
            rgb.copy_from_slice(&self.last_rgb);
        }
        self.kept
    }
}
