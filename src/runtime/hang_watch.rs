//! The supervisor's watch on the estimators' output: one that published nothing for
//! `[supervisor] hang_after_ms` (past its start-up grace) is hung (SIGSTOP, a deadlock, an
//! endless loop) and is to be killed, so that the crash path restarts it. It also counts the
//! estimates and capture's frames, for the status line.

use super::ports::{topic, EstimateMsg, Frame, Instance, Opening, Sub};
use super::{RuntimeError, RuntimeSetup};
use crate::config::Method;

struct Watched {
    child: &'static str,
    sub: Sub<EstimateMsg>,
    /// When its newest estimate arrived (0: none yet).
    last_ns: u64,
    /// Estimates since the last [`HangWatch::take_counts`].
    count: u64,
}

/// Capture's frames by their numbers (the latest-only service may skip some between two looks;
/// the numbers do not): frames published = newest number - the number at the window's start.
struct FrameCount {
    sub: Sub<Frame>,
    /// The capture run and the newest number seen, and the number the window started at.
    epoch: u64,
    newest_seq: u64,
    window_start_seq: u64,
}

impl FrameCount {
    fn take_new(&mut self) -> Result<(), RuntimeError> {
        while let Some(f) = self.sub.receive()? {
            let f = f.payload();
            if f.epoch != self.epoch {
                // A new capture run numbers from 1: its frames count from its first.
                (self.epoch, self.window_start_seq) = (f.epoch, f.seq.saturating_sub(1));
            }
            self.newest_seq = self.newest_seq.max(f.seq);
        }
        Ok(())
    }

    fn take_count(&mut self) -> u64 {
        let n = self.newest_seq.saturating_sub(self.window_start_seq);
        self.window_start_seq = self.newest_seq;
        n
    }
}

/// What the processes published since the last [`HangWatch::take_counts`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Counts {
    pub frames: u64,
    /// Per estimator (short names: ibvs, dlbvs).
    pub estimates: Vec<(&'static str, u64)>,
    /// A V4L2 camera's frames its driver dropped and flagged as bad, so far (None: none).
    pub camera: Option<(u64, u64)>,
}

pub struct HangWatch {
    _instance: Instance,
    watched: Vec<Watched>,
    /// None when attached to a run without capture.
    frames: Option<FrameCount>,
    hang_after_ns: u64,
    grace_ns: u64,
    /// Estimators found hung.
    pub hangs: u64,
}

impl HangWatch {
    /// The watch of `method`'s estimators; as an observer (`Opening::Existing`) it only counts
    /// what the services that exist carry.
    pub fn new(
        rt_cfg: &RuntimeSetup,
        method: Method,
        opening: Opening,
    ) -> Result<Self, RuntimeError> {
        let instance = rt_cfg.reach(opening)?;
        let mut watched = Vec::new();
        for (child, topic, used) in [
            ("infer-ibvs", topic::ESTIMATE_IBVS, method.uses_ibvs()),
            ("infer-dlbvs", topic::ESTIMATE_DLBVS, method.uses_dlbvs()),
        ] {
            if !used {
                continue;
            }
            let Some(sub) = instance.attach(topic)? else {
                continue;
            };
            watched.push(Watched {
                child,
                sub,
                last_ns: 0,
                count: 0,
            });
        }
        let frames = instance.attach(topic::FRAMES)?.map(|sub| FrameCount {
            sub,
            epoch: 0,
            newest_seq: 0,
            window_start_seq: 0,
        });
        let s = &rt_cfg.rt.supervisor;
        Ok(Self {
            _instance: instance,
            watched,
            frames,
            hang_after_ns: crate::config::ms_to_ns(s.hang_after_ms),
            grace_ns: (s.startup_grace_s * 1e9) as u64,
            hangs: 0,
        })
    }

    /// Takes the estimates that arrived and names the estimators silent for too long;
    /// `started_ns(child)` is when a running child was started (None: not running).
    pub fn check(
        &mut self,
        now_ns: u64,
        started_ns: impl Fn(&str) -> Option<u64>,
    ) -> Result<Vec<&'static str>, RuntimeError> {
        let mut hung = Vec::new();
        if let Some(f) = &mut self.frames {
            f.take_new()?;
        }
        for w in &mut self.watched {
            while w.sub.receive()?.is_some() {
                w.last_ns = now_ns;
                w.count += 1;
            }
            let Some(started) = started_ns(w.child) else {
                continue;
            };
            if self.hang_after_ns == 0 {
                continue;
            }
            let since = w.last_ns.max(started + self.grace_ns);
            if now_ns > since && now_ns - since > self.hang_after_ns {
                tracing::warn!(
                    "run: {} published nothing for {} ms: hung; killing it",
                    w.child,
                    (now_ns - w.last_ns.max(started)) / 1_000_000
                );
                self.hangs += 1;
                w.last_ns = now_ns;
                hung.push(w.child);
            }
        }
        Ok(hung)
    }

    /// Frames and estimates per estimator since the last call.
    pub fn take_counts(&mut self) -> Counts {
        Counts {
            frames: self.frames.as_mut().map_or(0, FrameCount::take_count),
            estimates: self
                .watched
                .iter_mut()
                .map(|w| {
                    let n = std::mem::take(&mut w.count);
                    (w.child.trim_start_matches("infer-"), n)
                })
                .collect(),
            camera: None,
        }
    }
}
