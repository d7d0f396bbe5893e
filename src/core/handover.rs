//! Bumpless handover IBVS -> DLBVS: the DLBVS task error is re-referenced to IBVS's at the switch.
//!
//! When HVS hands over from IBVS to DLBVS (the features are lost, e.g. the block is occluded),
//! the network sees a view it may estimate with an error of its own (an occluder it was not
//! trained on, its bias at this target). IBVS's last estimate, one frame earlier, is the better
//! measure of where the robot stands. So the first DLBVS estimate of the segment is compared with
//! what IBVS's last one predicts for the same setpoint, `u_I - (S_k - S_I)` (its unit-gain step
//! less the setpoint's move since; the same bookkeeping as the noise band's innovations), and the
//! difference is taken as the network's offset and subtracted from every DLBVS estimate of the
//! segment: `u' = u_DL - offset`, the step `c u'` with the estimate's own gain
//! `c = dq . u / u . u` (the DLBVS law is `dq = c u` with one scalar c; see
//! `core::estimators::StepLaw`). So the robot holds its pose through an occlusion instead of
//! following the network's error, as a controller switch without a jump in its reference would.
//!
//! The offset is taken only when the last applied IBVS estimate is recent (`max_gap_ms` before
//! the DLBVS frame) and small (`|offset|inf <= max_offset_mm`): a larger disagreement is not the
//! network's error but a disturbance IBVS did not see (a knock between the frames), and DLBVS
//! then runs as it is. Pure and deterministic: owned by the arbiter.

use crate::core::estimate::{innovation_mm, Estimate, MethodId};
use crate::core::kinematics::TendonMm;

/// The settings (from controller.toml `[hybrid.handover]`, `config::controller`; a control
/// record keeps them in its `record.json`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HandoverParams {
    /// The last IBVS estimate counts if its frame is at most this much older than the first
    /// DLBVS frame of the segment (ms).
    pub max_gap_ms: f64,
    /// The largest offset taken as the network's (|offset|inf, mm).
    pub max_offset_mm: f64,
    /// The offset is the mean over this many first DLBVS frames of the segment (0 or 1: the
    /// first frame's); a frame that disagrees with the mean by more than `max_offset_mm` (a
    /// knock) ends the averaging.
    #[serde(default)]
    pub offset_frames: u32,
}

/// The last applied IBVS estimate and the re-reference of the current DLBVS segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Handover {
    cfg: HandoverParams,
    /// Capture time, unit-gain step and setpoint (before its step) of the last applied IBVS
    /// estimate.
    last_ibvs: Option<(u64, [f64; 2], TendonMm)>,
    /// The current DLBVS segment's offset, once decided (zero when none was taken).
    offset_mm: Option<[f64; 2]>,
    /// Frames averaged into the offset so far, while the averaging goes on (None once it ended).
    averaged: Option<u32>,
}

impl Handover {
    pub fn new(cfg: HandoverParams) -> Self {
        Self {
            cfg,
            last_ibvs: None,
            offset_mm: None,
            averaged: None,
        }
    }

    /// The offset a DLBVS estimate `e` at setpoint `q_mm` would be taken relative to: the
    /// segment's, or the one it would start (zero if none applies).
    fn offset_for(&self, e: &Estimate, q_mm: &TendonMm) -> [f64; 2] {
        if let Some(off) = self.offset_mm {
            return match (self.averaged, self.last_ibvs) {
                (Some(n), Some((_, u_ibvs, s_ibvs))) => {
                    let sample = innovation_mm(&e.unit_step_mm, q_mm, &u_ibvs, &s_ibvs);
                    let agrees = (0..2).all(|i| {
                        sample[i].is_finite()
                            && (sample[i] - off[i]).abs() <= self.cfg.max_offset_mm
                    });
                    if agrees {
                        let n = f64::from(n);
                        std::array::from_fn(|i| (off[i] * n + sample[i]) / (n + 1.0))
                    } else {
                        off
                    }
                }
                _ => off,
            };
        }
        let Some((t_ibvs_ns, u_ibvs, s_ibvs)) = self.last_ibvs else {
            return [0.0; 2];
        };
        let gap_ms = e.t_capture_ns.saturating_sub(t_ibvs_ns) as f64 * 1e-6;
        if e.t_capture_ns < t_ibvs_ns || gap_ms > self.cfg.max_gap_ms {
            return [0.0; 2];
        }
        let off = innovation_mm(&e.unit_step_mm, q_mm, &u_ibvs, &s_ibvs);
        if off
            .iter()
            .all(|v| v.is_finite() && v.abs() <= self.cfg.max_offset_mm)
        {
            off
        } else {
            [0.0; 2]
        }
    }

    /// A DLBVS estimate re-referenced for setpoint `q_mm` (others unchanged), and the offset it
    /// was taken relative to. Not yet committed: [`Handover::applied`] does that.
    pub fn rereferenced(&self, mut e: Estimate, q_mm: &TendonMm) -> (Estimate, [f64; 2]) {
        if e.method != MethodId::Dlbvs || !e.valid {
            return (e, [0.0; 2]);
        }
        let off = self.offset_for(&e, q_mm);
        let u = e.unit_step_mm;
        let uu = u[0] * u[0] + u[1] * u[1];
        if off == [0.0; 2] || !(uu > 0.0 && uu.is_finite()) {
            return (e, [0.0; 2]);
        }
        let gain = (e.dq_mm[0] * u[0] + e.dq_mm[1] * u[1]) / uu;
        e.unit_step_mm = [u[0] - off[0], u[1] - off[1]];
        e.dq_mm = e.unit_step_mm.map(|v| gain * v);
        (e, off)
    }

    /// Records an applied estimate at setpoint `q_mm` (before its step); `offset_mm` is what
    /// [`Handover::rereferenced`] returned for it.
    pub fn applied(&mut self, e: &Estimate, q_mm: &TendonMm, offset_mm: [f64; 2]) {
        match e.method {
            MethodId::Ibvs => {
                self.last_ibvs = Some((e.t_capture_ns, e.unit_step_mm, *q_mm));
                self.offset_mm = None;
                self.averaged = None;
            }
            MethodId::Dlbvs => match (self.offset_mm, self.averaged) {
                (None, _) => {
                    self.offset_mm = Some(offset_mm);
                    let averaging = offset_mm != [0.0; 2] && self.cfg.offset_frames > 1;
                    self.averaged = averaging.then_some(1);
                }
                (Some(off), Some(n)) => {
                    // An unchanged offset: this frame disagreed with the mean, which stays.
                    let taken = offset_mm != off;
                    self.offset_mm = Some(offset_mm);
                    self.averaged = (taken && n + 1 < self.cfg.offset_frames).then_some(n + 1);
                }
                (Some(_), None) => {}
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: HandoverParams = HandoverParams {
        max_gap_ms: 50.0,
        max_offset_mm: 0.3,
        offset_frames: 0,
    };

    fn est(method: MethodId, t_ms: u64, unit: [f64; 2], gain: f64) -> Estimate {
        Estimate {
            method,
            epoch: 1,
            frame_seq: t_ms,
            t_capture_ns: t_ms * 1_000_000,
            t_published_ns: t_ms * 1_000_000,
            t_received_ns: t_ms * 1_000_000,
            t_done_ns: t_ms * 1_000_000,
            dq_mm: unit.map(|v| gain * v),
            unit_step_mm: unit,
            sad: 0.1,
            features_found: method == MethodId::Ibvs,
            valid: true,
        }
    }

    #[test]
    fn the_segment_holds_the_pose_ibvs_saw_and_ends_with_ibvs() {
        let mut h = Handover::new(CFG);
        let q = TendonMm::new(0.01, -0.02);
        let ibvs = est(MethodId::Ibvs, 0, [0.004, -0.002], 0.35);
        h.applied(&ibvs, &q, [0.0; 2]);
        let q = q + TendonMm::from(ibvs.dq_mm);
        // The occluded view: the network says 0.12 mm where IBVS saw 0.0026 mm left to go.
        let first = est(MethodId::Dlbvs, 33, [0.12, 0.05], 0.15);
        let (e, off) = h.rereferenced(first, &q);
        let left = [0.004 * 0.65, -0.002 * 0.65];
        assert!((e.unit_step_mm[0] - left[0]).abs() < 1e-12, "{e:?}");
        assert!((e.unit_step_mm[1] - left[1]).abs() < 1e-12, "{e:?}");
        assert!((e.dq_mm[0] - 0.15 * left[0]).abs() < 1e-12);
        h.applied(&e, &q, off);
        // Later frames of the segment keep the same offset; a new IBVS estimate ends it.
        let later = est(MethodId::Dlbvs, 200, [0.12, 0.05], 0.15);
        assert_eq!(h.rereferenced(later, &q).1, off);
        h.applied(&est(MethodId::Ibvs, 233, [0.0, 0.0], 0.35), &q, [0.0; 2]);
        let (e, off) = h.rereferenced(est(MethodId::Dlbvs, 600, [0.12, 0.05], 0.15), &q);
        assert_eq!(
            (e.unit_step_mm, off),
            ([0.12, 0.05], [0.0; 2]),
            "IBVS is too old now"
        );
    }

    #[test]
    fn no_offset_without_a_recent_small_ibvs_disagreement() {
        let q = TendonMm::zeros();
        let fresh =
            |h: &Handover, t_ms, unit| h.rereferenced(est(MethodId::Dlbvs, t_ms, unit, 0.15), &q);
        let mut h = Handover::new(CFG);
        assert_eq!(
            fresh(&h, 33, [0.1, 0.0]).1,
            [0.0; 2],
            "no IBVS estimate yet"
        );
        h.applied(&est(MethodId::Ibvs, 0, [0.0, 0.0], 0.35), &q, [0.0; 2]);
        assert_eq!(fresh(&h, 100, [0.1, 0.0]).1, [0.0; 2], "IBVS 100 ms old");
        assert_eq!(
            fresh(&h, 33, [0.5, 0.0]).1,
            [0.0; 2],
            "0.5 mm: a knock, not the network"
        );
        assert_eq!(fresh(&h, 33, [0.1, 0.0]).1, [0.1, 0.0]);
        // A segment that took no offset does not take one later.
        h.applied(&est(MethodId::Dlbvs, 33, [0.5, 0.0], 0.15), &q, [0.0; 2]);
        assert_eq!(fresh(&h, 66, [0.1, 0.0]).1, [0.0; 2]);
        // IBVS estimates pass unchanged.
        let i = est(MethodId::Ibvs, 70, [0.3, 0.1], 0.35);
        assert_eq!(h.rereferenced(i, &q), (i, [0.0; 2]));
    }
}
