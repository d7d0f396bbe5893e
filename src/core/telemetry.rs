//! One decision of the control task as its telemetry records it: one row type for the lockstep
//! simulator and the real-time runtime alike, written to and read from `telemetry.csv` through
//! one table of columns (`io::telemetry`). What a mode does not record stays at its default
//! (NaN for a measurement, 0 for a count, empty for a name); each mode writes its own columns.

use std::borrow::Cow;

use crate::core::hybrid::{MethodId, Reason};

/// The latency stages of an applied decision, capture to command (us; DESIGN.md "Real-time
/// runtime"): capture (exposure to frame published), hop (to taken by the estimator), estimate
/// (to estimate done), wait (to the control cycle that applied it woke), decide (to command
/// written). They add up to `capture_to_command_us` exactly.
pub const STAGES: [&str; 5] = ["capture", "hop", "estimate", "wait", "decide"];

/// One decision.
#[derive(Debug, Clone, PartialEq)]
pub struct DecisionRow {
    /// Lockstep: the decided frame's iteration, 1-based (column `iteration`).
    pub iteration: u32,
    /// Runtime: the decision's number, from 1 (again after a control restart; column `seq`).
    pub seq: u64,
    /// Lockstep: the frame's simulated capture time (the decision's time when it decided no
    /// frame); runtime: the decision's time after the run's first decision (s).
    pub t_s: f64,
    /// The decided frame's sequence number (0: none).
    pub frame_seq: u64,
    /// The setpoint before the decision, and the step it applied (0 when holding): the
    /// setpoint after is `q_mm + dq_mm`.
    pub q_mm: [f64; 2],
    pub dq_mm: [f64; 2],
    /// Where the robot really was: lockstep, the rendered pose (setpoint, impacts, actuator
    /// noise); runtime, the plant's newest rest pose when the decision arrived.
    pub q_plant_mm: [f64; 2],
    /// Where the robot rests, without the actuator noise no controller can remove: lockstep,
    /// setpoint and impacts (not a column of its file); runtime, the plant's rest pose (the
    /// same as `q_plant_mm`).
    pub q_rest_mm: [f64; 2],
    /// SAD of the decided frame (runtime, holding: of the newest frame seen); NaN before any.
    pub sad: f64,
    pub features_found: bool,
    /// Algorithm 1's choice (or the only method).
    pub preferred: MethodId,
    /// The method whose estimate was applied; None when holding.
    pub applied: Option<MethodId>,
    pub reason: Reason,
    /// Lockstep: why the preferred estimate was not used (empty when it was), or `bumpless`.
    pub detail: Cow<'static, str>,
    /// Lockstep: RMS feature error (px) when IBVS ran on found features; the frame's light and
    /// whether an occluder covered it.
    pub feature_error_px: f64,
    pub light_intensity: f64,
    pub occluded: bool,
    /// Lockstep, fault plans: the plan's faults that hit the decided frame (bit k: fault k).
    pub faults: u16,
    /// Runtime: capture to decision (ms) of an applied estimate (NaN when holding).
    pub capture_to_decision_ms: f64,
    /// Runtime: misses so far, and the control loop's overruns so far.
    pub total_misses: u64,
    pub overruns: u64,
    /// Runtime: how late the deciding cycle woke and how long it ran (us).
    pub wake_latency_us: f64,
    pub cycle_time_us: f64,
    /// Runtime: the tendons as the servo bridge measured them (NaN without a servo bus), and
    /// whether it held the last command.
    pub q_measured_mm: [f64; 2],
    pub servo_holding: bool,
    /// Runtime, applied decisions: the latency by stage ([`STAGES`]) and in all (us; NaN when
    /// holding), then command -> actuator (until the plant took it or the servo bridge wrote
    /// it; NaN until reported).
    pub stages_us: [f64; 5],
    pub capture_to_command_us: f64,
    pub command_to_actuator_us: f64,
    /// The noise bands after the decision (`core::noise_band::BandView`), per method
    /// (`[ibvs, dlbvs]`) and tendon: sigma_hat (mm; NaN with the band off) and the factor the
    /// method's step is scaled by now (1 with the band off).
    pub noise_sigma_mm: [[f64; 2]; 2],
    pub band_factor: [[f64; 2]; 2],
}

/// A row with nothing recorded: a hold preferring IBVS (every file has the `preferred` and
/// `reason` columns, so a row read back always has its own).
impl Default for DecisionRow {
    fn default() -> Self {
        Self {
            iteration: 0,
            seq: 0,
            t_s: f64::NAN,
            frame_seq: 0,
            q_mm: [f64::NAN; 2],
            dq_mm: [0.0; 2],
            q_plant_mm: [f64::NAN; 2],
            q_rest_mm: [f64::NAN; 2],
            sad: f64::NAN,
            features_found: false,
            preferred: MethodId::Ibvs,
            applied: None,
            reason: Reason::Hold,
            detail: Cow::Borrowed(""),
            feature_error_px: f64::NAN,
            light_intensity: f64::NAN,
            occluded: false,
            faults: 0,
            capture_to_decision_ms: f64::NAN,
            total_misses: 0,
            overruns: 0,
            wake_latency_us: f64::NAN,
            cycle_time_us: f64::NAN,
            q_measured_mm: [f64::NAN; 2],
            servo_holding: false,
            stages_us: [f64::NAN; 5],
            capture_to_command_us: f64::NAN,
            command_to_actuator_us: f64::NAN,
            noise_sigma_mm: [[f64::NAN; 2]; 2],
            band_factor: [[f64::NAN; 2]; 2],
        }
    }
}

impl DecisionRow {
    /// The setpoint the decision leads to.
    pub fn setpoint_mm(&self) -> [f64; 2] {
        [self.q_mm[0] + self.dq_mm[0], self.q_mm[1] + self.dq_mm[1]]
    }

    pub fn applied_name(&self) -> &'static str {
        self.applied.map_or("none", MethodId::name)
    }

    /// A miss: no estimate applied (holding, or in a safe stop).
    pub fn is_miss(&self) -> bool {
        matches!(self.reason, Reason::Hold | Reason::Stop)
    }
}
