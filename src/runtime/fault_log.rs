//! What a process of a fault run injected and detected (`faults-<process>.json`, written by
//! `hvs capture` / `hvs infer` / `hvs plant --fault-log FILE` through the run, each time a
//! count changes, and once more when they stop), so that the fault matrix counts each fault
//! where it happened, and a process killed by SIGKILL leaves its log up to its last fault.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::core::frame_faults::FrameFaults;

/// Counts by name (fault kinds injected, refusals detected).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FaultLog {
    pub process: String,
    pub injected: BTreeMap<String, u64>,
    pub detected: BTreeMap<String, u64>,
    /// The frames (numbered as this process took them, from 1) each injected kind hit, the
    /// first [`MAX_LISTED_FRAMES`] of them.
    #[serde(default)]
    pub frames: BTreeMap<String, Vec<u64>>,
    /// When the latest fault hit (CLOCK_MONOTONIC ns).
    #[serde(default)]
    pub last_hit_ns: Option<u64>,
}

/// Frames listed per fault kind in a fault log.
pub const MAX_LISTED_FRAMES: usize = 10_000;

impl FaultLog {
    pub fn new(process: &str) -> Self {
        Self {
            process: process.to_string(),
            ..Self::default()
        }
    }

    /// Adds each planned fault's hits under its kind's name.
    pub fn add_injected(&mut self, faults: &FrameFaults, kinds: &[&'static str]) {
        for (name, n) in kinds.iter().zip(faults.injected()) {
            *self.injected.entry((*name).to_string()).or_default() += n;
        }
    }

    /// Notes that the current frame `k` of `faults`, taken at `now_ns`, was hit by its kinds
    /// in `kinds`.
    pub fn note_hits(&mut self, faults: &FrameFaults, kinds: &[&'static str], k: u64, now_ns: u64) {
        let hits = faults.hits();
        if hits != 0 {
            self.last_hit_ns = Some(now_ns);
        }
        let hit = kinds
            .iter()
            .enumerate()
            .filter(|(i, _)| hits & (1 << i) != 0);
        for (_, name) in hit {
            let list = self.frames.entry((*name).to_string()).or_default();
            if list.len() < MAX_LISTED_FRAMES {
                list.push(k);
            }
        }
    }

    pub fn detect(&mut self, what: &str, n: u64) {
        if n > 0 {
            *self.detected.entry(what.to_string()).or_default() += n;
        }
    }
}

/// What capture's fault log calls the frames a V4L2 camera's driver dropped (gaps in its
/// numbering) and flagged as bad.
pub const DRIVER_DROPPED: &str = "driver_dropped_frames";
pub const DRIVER_BAD: &str = "driver_bad_frames";

/// The camera's dropped and bad frames as capture's fault log at `path` has them so far
/// (written through, so current to the last one); None when there is no log or neither.
pub fn camera_frames(path: &Path) -> Option<(u64, u64)> {
    let log: FaultLog = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    let get = |k: &str| log.detected.get(k).copied().unwrap_or(0);
    let counts = (get(DRIVER_DROPPED), get(DRIVER_BAD));
    (counts != (0, 0)).then_some(counts)
}

/// A process's fault log on disk, written through: rewritten whole (under a temporary name,
/// then renamed) each time the process's count of faults and refusals changes, so that the
/// file always holds the log up to the last fault, whenever the process dies.
#[derive(Debug)]
pub struct FaultLogFile {
    path: PathBuf,
    /// The count the file was last written at.
    written: Option<u64>,
    /// The last write failed (reported once).
    failing: bool,
}

impl FaultLogFile {
    pub fn new(path: &Path) -> Self {
        Self {
            path: path.to_path_buf(),
            written: None,
            failing: false,
        }
    }

    /// Opens the file of `path` (None: the process keeps no log).
    pub fn at(path: Option<&Path>) -> Option<Self> {
        path.map(Self::new)
    }

    /// Writes `log()` when `count` (the process's faults and refusals so far, never falling)
    /// differs from the count last written; the first call always writes.
    pub fn update(
        &mut self,
        count: u64,
        log: impl FnOnce() -> FaultLog,
    ) -> Result<(), crate::io::report::ReportError> {
        if self.written == Some(count) {
            return Ok(());
        }
        self.write(&log())?;
        self.written = Some(count);
        Ok(())
    }

    /// Writes `log` now (the final log, when the process stops).
    pub fn write(&mut self, log: &FaultLog) -> Result<(), crate::io::report::ReportError> {
        let mut text = serde_json::to_vec_pretty(log).map_err(|source| {
            crate::io::report::ReportError::Json {
                path: self.path.clone(),
                source,
            }
        })?;
        text.push(b'\n');
        crate::io::report::write_replacing(&self.path, &text)
    }
}

/// Updates `file` (if any) from a task's count and log: the call of a process's loop. A log
/// that cannot be written (a full disk) does not stop the process it describes: the failure is
/// logged once (again after a write succeeds), the write tried again at the next change, and
/// the final write at the process's end still reports an error.
pub fn write_through(file: &mut Option<FaultLogFile>, count: u64, log: impl FnOnce() -> FaultLog) {
    let Some(f) = file else {
        return;
    };
    match f.update(count, log) {
        Ok(()) => f.failing = false,
        Err(e) if !f.failing => {
            f.failing = true;
            tracing::warn!(
                "{:#}: the fault log is not current until a write succeeds",
                super::error_chain(&e)
            );
        }
        Err(_) => {}
    }
}

/// The frame faults of rt.toml that `hvs capture` (`in_capture`) or an estimator injects, with
/// their kinds' names; None when there are none.
pub fn planned_faults(
    rt: &crate::config::RuntimeConfig,
    in_capture: bool,
) -> Option<(FrameFaults, Vec<&'static str>)> {
    use crate::core::frame_faults::PlannedFault;
    let (plan, names): (Vec<PlannedFault>, Vec<&'static str>) = rt
        .frame_faults
        .iter()
        .map(|f| (PlannedFault::from(f), f.kind.name()))
        .filter(|(p, _)| p.fault.in_capture() == in_capture)
        .unzip();
    // Capture and estimators draw from streams of their own.
    let seed = rt.fault_seed ^ u64::from(in_capture);
    (!plan.is_empty()).then(|| (FrameFaults::new(&plan, seed), names))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_file_is_rewritten_only_when_the_count_changes() {
        let dir = std::env::temp_dir().join(format!("hvs-fault-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("faults-capture.json");
        let mut file = FaultLogFile::new(&path);
        let mut log = FaultLog::new("capture");
        file.update(0, || log.clone()).unwrap();
        let read = |p: &Path| -> FaultLog {
            serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
        };
        assert_eq!(read(&path), log, "the first call writes");
        log.injected.insert("drop".into(), 1);
        let mut called = false;
        file.update(0, || {
            called = true;
            log.clone()
        })
        .unwrap();
        assert!(!called, "the same count: no rewrite");
        file.update(1, || log.clone()).unwrap();
        assert_eq!(read(&path).injected["drop"], 1);
        let leftovers: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(leftovers.len(), 1, "no temporary file left: {leftovers:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_cameras_dropped_and_bad_frames_are_read_from_captures_log() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("faults-capture.json");
        assert_eq!(camera_frames(&path), None, "no log");
        let mut log = FaultLog::new("capture");
        FaultLogFile::new(&path).write(&log).unwrap();
        assert_eq!(camera_frames(&path), None, "nothing counted");
        log.detect(DRIVER_DROPPED, 4);
        log.detect(DRIVER_BAD, 1);
        FaultLogFile::new(&path).write(&log).unwrap();
        assert_eq!(camera_frames(&path), Some((4, 1)));
    }

    #[test]
    fn a_log_that_cannot_be_written_does_not_stop_the_process_and_catches_up() {
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("not-yet");
        let path = folder.join("faults-capture.json");
        let mut file = Some(FaultLogFile::new(&path));
        let mut log = FaultLog::new("capture");
        log.injected.insert("drop".into(), 1);
        write_through(&mut file, 1, || log.clone());
        assert!(
            file.as_ref().unwrap().failing,
            "the write failed, and was reported"
        );
        std::fs::create_dir(&folder).unwrap();
        log.injected.insert("drop".into(), 2);
        write_through(&mut file, 2, || log.clone());
        assert!(!file.as_ref().unwrap().failing);
        let back: FaultLog =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(back.injected["drop"], 2, "current again at the next change");
    }
}
