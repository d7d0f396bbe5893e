//! One run of a fault plan, checked: what the matrix shows of it (its faults, where they were
//! injected and detected, the final error, recovery) and its invariants' verdicts.

use hvs::core::invariants::Verdict;

/// One run of a plan and its verdicts.
pub struct Checked {
    pub plan: String,
    pub mode: &'static str,
    pub method: &'static str,
    pub run: usize,
    pub faults: String,
    /// Faults carried out (frames hit, processes hit) where they were injected.
    pub injected: u64,
    pub misses: usize,
    pub late: u64,
    pub future: u64,
    /// What else noticed them (refused frames, restarts, guard stops), real processes only.
    pub detected: String,
    pub final_error_mm: f64,
    /// The last fault's time and when the pose entered the completion tolerance for good (s
    /// after the first decision; the simulator's: after the first frame).
    pub last_fault_s: Option<f64>,
    pub settled_s: Option<f64>,
    pub verdicts: Vec<Verdict>,
}

impl Checked {
    /// Time from the last fault to the pose settling within the tolerance (0 when it was
    /// settled before and stayed), as the matrix shows it.
    pub fn time_to_recover(&self) -> String {
        match (self.settled_s, self.last_fault_s) {
            (None, _) => "never".into(),
            (Some(_), None) => "–".into(),
            (Some(s), Some(f)) => format!("{:.2}", (s - f).max(0.0)),
        }
    }
}

impl Checked {
    pub fn holds(&self) -> bool {
        self.verdicts.iter().all(|v| v.holds)
    }

    pub fn completed(&self) -> bool {
        self.verdicts
            .iter()
            .any(|v| v.name == "servoing completes after the faults" && v.holds)
    }
}
