//! The camera side of `hvs capture`: where a frame's pixels come from (the renderer at the
//! plant's pose, a recording, or a V4L2 camera), written straight into the caller's buffer.

use super::CaptureSource;
use crate::core::driver_frames::DriverFrames;
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::render::{Light, Renderer};
use crate::io::frame_recording::FrameReplay;
use crate::runtime::ports::FrameHeader;
use crate::runtime::task::Clock;
use crate::runtime::{RuntimeError, RuntimeSetup};

/// Longest wait for a V4L2 frame before capture reports the camera as stalled.
#[cfg(feature = "v4l2")]
const V4L2_TIMEOUT_MS: i32 = 1_000;

/// The camera side of one frame: fills the pixels and completes the header.
pub(super) enum Camera {
    Render {
        renderer: Box<Renderer>,
        light: Light,
    },
    Replay(FrameReplay),
    #[cfg(feature = "v4l2")]
    V4l2(crate::io::v4l2::V4l2Camera, DriverFrames),
}

impl Camera {
    pub(super) fn open(
        rt_cfg: &RuntimeSetup,
        source: &CaptureSource,
    ) -> Result<Self, RuntimeError> {
        let cfg = &rt_cfg.config;
        let camera = cfg.camera.lens();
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
            CaptureSource::V4l2(device) => {
                // A calibrated camera streams at its sensor's size, which the calibration and the
                // working image's crop are of; an ideal pinhole at the nearest the driver offers.
                let sensor = cfg.camera.sensor();
                let (want_w, want_h) = sensor.map_or((camera.width_px, camera.height_px), |s| {
                    (s.width_px, s.height_px)
                });
                let v4l2 = crate::io::v4l2::V4l2Camera::open_with(
                    device,
                    (want_w, want_h),
                    4,
                    &rt_cfg.rt.v4l2,
                )?;
                for c in v4l2.controls_set() {
                    match c.read_back {
                        Some(v) if v == c.asked => {
                            tracing::info!("capture: v4l2.{} = {v}", c.field);
                        }
                        other => tracing::warn!(
                            "capture: v4l2.{} = {} asked, the driver reads back {}",
                            c.field,
                            c.asked,
                            other.map_or("nothing".into(), |v| v.to_string())
                        ),
                    }
                }
                let got = v4l2.format();
                if sensor.is_some() && (got.width, got.height) != (want_w, want_h) {
                    return Err(RuntimeError::SensorSize {
                        device: device.clone(),
                        got_w: got.width,
                        got_h: got.height,
                        want_w,
                        want_h,
                    });
                }
                Ok(Self::V4l2(v4l2, DriverFrames::default()))
            }
            #[cfg(not(feature = "v4l2"))]
            CaptureSource::V4l2(device) => Err(RuntimeError::NoV4l2 {
                device: device.clone(),
            }),
        }
    }

    /// Whether the source paces itself (a real camera) or needs the camera_fps clock.
    pub(super) fn self_paced(&self) -> bool {
        match self {
            Self::Render { .. } | Self::Replay(_) => false,
            #[cfg(feature = "v4l2")]
            Self::V4l2(..) => true,
        }
    }

    /// Fills `rgb` (width x height x 3) and the header's pose and time (the renderer's and the
    /// replay's from `clock`, a camera's from its driver); `Ok(false)` when the source has no
    /// more frames.
    /// What a V4L2 camera streams and had set (None for the other sources).
    pub(super) fn record(&self) -> Option<crate::io::v4l2::controls::CameraRecord> {
        match self {
            #[cfg(feature = "v4l2")]
            Self::V4l2(cam, _) => Some(cam.record()),
            _ => None,
        }
    }

    /// What a V4L2 camera's driver dropped or flagged (None for the other sources).
    pub(super) fn driver_frames(&self) -> Option<DriverFrames> {
        match self {
            #[cfg(feature = "v4l2")]
            Self::V4l2(_, counts) => Some(*counts),
            _ => None,
        }
    }

    pub(super) fn fill(
        &mut self,
        clock: &impl Clock,
        robot: &Tdcr,
        header: &mut FrameHeader,
        rgb: &mut [u8],
    ) -> Result<bool, RuntimeError> {
        match self {
            Self::Render { renderer, light } => {
                // The exposure is the moment the pose was sampled, before the render.
                header.t_capture_ns = clock.now_ns();
                let pose = robot.camera_pose(&TendonMm::from(header.q_mm));
                renderer.render(&pose, light, rgb);
                Ok(true)
            }
            Self::Replay(r) => match r.next_into(rgb)? {
                Some(f) => {
                    header.seq = f.seq;
                    header.q_mm = f.q_mm;
                    header.t_capture_ns = clock.now_ns();
                    Ok(true)
                }
                None => Ok(false),
            },
            #[cfg(feature = "v4l2")]
            Self::V4l2(cam, counts) => {
                use crate::io::v4l2::V4l2Error;
                // A buffer the driver flags as bad, a short one or an MJPEG frame that does
                // not decode is refused and counted, and the next one taken: a bad frame never
                // ends the capture.
                let (w, h) = (header.width_px, header.height_px);
                for _ in 0..cam.buffer_count() {
                    match cam.capture_into(rgb, w, h, V4L2_TIMEOUT_MS) {
                        Ok(f) => {
                            counts.frame(f.sequence);
                            header.t_capture_ns = f.t_capture_ns;
                            return Ok(true);
                        }
                        Err(
                            V4l2Error::CorruptBuffer { sequence, .. }
                            | V4l2Error::ShortBuffer { sequence, .. }
                            | V4l2Error::BadMjpeg { sequence, .. },
                        ) => counts.refused(sequence),
                        Err(e) => return Err(e.into()),
                    }
                }
                Err(RuntimeError::Camera(V4l2Error::BadFrames {
                    device: cam.device().to_path_buf(),
                    count: cam.buffer_count(),
                }))
            }
        }
    }
}
