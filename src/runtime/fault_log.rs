//! What a process of a fault run injected and detected (`faults-<process>.json`, written by
//! `hvs capture` / `hvs infer --fault-log FILE` when they stop), so that the fault matrix counts
//! each fault where it happened.

use std::collections::BTreeMap;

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
