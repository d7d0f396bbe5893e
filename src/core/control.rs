//! The control task of the real-time loop (pure: the monotonic time and the newest estimates are
//! passed in). It runs much faster than the camera: estimates arrive at frame rate, the loop at
//! e.g. 1 kHz. Per frame it applies the freshest usable estimate through the [`Arbiter`] — at once
//! when Algorithm 1's choice for the newest frame is there, otherwise at the frame's deadline
//! (fallback or hold) — and spreads each applied step over one frame period (rate-limited
//! interpolation), so the servos see a smooth command (DESIGN.md "HVS switching and the deadline").

use crate::core::hybrid::{Arbiter, ArbiterConfig, Decision, Estimate, MethodId};
use crate::core::kinematics::TendonMm;

/// Timing of the control task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlTiming {
    /// Camera frame period.
    pub frame_period_ns: u64,
    /// Latest time after a frame's capture at which its estimates are still waited for.
    pub deadline_ns: u64,
}

/// What one control cycle produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleOutput {
    /// The command for the actuators this cycle (always finite and within the limits).
    pub command_mm: TendonMm,
    /// The arbiter's decision, in the cycles that took one.
    pub decision: Option<Decision>,
}

/// The control task's state; everything is inline (no allocation per cycle).
#[derive(Debug, Clone)]
pub struct ControlTask {
    arbiter: Arbiter,
    timing: ControlTiming,
    /// Where the applied steps lead (the arbiter's setpoint).
    target_mm: TendonMm,
    /// What is commanded now (moves towards `target_mm` at `rate_mm_per_ns`).
    command_mm: TendonMm,
    rate_mm_per_ns: [f64; 2],
    last_cycle_ns: Option<u64>,
    latest: [Option<Estimate>; 2],
    /// The newest frame decided (applied or missed) and when the next decision is due.
    decided_seq: u64,
    next_deadline_ns: Option<u64>,
}

fn slot(m: MethodId) -> usize {
    match m {
        MethodId::Ibvs => 0,
        MethodId::Dlbvs => 1,
    }
}

impl ControlTask {
    pub fn new(cfg: ArbiterConfig, timing: ControlTiming, start_mm: TendonMm) -> Self {
        Self {
            arbiter: Arbiter::new(cfg),
            timing,
            target_mm: start_mm,
            command_mm: start_mm,
            rate_mm_per_ns: [0.0; 2],
            last_cycle_ns: None,
            latest: [None, None],
            decided_seq: 0,
            next_deadline_ns: None,
        }
    }

    pub fn arbiter(&self) -> &Arbiter {
        &self.arbiter
    }

    pub fn target_mm(&self) -> TendonMm {
        self.target_mm
    }

    /// Offers a received estimate; older frames than the one held for its method are dropped.
    pub fn offer(&mut self, e: Estimate) {
        let held = &mut self.latest[slot(e.method)];
        if held.is_none_or(|h| e.frame_seq > h.frame_seq) {
            *held = Some(e);
        }
    }

    /// The estimate of the newest frame offered so far (either method).
    pub fn newest(&self) -> Option<Estimate> {
        match (self.latest[0], self.latest[1]) {
            (Some(a), Some(b)) => Some(if b.frame_seq > a.frame_seq { b } else { a }),
            (a, b) => a.or(b),
        }
    }

    /// One cycle at monotonic time `now_ns`.
    pub fn cycle(&mut self, now_ns: u64) -> CycleOutput {
        let frame = self.timing.frame_period_ns + self.timing.deadline_ns;
        let next_deadline = *self.next_deadline_ns.get_or_insert(now_ns + frame);
        let newest = self.newest();
        let new_frame = newest.filter(|n| n.frame_seq > self.decided_seq);
        let decide = match new_frame {
            // A new frame: decide now if Algorithm 1's choice for it is already here, else at
            // the frame's deadline.
            Some(n) => {
                let preferred = self.arbiter.preferred(Some(&n));
                let have = self.latest[slot(preferred)].is_some_and(|e| e.frame_seq == n.frame_seq);
                have || now_ns >= n.t_capture_ns.saturating_add(self.timing.deadline_ns)
            }
            // No new frame: the deadline of the expected one passed (a miss).
            None => now_ns >= next_deadline,
        };
        let mut decision = None;
        if decide {
            let d = self.arbiter.decide(
                now_ns,
                &self.target_mm,
                self.latest[0].as_ref(),
                self.latest[1].as_ref(),
            );
            self.next_deadline_ns = Some(match new_frame {
                Some(n) => {
                    self.decided_seq = n.frame_seq;
                    n.t_capture_ns + frame
                }
                None => next_deadline + self.timing.frame_period_ns,
            });
            if d.applied.is_some() {
                let step = d.q_mm - self.command_mm;
                let period = self.timing.frame_period_ns.max(1) as f64;
                self.rate_mm_per_ns = [step.x.abs() / period, step.y.abs() / period];
                self.target_mm = d.q_mm;
            }
            decision = Some(d);
        }
        // Rate-limited interpolation towards the target.
        let dt = self.last_cycle_ns.map_or(0, |t| now_ns.saturating_sub(t)) as f64;
        self.last_cycle_ns = Some(now_ns);
        let mut next = self.command_mm;
        for k in 0..2 {
            let gap = self.target_mm[k] - next[k];
            let max = self.rate_mm_per_ns[k] * dt;
            next[k] += gap.clamp(-max, max);
        }
        let limit = self.arbiter.cfg.tendon_limit_mm;
        if next.iter().all(|v| v.is_finite() && v.abs() <= limit) {
            self.command_mm = next;
        }
        CycleOutput {
            command_mm: self.command_mm,
            decision,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::hybrid::{Policy, Reason};

    const CFG: ArbiterConfig = ArbiterConfig {
        policy: Policy::Hybrid,
        sad_threshold: 0.1,
        max_age_ns: 100_000_000,
        max_step_mm: 1.0,
        tendon_limit_mm: 15.0,
        max_consecutive_misses: 3,
        bumpless_floor_mm: None,
    };
    const TIMING: ControlTiming = ControlTiming {
        frame_period_ns: 33_000_000,
        deadline_ns: 30_000_000,
    };
    const MS: u64 = 1_000_000;

    fn est(method: MethodId, seq: u64, dq: [f64; 2], sad: f64, found: bool) -> Estimate {
        Estimate {
            method,
            frame_seq: seq,
            t_capture_ns: seq * 33 * MS,
            t_done_ns: seq * 33 * MS + 5 * MS,
            dq_mm: dq,
            sad,
            features_found: found,
            valid: true,
        }
    }

    #[test]
    fn applies_the_preferred_estimate_at_once_and_interpolates_over_a_frame() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        task.offer(est(MethodId::Ibvs, 1, [0.33, -0.66], 0.05, true));
        let t = 33 * MS + 6 * MS;
        let out = task.cycle(t);
        let d = out.decision.expect("decided at once");
        assert_eq!(
            (d.reason, d.applied.unwrap().method),
            (Reason::Preferred, MethodId::Ibvs)
        );
        assert_eq!(
            out.command_mm,
            TendonMm::zeros(),
            "the first cycle does not jump"
        );
        // Halfway through the frame period, half of the step.
        let out = task.cycle(t + 16_500_000);
        assert!(
            (out.command_mm.x - 0.165).abs() < 1e-9,
            "{:?}",
            out.command_mm
        );
        assert!((out.command_mm.y + 0.33).abs() < 1e-9);
        let out = task.cycle(t + 40 * MS);
        assert_eq!(out.command_mm, TendonMm::new(0.33, -0.66));
        assert!(out.decision.is_none() || out.decision.unwrap().applied.is_none());
    }

    #[test]
    fn waits_for_the_preferred_method_until_the_deadline_then_falls_back() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        // DLBVS is there first, but the frame is close and shows features: IBVS is preferred.
        task.offer(est(MethodId::Dlbvs, 1, [0.2, 0.0], 0.05, true));
        assert!(task.cycle(33 * MS + 10 * MS).decision.is_none());
        let d = task.cycle(33 * MS + 30 * MS).decision.expect("deadline");
        assert_eq!((d.preferred, d.reason), (MethodId::Ibvs, Reason::Fallback));
    }

    #[test]
    fn counts_a_miss_per_frame_without_estimates_and_stops() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::new(1.0, 1.0));
        task.offer(est(MethodId::Ibvs, 1, [0.1, 0.0], 0.05, true));
        task.cycle(40 * MS);
        // The estimators fall silent: one miss per frame period, then the safe stop.
        let mut reasons = Vec::new();
        let mut t = 40 * MS;
        while t < 40 * MS + 200 * MS {
            t += MS;
            if let Some(d) = task.cycle(t).decision {
                reasons.push(d.reason);
            }
        }
        assert_eq!(&reasons[..3], &[Reason::Hold, Reason::Hold, Reason::Stop]);
        assert!(task.arbiter().stopped());
        assert_eq!(
            task.target_mm(),
            TendonMm::new(1.1, 1.0),
            "holds the last target"
        );
    }
}
