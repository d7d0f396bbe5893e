//! What a fault plan does to capture's frames (`[[frame_faults]]` in rt.toml): the frames'
//! numbering with its restarts and bogus numbers, the kept pixels a frozen or duplicated frame
//! shows again, and a garbled transfer.

use crate::core::frame_faults::{CaptureEffects, FrameFaults};
use crate::runtime::fault_log::{planned_faults, FaultLog};

/// A corrupt transfer: every byte of the frame scrambled (deterministically, by its number).
pub(super) fn garble(rgb: &mut [u8], seq: u64) {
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
pub(super) struct Numbering {
    epoch: u64,
    /// Frames taken so far.
    pub(super) frames: u64,
    /// Frames taken before the current run.
    seq_base: u64,
}

impl Numbering {
    pub(super) fn new(now_ns: u64) -> Self {
        Self {
            epoch: now_ns,
            frames: 0,
            seq_base: 0,
        }
    }

    /// (epoch, sequence number) of the next frame.
    pub(super) fn next(&mut self, fx: &CaptureEffects, now_ns: u64) -> (u64, u64) {
        if fx.restart {
            self.epoch = now_ns;
            self.seq_base = self.frames;
        }
        self.frames += 1;
        let huge = if fx.huge_sequence { u64::MAX / 2 } else { 0 };
        (self.epoch, self.frames - self.seq_base + huge)
    }
}

/// rt.toml's capture faults in progress, and the last pixels a frozen or duplicated frame
/// shows again (allocated once, only when the plan has such faults).
pub(super) struct Injector {
    pub(super) plan: Option<(FrameFaults, Vec<&'static str>)>,
    last_rgb: Vec<u8>,
    kept: bool,
    pub(super) log: FaultLog,
}

impl Injector {
    pub(super) fn new(rt: &crate::config::RuntimeConfig, frame_len: usize) -> Self {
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

    /// The faults that hit frame `k` (1-based, every frame capture takes), at `now_ns`.
    pub(super) fn begin_frame(&mut self, k: u64, now_ns: u64) -> CaptureEffects {
        let Some((f, names)) = self.plan.as_mut() else {
            return CaptureEffects::default();
        };
        f.begin_frame(u32::try_from(k).unwrap_or(u32::MAX));
        self.log.note_hits(f, names, k, now_ns);
        f.capture_effects()
    }

    /// The faults injected so far (what the fault log's file is rewritten on).
    pub(super) fn count(&self) -> u64 {
        self.plan
            .as_ref()
            .map_or(0, |(f, _)| f.injected().iter().sum())
    }

    /// The log so far: the frames each fault hit and the counts injected.
    pub(super) fn fault_log(&self) -> FaultLog {
        let mut log = self.log.clone();
        if let Some((f, names)) = &self.plan {
            log.add_injected(f, names);
        }
        log
    }

    pub(super) fn keep(&mut self, rgb: &[u8]) {
        if self.last_rgb.len() == rgb.len() {
            self.last_rgb.copy_from_slice(rgb);
            self.kept = true;
        }
    }

    /// Copies the kept pixels into `rgb`; false when none are kept.
    pub(super) fn pixels_into(&self, rgb: &mut [u8]) -> bool {
        if self.kept && self.last_rgb.len() == rgb.len() {
            rgb.copy_from_slice(&self.last_rgb);
        }
        self.kept
    }
}
