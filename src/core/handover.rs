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
//! then runs as it is. Nor is a disagreement inside the noise both estimates carry: a tendon's
//! offset within `offset_sigmas` standard deviations of the disagreement (from the noise band's
//! estimates, `core::noise_band`) is not taken, for under actuator noise that offset would be one
//! frame's noise held through the whole segment. Pure and deterministic: owned by the arbiter.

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
    /// A tendon's offset within this many standard deviations of the disagreement's noise is
    /// not taken (0: every offset up to `max_offset_mm` is).
    #[serde(default)]
    pub offset_sigmas: f64,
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
}

impl Handover {
    pub fn new(cfg: HandoverParams) -> Self {
        Self {
            cfg,
            last_ibvs: None,
            offset_mm: None,
        }
    }

    /// The offset a DLBVS estimate `e` at setpoint `q_mm` would be taken relative to: the
    /// segment's, or the one it would start (zero if none applies); `noise_mm` is the standard
    /// deviation per tendon of the disagreement.
    fn offset_for(&self, e: &Estimate, q_mm: &TendonMm, noise_mm: &[f64; 2]) -> [f64; 2] {
        if let Some(off) = self.offset_mm {
            return off;
        }
        let Some((t_ibvs_ns, u_ibvs, s_ibvs)) = self.last_ibvs else {
            return [0.0; 2];
        };
        let gap_ms = e.t_capture_ns.saturating_sub(t_ibvs_ns) as f64 * 1e-6;
        if e.t_capture_ns < t_ibvs_ns || gap_ms > self.cfg.max_gap_ms {
            return [0.0; 2];
        }
        let off = innovation_mm(&e.unit_step_mm, q_mm, &u_ibvs, &s_ibvs);
        if !off
            .iter()
            .all(|v| v.is_finite() && v.abs() <= self.cfg.max_offset_mm)
        {
            return [0.0; 2];
        }
        let noise = |i: usize| self.cfg.offset_sigmas * noise_mm[i];
        std::array::from_fn(|i| if off[i].abs() > noise(i) { off[i] } else { 0.0 })
    }

    /// A DLBVS estimate re-referenced for setpoint `q_mm` (others unchanged), and the offset it
    /// was taken relative to; `noise_mm`: the disagreement's standard deviation per tendon
    /// (zeros when unknown). Not yet committed: [`Handover::applied`] does that.
    pub fn rereferenced(
        &self,
        mut e: Estimate,
        q_mm: &TendonMm,
        noise_mm: &[f64; 2],
    ) -> (Estimate, [f64; 2]) {
        if e.method != MethodId::Dlbvs || !e.valid {
            return (e, [0.0; 2]);
        }
        let off = self.offset_for(&e, q_mm, noise_mm);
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
            }
            MethodId::Dlbvs => {
                if self.offset_mm.is_none() {
                    self.offset_mm = Some(offset_mm);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: HandoverParams = HandoverParams {
        max_gap_ms: 50.0,
        max_offset_mm: 0.3,
        offset_sigmas: 2.0,
    };
    const QUIET: [f64; 2] = [0.0; 2];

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
        let (e, off) = h.rereferenced(first, &q, &QUIET);
        let left = [0.004 * 0.65, -0.002 * 0.65];
        assert!((e.unit_step_mm[0] - left[0]).abs() < 1e-12, "{e:?}");
        assert!((e.unit_step_mm[1] - left[1]).abs() < 1e-12, "{e:?}");
        assert!((e.dq_mm[0] - 0.15 * left[0]).abs() < 1e-12);
        h.applied(&e, &q, off);
        // Later frames of the segment keep the same offset; a new IBVS estimate ends it.
        let later = est(MethodId::Dlbvs, 200, [0.12, 0.05], 0.15);
        assert_eq!(h.rereferenced(later, &q, &QUIET).1, off);
        h.applied(&est(MethodId::Ibvs, 233, [0.0, 0.0], 0.35), &q, [0.0; 2]);
        let (e, off) = h.rereferenced(est(MethodId::Dlbvs, 600, [0.12, 0.05], 0.15), &q, &QUIET);
        assert_eq!(
            (e.unit_step_mm, off),
            ([0.12, 0.05], [0.0; 2]),
            "IBVS is too old now"
        );
    }

    #[test]
    fn no_offset_without_a_recent_small_ibvs_disagreement() {
        let q = TendonMm::zeros();
        let fresh = |h: &Handover, t_ms, unit| {
            h.rereferenced(est(MethodId::Dlbvs, t_ms, unit, 0.15), &q, &QUIET)
        };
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
        assert_eq!(h.rereferenced(i, &q, &QUIET), (i, [0.0; 2]));
    }

    #[test]
    fn a_disagreement_inside_the_noise_is_not_taken_per_tendon() {
        let q = TendonMm::zeros();
        let mut h = Handover::new(CFG);
        h.applied(&est(MethodId::Ibvs, 0, [0.0, 0.0], 0.35), &q, [0.0; 2]);
        let dl = est(MethodId::Dlbvs, 33, [0.15, 0.25], 0.15);
        // Noise 0.1 mm per tendon, 2 sigmas: 0.15 mm is noise, 0.25 mm the network's.
        let (e, off) = h.rereferenced(dl, &q, &[0.1, 0.1]);
        assert_eq!(off, [0.0, 0.25]);
        assert!((e.unit_step_mm[0] - 0.15).abs() < 1e-12 && e.unit_step_mm[1].abs() < 1e-12);
        // Inside the noise on both: DLBVS runs as it is.
        let (e, off) = h.rereferenced(dl, &q, &[0.2, 0.2]);
        assert_eq!((e, off), (dl, [0.0; 2]));
        // Without a noise estimate every small offset is taken, as before.
        assert_eq!(h.rereferenced(dl, &q, &QUIET).1, [0.15, 0.25]);
    }
}
