//! The payloads of the runtime's services: fixed-size `#[repr(C)]` messages written and read in
//! place in shared memory (frames, estimates, plant state, commands, telemetry), and their
//! conversions to and from the core's types.

use iceoryx2::prelude::ZeroCopySend;

use super::IpcError;
use crate::core::hybrid::{Estimate, FrameKey, MethodId};

/// Largest frame the frame service carries: 224 x 224 RGB (camera.toml is checked against it at
/// start-up, see [`check_frame_size`]).
pub const FRAME_CAPACITY_BYTES: usize = 224 * 224 * 3;

/// One camera frame: sequence number, capture time and RGB8 pixels (row-major).
#[derive(Debug, ZeroCopySend)]
#[type_name("hvs::Frame")]
#[repr(C)]
pub struct Frame {
    /// The capture run (the capture process's start, CLOCK_MONOTONIC ns): see [`FrameKey`].
    pub epoch: u64,
    pub seq: u64,
    /// Monotonic capture time (CLOCK_MONOTONIC, ns).
    pub t_capture_ns: u64,
    /// When capture handed the frame to the service (CLOCK_MONOTONIC, ns): capture time to
    /// here is the capture stage of the latency.
    pub t_published_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    /// Tendon configuration when the frame was taken (plant state or servo readback): the IBVS
    /// Jacobian is evaluated there.
    pub q_mm: [f64; 2],
    pub pixels: [u8; FRAME_CAPACITY_BYTES],
}

impl Frame {
    /// Where the frame stands among the others.
    pub fn key(&self) -> FrameKey {
        FrameKey {
            epoch: self.epoch,
            t_capture_ns: self.t_capture_ns,
            seq: self.seq,
        }
    }

    /// The valid part of the pixel buffer.
    pub fn rgb(&self) -> &[u8] {
        let len = (self.width_px as usize * self.height_px as usize * 3).min(FRAME_CAPACITY_BYTES);
        &self.pixels[..len]
    }
}

/// An estimate on the wire ([`Estimate`] with its method as a byte, checked on receipt).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::EstimateMsg")]
#[repr(C)]
pub struct EstimateMsg {
    pub epoch: u64,
    pub frame_seq: u64,
    pub t_capture_ns: u64,
    pub t_published_ns: u64,
    pub t_received_ns: u64,
    pub t_done_ns: u64,
    pub dq_mm: [f64; 2],
    pub unit_step_mm: [f64; 2],
    pub sad: f64,
    /// 1 = IBVS, 2 = DLBVS ([`MethodId`]).
    pub method: u8,
    pub features_found: u8,
    pub valid: u8,
    pub _reserved: [u8; 5],
}

impl From<&Estimate> for EstimateMsg {
    fn from(e: &Estimate) -> Self {
        Self {
            epoch: e.epoch,
            frame_seq: e.frame_seq,
            t_capture_ns: e.t_capture_ns,
            t_published_ns: e.t_published_ns,
            t_received_ns: e.t_received_ns,
            t_done_ns: e.t_done_ns,
            dq_mm: e.dq_mm,
            unit_step_mm: e.unit_step_mm,
            sad: e.sad,
            method: e.method as u8,
            features_found: u8::from(e.features_found),
            valid: u8::from(e.valid),
            _reserved: [0; 5],
        }
    }
}

/// A wire estimate that does not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("estimate of frame {frame_seq}: method byte {method} is neither 1 (IBVS) nor 2 (DLBVS)")]
pub struct BadEstimate {
    pub frame_seq: u64,
    pub method: u8,
}

impl TryFrom<&EstimateMsg> for Estimate {
    type Error = BadEstimate;
    fn try_from(m: &EstimateMsg) -> Result<Self, BadEstimate> {
        let method = match m.method {
            1 => MethodId::Ibvs,
            2 => MethodId::Dlbvs,
            other => {
                return Err(BadEstimate {
                    frame_seq: m.frame_seq,
                    method: other,
                })
            }
        };
        Ok(Estimate {
            method,
            epoch: m.epoch,
            frame_seq: m.frame_seq,
            t_capture_ns: m.t_capture_ns,
            t_published_ns: m.t_published_ns,
            t_received_ns: m.t_received_ns,
            t_done_ns: m.t_done_ns,
            dq_mm: m.dq_mm,
            unit_step_mm: m.unit_step_mm,
            sad: m.sad,
            features_found: m.features_found != 0,
            valid: m.valid != 0,
        })
    }
}

/// The tendon configuration of the (simulated or real) robot.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("hvs::PlantStateMsg")]
#[repr(C)]
pub struct PlantStateMsg {
    pub t_ns: u64,
    /// Where the tendons are (what the camera sees), actuator noise included.
    pub q_mm: [f64; 2],
    /// Where the robot rests without the noise (servo output plus impact displacements): the
    /// pose task completion is judged on, as in the lockstep simulator.
    pub q_rest_mm: [f64; 2],
    /// What the servos' encoders read (the servo output, without noise and impacts): the
    /// actuator state the control loop's guard compares its command with.
    pub q_servo_mm: [f64; 2],
    /// The newest command the servos took (its `cycle`) and when they took it (ns).
    pub command_cycle: u64,
    pub t_command_taken_ns: u64,
    /// 1 while the plant holds because the newest command is older than `command_max_age_ms`.
    pub command_stale: u32,
    /// Times the command went stale so far, and commands refused (non-finite or out of limits).
    pub stale_events: u32,
    pub refused_commands: u64,
}

/// The command to the actuators, published every control cycle.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::CommandMsg")]
#[repr(C)]
pub struct CommandMsg {
    pub cycle: u64,
    pub t_ns: u64,
    pub q_mm: [f64; 2],
}

/// The servo bridge's view of the robot (`servo-state`), one per bus cycle of `hvs actuate`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::ServoStateMsg")]
#[repr(C)]
pub struct ServoStateMsg {
    pub cycle: u64,
    pub t_ns: u64,
    /// The tendon displacements the servos' Present Positions give.
    pub q_mm: [f64; 2],
    pub present_ticks: [i32; 4],
    /// The newest command written to the servos (its `cycle`) and when its SYNC WRITE ended.
    pub command_cycle: u64,
    pub t_command_written_ns: u64,
    /// Hardware Error Status per servo (0: none).
    pub hardware_error: [u8; 4],
    /// 1 while the bridge holds the last command (a servo fault, too many bus faults, or a
    /// stale command).
    pub holding: u8,
    /// 1 while the newest command is older than `command_max_age_ms` (control died or hangs).
    pub command_stale: u8,
    pub _reserved: [u8; 2],
    /// Lost or corrupt replies so far (retried or not), and bus cycles in a row now that left
    /// a servo unread.
    pub bus_faults: u64,
    pub consecutive_faults: u32,
    /// Commands refused where the ticks are made (outside the tendon limits).
    pub refused_commands: u32,
    /// Single READs that retried a lost reply, and servos re-armed after a fired Bus Watchdog
    /// or rebooted after a hardware error, so far.
    pub retries: u32,
    pub recoveries: u32,
    /// This cycle's command -> ticks (compute), SYNC WRITE, SYNC READ with its retries, and the
    /// whole cycle (us).
    pub compute_us: u32,
    pub write_us: u32,
    pub read_us: u32,
    pub cycle_us: u32,
}

/// One control decision (one per frame, or per missed frame), for the recorder. `seq` counts
/// decisions so the recorder can prove nothing was lost.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::TelemetryMsg")]
#[repr(C)]
pub struct TelemetryMsg {
    pub seq: u64,
    pub t_ns: u64,
    /// Frame of the newest estimate at the decision (0 if none yet).
    pub frame_seq: u64,
    pub t_capture_ns: u64,
    /// The applied estimate's frame: published by capture, taken by the estimator, estimated;
    /// then the command written (CLOCK_MONOTONIC ns; 0 when holding). The latency stages.
    pub t_published_ns: u64,
    pub t_received_ns: u64,
    pub t_estimate_done_ns: u64,
    pub t_command_ns: u64,
    /// The previous decision's command -> actuator time (plant pick-up or SYNC WRITE done;
    /// [`ACTUATION_UNKNOWN`] when the actuator side has not reported it).
    pub prev_actuator_ns: u64,
    /// Cycles woken later than one period so far.
    pub overruns: u64,
    /// The setpoint before the decision, and the step it applied (0 when holding): the
    /// setpoint after is their sum (as in the lockstep's telemetry).
    pub q_before_mm: [f64; 2],
    pub dq_mm: [f64; 2],
    pub sad: f64,
    pub total_misses: u64,
    /// Control-loop wake-up latency and compute time of the deciding cycle.
    pub wake_latency_ns: u64,
    pub cycle_time_ns: u64,
    /// The tendons as the servo bridge last measured them (NaN without a servo bus).
    pub q_measured_mm: [f64; 2],
    /// The noise bands after the decision, `[ibvs, dlbvs]` x tendon (`core::noise_band::BandView`).
    pub noise_sigma_mm: [[f64; 2]; 2],
    pub band_factor: [[f64; 2]; 2],
    pub features_found: u8,
    /// 1 IBVS, 2 DLBVS.
    pub preferred: u8,
    /// 0 none, 1 IBVS, 2 DLBVS.
    pub applied: u8,
    /// 0 preferred, 1 fallback, 2 hold, 3 stop.
    pub reason: u8,
    /// 1 while the servo bridge holds the last command (a servo or bus fault).
    pub servo_holding: u8,
    pub _reserved: [u8; 3],
}

/// [`TelemetryMsg::prev_actuator_ns`] of a decision the actuator side has not reported taking.
pub const ACTUATION_UNKNOWN: u64 = u64::MAX;

/// The header of a frame (everything but the pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHeader {
    pub epoch: u64,
    pub seq: u64,
    pub t_capture_ns: u64,
    pub t_published_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    pub q_mm: [f64; 2],
}

/// Refuses a camera whose frames do not fit [`Frame`].
pub fn check_frame_size(width_px: u32, height_px: u32) -> Result<(), IpcError> {
    let bytes = width_px as usize * height_px as usize * 3;
    if bytes > FRAME_CAPACITY_BYTES {
        return Err(IpcError::FrameTooLarge {
            width_px,
            height_px,
            bytes,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimates_round_trip_and_bad_method_bytes_are_refused() {
        let e = Estimate {
            method: MethodId::Dlbvs,
            epoch: 3,
            frame_seq: 7,
            t_capture_ns: 100,
            t_published_ns: 120,
            t_received_ns: 130,
            t_done_ns: 250,
            dq_mm: [0.25, -0.5],
            unit_step_mm: [0.7, -1.4],
            sad: 0.07,
            features_found: true,
            valid: false,
        };
        let msg = EstimateMsg::from(&e);
        assert_eq!(Estimate::try_from(&msg), Ok(e));
        let bad = EstimateMsg { method: 9, ..msg };
        assert_eq!(
            Estimate::try_from(&bad),
            Err(BadEstimate {
                frame_seq: 7,
                method: 9
            })
        );
    }

    #[test]
    fn frame_size_is_checked_against_the_capacity() {
        assert!(check_frame_size(224, 224).is_ok());
        let err = check_frame_size(640, 480).unwrap_err().to_string();
        assert!(err.contains("640x480"), "{err}");
    }
}
