//! What an estimator hands the controller: one estimate for one frame, the method that made it,
//! and where its frame stands among the others ([`FrameKey`]). Plain data, the same in the
//! lockstep loop and over IPC.

use crate::core::kinematics::TendonMm;

/// Which estimator produced an estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
#[repr(u8)]
pub enum MethodId {
    Ibvs = 1,
    Dlbvs = 2,
}

impl MethodId {
    pub fn other(self) -> Self {
        match self {
            MethodId::Ibvs => MethodId::Dlbvs,
            MethodId::Dlbvs => MethodId::Ibvs,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            MethodId::Ibvs => "ibvs",
            MethodId::Dlbvs => "dlbvs",
        }
    }

    /// Index of the method in per-method arrays `[ibvs, dlbvs]`.
    pub fn slot(self) -> usize {
        match self {
            MethodId::Ibvs => 0,
            MethodId::Dlbvs => 1,
        }
    }
}

/// Where a frame stands among the others: by capture run (`epoch`, the capture process's start
/// time), then capture time; the sequence number only tells one frame's estimates from
/// another's. So a capture restart (sequence back to 1) or a replay with recorded numbers starts
/// fresh, and one bogus sequence number cannot make every later frame look old.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default)]
pub struct FrameKey {
    pub epoch: u64,
    pub t_capture_ns: u64,
    pub seq: u64,
}

/// One estimator output for one frame (plain data: the same in the lockstep loop and over IPC).
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C)]
pub struct Estimate {
    pub method: MethodId,
    /// The capture run, sequence number and capture time of the frame the estimate was
    /// computed from (see [`FrameKey`]).
    pub epoch: u64,
    pub frame_seq: u64,
    pub t_capture_ns: u64,
    /// When capture published the frame and when the estimator took it (the frame's hop
    /// between processes; both the capture time in the lockstep loop).
    pub t_published_ns: u64,
    pub t_received_ns: u64,
    /// When the estimator finished.
    pub t_done_ns: u64,
    /// The tendon step it proposes, and the same at unit gain before the step limit (what
    /// [`crate::core::estimators::StepLaw`] makes the step from; 0 when invalid).
    pub dq_mm: [f64; 2],
    pub unit_step_mm: [f64; 2],
    /// SAD of the frame against the target and whether the four features were found.
    pub sad: f64,
    pub features_found: bool,
    /// False when the estimator could not produce a step (features lost, invalid network output).
    pub valid: bool,
}

impl Estimate {
    /// The frame it belongs to.
    pub fn frame(&self) -> FrameKey {
        FrameKey {
            epoch: self.epoch,
            t_capture_ns: self.t_capture_ns,
            seq: self.frame_seq,
        }
    }
}

/// How far a unit-gain step `u_k` taken at setpoint `s_k` disagrees with an earlier one `u_j` taken
/// at `s_j`, `u_k - u_j + (s_k - s_j)`: zero when both point at the same place (a unit-gain step
/// points from its setpoint to the target), so two noisy estimates of a still target differ by
/// their noises (the noise band's innovation, the handover's offset).
pub fn innovation_mm(u_k: &[f64; 2], s_k: &TendonMm, u_j: &[f64; 2], s_j: &TendonMm) -> [f64; 2] {
    let moved = s_k - s_j;
    std::array::from_fn(|i| u_k[i] - u_j[i] + moved[i])
}

/// The estimate of the newer frame (`a` on a tie).
pub fn newer<'a>(a: Option<&'a Estimate>, b: Option<&'a Estimate>) -> Option<&'a Estimate> {
    match (a, b) {
        (Some(a), Some(b)) => Some(if b.frame() > a.frame() { b } else { a }),
        (a, b) => a.or(b),
    }
}
