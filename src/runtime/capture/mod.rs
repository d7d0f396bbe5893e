//! `hvs capture`: the camera process. Every frame (camera_fps, or the camera's own pace) the
//! source writes straight into a loaned shared-memory frame, which is published and announced on
//! the frames event.

mod camera;
mod inject;

use std::path::{Path, PathBuf};

use self::camera::Camera;
use self::inject::{garble, Injector, Numbering};
use super::fault_log::{write_through, FaultLog, FaultLogFile};
use super::ports::{topic, FrameHeader, PlantStateMsg};
use super::rt;
use super::runner::{self, Flow, Schedule};
use super::task::{Clock, Monotonic, Task};
use super::{RuntimeError, RuntimeSetup};
use crate::config::period_ns;
use crate::core::frame_faults::CaptureEffects;
use crate::core::kinematics::{Tdcr, TendonMm};
use crate::core::lens::LensCamera;
use crate::io::frame_recording::{FrameRecorder, RecordedFrame};

/// Where `hvs capture` gets its frames.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureSource {
    /// Render the view at the newest plant state (the simulated camera).
    Render,
    /// Publish a recording of `hvs capture --record` again, at camera rate, with its pixels and
    /// poses; sequence numbers as recorded, capture times from this clock (so the control loop
    /// judges their freshness as live frames). Stops after the last frame.
    Replay(PathBuf),
    /// A V4L2 camera (`/dev/videoN`; the cargo feature `v4l2`, on by default), paced
    /// by the camera; frames carry the driver's capture time and the newest plant state.
    V4l2(PathBuf),
}

/// The next frame to take: its header (numbered; pixels and stamps to come) and how many
/// copies to publish (0: a fault drops it; 2: a fault duplicates it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shot {
    pub header: FrameHeader,
    pub copies: u32,
    effects: CaptureEffects,
}

/// One copy of a shot to fill: the loaned frame's header and pixels.
pub struct Slot<'a> {
    pub copy: u32,
    pub header: &'a mut FrameHeader,
    pub rgb: &'a mut [u8],
}

/// A filled slot: publish it (after `hold_until_ns`, when a fault delays it), or the source has
/// no more frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filled {
    Publish { hold_until_ns: Option<u64> },
    EndOfSource,
}

/// The camera process as a task: each frame, the newest pose and a loaned frame in, the frame
/// filled (with the plan's faults) and recorded.
pub struct CaptureTask {
    robot: Tdcr,
    camera: LensCamera,
    cam: Camera,
    recorder: Option<FrameRecorder>,
    faults: Injector,
    numbering: Numbering,
    /// Where the robot is (the newest plausible plant state; rt.toml's start before any).
    q_mm: TendonMm,
    /// Frames published (duplicates not counted).
    pub published: u64,
}

impl CaptureTask {
    /// The source opened, the recording (if any) created; frames are numbered from `clock`'s
    /// time (a capture run's epoch).
    pub fn open(
        rt_cfg: &RuntimeSetup,
        source: &CaptureSource,
        record: Option<&Path>,
        clock: &impl Clock,
    ) -> Result<Self, RuntimeError> {
        let cfg = &rt_cfg.config;
        let camera = cfg.camera.lens();
        let cam = Camera::open(rt_cfg, source)?;
        let recorder = record
            .map(|p| FrameRecorder::create(p, camera.width_px, camera.height_px))
            .transpose()?;
        Ok(Self {
            robot: Tdcr::from(&cfg.robot),
            faults: Injector::new(&rt_cfg.rt, camera.pixel_count() * 3),
            camera,
            cam,
            recorder,
            numbering: Numbering::new(clock.now_ns()),
            q_mm: TendonMm::from(rt_cfg.rt.plant.start_q_mm),
            published: 0,
        })
    }

    /// Whether the source paces itself (a real camera) or needs the camera_fps clock.
    pub fn self_paced(&self) -> bool {
        self.cam.self_paced()
    }

    /// A plant state: its pose is where the camera is, if it is a finite pose inside the limits
    /// (others never reach the camera).
    pub fn observe(&mut self, state: &PlantStateMsg) {
        let q = TendonMm::from(state.q_mm);
        if self.robot.within_limits(&q) {
            self.q_mm = q;
        } else {
            tracing::warn!("capture: ignoring plant state {:?} mm", state.q_mm);
        }
    }

    /// The next frame: numbered, its faults drawn.
    pub fn next_shot(&mut self, clock: &impl Clock) -> Shot {
        let effects = self
            .faults
            .begin_frame(self.numbering.frames + 1, clock.now_ns());
        let (epoch, seq) = self.numbering.next(&effects, clock.now_ns());
        let header = FrameHeader {
            epoch,
            seq,
            t_capture_ns: 0,
            t_published_ns: 0,
            width_px: self.camera.width_px,
            height_px: self.camera.height_px,
            q_mm: self.q_mm.into(),
        };
        let copies = if effects.dropped {
            0
        } else {
            1 + u32::from(effects.duplicated)
        };
        Shot {
            header,
            copies,
            effects,
        }
    }

    /// Takes one frame into `rgb` and stamps `h`, as the frame's faults say: a frozen camera
    /// shows the last pixels with a fresh stamp, a corrupt frame garbled pixels, a
    /// future-dated frame is stamped ahead. `Ok(false)` when the source has no more frames.
    fn take(
        &mut self,
        clock: &impl Clock,
        fx: &CaptureEffects,
        h: &mut FrameHeader,
        rgb: &mut [u8],
    ) -> Result<bool, RuntimeError> {
        if fx.frozen && self.faults.pixels_into(rgb) {
            h.t_capture_ns = clock.now_ns();
        } else {
            if !self.cam.fill(clock, &self.robot, h, rgb)? {
                return Ok(false);
            }
            self.faults.keep(rgb);
        }
        if fx.corrupt {
            garble(rgb, h.seq);
        }
        h.t_capture_ns += fx.ahead_ns;
        Ok(true)
    }

    /// Closes the recording; what capture published and injected.
    pub fn finish(mut self) -> Result<CaptureReport, RuntimeError> {
        let log = self.fault_log();
        if let Some(r) = self.recorder.take() {
            let n = r.finish()?;
            tracing::info!("capture: recorded {n} frames");
        }
        Ok(CaptureReport {
            published: self.published,
            log,
        })
    }

    /// The faults injected and the camera's bad frames so far (what the fault log's file is
    /// rewritten on).
    pub fn fault_count(&self) -> u64 {
        self.faults.count() + self.cam.driver_frames().map_or(0, |d| d.total())
    }

    /// The log so far: the plan's faults, and what the camera's driver dropped or flagged.
    pub fn fault_log(&self) -> FaultLog {
        let mut log = self.faults.fault_log();
        if let Some(d) = self.cam.driver_frames() {
            log.detect(super::fault_log::DRIVER_DROPPED, d.dropped);
            log.detect(super::fault_log::DRIVER_BAD, d.refused);
        }
        log
    }
}

impl Task for CaptureTask {
    /// A copy of `shot` to fill.
    type Input<'i> = (&'i Shot, Slot<'i>);
    type Output = Result<Filled, RuntimeError>;

    fn process(&mut self, clock: &impl Clock, (shot, slot): Self::Input<'_>) -> Self::Output {
        let Slot { copy, header, rgb } = slot;
        let rgb = &mut rgb[..self.camera.pixel_count() * 3];
        if copy > 0 {
            // The duplicate: the same frame again (header, stamp and pixels).
            self.faults.pixels_into(rgb);
            return Ok(Filled::Publish {
                hold_until_ns: None,
            });
        }
        if !self.take(clock, &shot.effects, header, rgb)? {
            return Ok(Filled::EndOfSource);
        }
        if let Some(r) = self.recorder.as_mut() {
            let f = RecordedFrame {
                seq: header.seq,
                t_capture_ns: header.t_capture_ns,
                q_mm: header.q_mm,
            };
            r.append(&f, rgb)?;
        }
        self.published += 1;
        let delay_ns = shot.effects.delay_ns;
        Ok(Filled::Publish {
            hold_until_ns: (delay_ns > 0).then(|| header.t_capture_ns.saturating_add(delay_ns)),
        })
    }
}

/// `hvs capture`: publishes frames of `source` until `max_frames`, the end of a replay, or
/// SIGINT/SIGTERM; optionally every published frame is also appended to a recording (`record`).
/// rt.toml's capture faults (fault plans) hit the frames it takes; what they hit is written
/// through to `fault_log` (if given).
pub fn capture(
    rt_cfg: &RuntimeSetup,
    source: &CaptureSource,
    record: Option<&Path>,
    max_frames: Option<u64>,
    fault_log: Option<&Path>,
) -> Result<CaptureReport, RuntimeError> {
    let mut log_file = FaultLogFile::at(fault_log);
    let mut task = CaptureTask::open(rt_cfg, source, record, &Monotonic)?;
    // A V4L2 camera's format and controls, beside the fault log in the run's folder.
    if let (Some(camera), Some(log)) = (task.cam.record(), fault_log) {
        crate::io::report::write_json(&log.with_file_name(CAMERA_RECORD), &camera)?;
    }
    let status = rt::setup(&rt_cfg.rt.capture);
    super::log_rt_status("capture", &status);
    let (ports, cleaned) = rt_cfg.join()?;
    if cleaned > 0 {
        tracing::warn!("capture: removed the resources of {cleaned} dead node(s)");
    }
    let publisher = ports.publisher(topic::FRAMES)?;
    let plant = ports.subscriber(topic::PLANT)?;
    let notifier = ports.notifier(topic::FRAMES)?;
    let self_paced = task.self_paced();
    let mut step = || -> Result<Flow, RuntimeError> {
        if max_frames.is_some_and(|n| task.published >= n) {
            return Ok(Flow::Stop);
        }
        while let Some(s) = plant.receive()? {
            task.observe(s.payload());
        }
        let shot = task.next_shot(&Monotonic);
        let mut header = shot.header;
        for copy in 0..shot.copies {
            let sent = publisher.publish_frame(header, |h, rgb| {
                let slot = Slot {
                    copy,
                    header: h,
                    rgb,
                };
                let Filled::Publish { hold_until_ns } = task.process(&Monotonic, (&shot, slot))?
                else {
                    return Ok(false);
                };
                if let Some(t) = hold_until_ns {
                    rt::sleep_until_ns(t);
                }
                // The end of the capture stage (a duplicate keeps the original's stamps).
                if copy == 0 {
                    h.t_published_ns = rt::monotonic_ns();
                }
                Ok::<bool, RuntimeError>(true)
            })?;
            let Some(sent) = sent else {
                tracing::info!("capture: end of the recording");
                return Ok(Flow::Stop);
            };
            header = sent;
            notifier.notify()?;
        }
        write_through(&mut log_file, task.fault_count(), || task.fault_log());
        Ok(Flow::Continue)
    };
    if self_paced {
        runner::self_paced(None, |_| step())?;
    } else {
        let schedule = Schedule::every(period_ns(rt_cfg.rt.camera_fps));
        runner::periodic(schedule, None, |_| step())?;
    }
    let report = task.finish()?;
    if let Some(f) = log_file.as_mut() {
        f.write(&report.log)?;
    }
    Ok(report)
}

/// A V4L2 camera's record in the run's folder, beside capture's fault log.
pub const CAMERA_RECORD: &str = "camera.json";

/// What `hvs capture` did: frames published, faults injected.
#[derive(Debug, Clone)]
pub struct CaptureReport {
    pub published: u64,
    pub log: FaultLog,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{FrameFaultConfig, FrameFaultKind};
    use crate::runtime::task::SimClock;

    const MS: u64 = 1_000_000;

    fn rt_cfg(faults: &[(FrameFaultKind, u32, f64)]) -> RuntimeSetup {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config");
        let mut cfg = RuntimeSetup::load(&dir.join("rt.toml")).expect("rt.toml loads");
        cfg.rt.frame_faults = faults
            .iter()
            .map(|&(kind, at, delay_ms)| FrameFaultConfig {
                kind,
                from_iteration: at,
                to_iteration: at,
                probability: 1.0,
                delay_ms,
                dq_mm: 0.0,
                ahead_ms: 0.0,
            })
            .collect();
        cfg
    }

    /// Takes the next frame as the runner does: each copy into its own buffer.
    fn take(
        task: &mut CaptureTask,
        clock: &SimClock,
    ) -> (Shot, Vec<(FrameHeader, Filled, Vec<u8>)>) {
        let shot = task.next_shot(clock);
        let mut copies = Vec::new();
        for copy in 0..shot.copies {
            let mut header = shot.header;
            let mut rgb = vec![0u8; crate::runtime::ports::FRAME_CAPACITY_BYTES];
            let slot = Slot {
                copy,
                header: &mut header,
                rgb: &mut rgb,
            };
            let filled = task.process(clock, (&shot, slot)).expect("a frame");
            rgb.truncate(task.camera.pixel_count() * 3);
            copies.push((header, filled, rgb));
        }
        (shot, copies)
    }

    fn view_at(cfg: &RuntimeSetup, q_mm: [f64; 2]) -> Vec<u8> {
        let robot = Tdcr::from(&cfg.config.robot);
        let mut renderer = cfg.config.renderer();
        let mut rgb = vec![0u8; renderer.frame_len()];
        renderer.render(
            &robot.camera_pose(&TendonMm::from(q_mm)),
            &cfg.config.light(),
            &mut rgb,
        );
        rgb
    }

    #[test]
    fn frames_show_the_newest_plausible_pose_numbered_and_stamped_by_the_clock() {
        let cfg = rt_cfg(&[]);
        let clock = SimClock::at(5_000 * MS);
        let mut task = CaptureTask::open(&cfg, &CaptureSource::Render, None, &clock).unwrap();
        let q = [1.5, -0.5];
        task.observe(&PlantStateMsg {
            q_mm: q,
            ..PlantStateMsg::default()
        });
        // A pose that is not finite never reaches the camera.
        task.observe(&PlantStateMsg {
            q_mm: [f64::NAN, 0.0],
            ..PlantStateMsg::default()
        });
        clock.set(5_033 * MS);
        let (shot, copies) = take(&mut task, &clock);
        assert_eq!(
            (shot.header.epoch, shot.header.seq, shot.copies),
            (5_000 * MS, 1, 1)
        );
        let (h, filled, rgb) = &copies[0];
        assert_eq!(
            *filled,
            Filled::Publish {
                hold_until_ns: None
            }
        );
        assert_eq!((h.q_mm, h.t_capture_ns), (q, 5_033 * MS));
        assert_eq!(rgb, &view_at(&cfg, q), "the renderer's view at the pose");
        let (next, _) = take(&mut task, &clock);
        assert_eq!(next.header.seq, 2);
        assert_eq!(task.finish().unwrap().published, 2);
    }

    #[test]
    fn a_plan_drops_duplicates_delays_and_garbles_the_frames_it_hits() {
        use FrameFaultKind as K;
        let cfg = rt_cfg(&[
            (K::Drop, 2, 0.0),
            (K::Duplicate, 3, 0.0),
            (K::Late, 4, 12.0),
            (K::Corrupt, 5, 0.0),
        ]);
        let clock = SimClock::ticking(0, MS);
        let mut task = CaptureTask::open(&cfg, &CaptureSource::Render, None, &clock).unwrap();
        let clean = view_at(&cfg, cfg.rt.plant.start_q_mm);
        let (_, first) = take(&mut task, &clock);
        assert_eq!(first[0].2, clean);
        let (dropped, none) = take(&mut task, &clock);
        assert_eq!((dropped.copies, none.len()), (0, 0), "frame 2 dropped");
        let (_, twice) = take(&mut task, &clock);
        assert_eq!(twice.len(), 2, "frame 3 published twice");
        assert_eq!(
            twice[0].2, twice[1].2,
            "the duplicate shows the same pixels"
        );
        let (_, late) = take(&mut task, &clock);
        let t = late[0].0.t_capture_ns;
        assert_eq!(
            late[0].1,
            Filled::Publish {
                hold_until_ns: Some(t + 12 * MS)
            }
        );
        let (_, garbled) = take(&mut task, &clock);
        assert_ne!(garbled[0].2, clean, "frame 5 garbled");
        let report = task.finish().unwrap();
        assert_eq!(report.published, 4, "every frame but the dropped one");
        let injected: u64 = report.log.injected.values().sum();
        assert_eq!(injected, 4);
        assert_eq!(report.log.frames["drop"], [2]);
    }
}
