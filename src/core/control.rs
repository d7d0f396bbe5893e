//! The control task (pure: the time and the newest estimates are passed in). It runs much
//! faster than the camera: estimates arrive at frame rate, the task cycles at e.g. 1 kHz. Per
//! frame it applies the freshest usable estimate through the [`Arbiter`] and spreads each applied
//! step over one frame period (rate-limited interpolation), so the servos see a smooth command
//! (DESIGN.md "HVS switching and the deadline"). The same task makes every decision in `hvs
//! control` (monotonic clock) and in the lockstep simulator (simulated clock).
//!
//! Per frame (the task learns of a frame from its first estimate):
//! - it decides at once when Algorithm 1's choice for the frame is there and usable, or when it
//!   is there and the other method's estimate of the same frame is too (or there is no fallback);
//! - otherwise it decides at the frame's deadline (`t_capture + deadline`): fallback or hold;
//! - an estimate that arrives after its frame's deadline is late and never applied (counted);
//! - when no new frame's estimate arrives by one frame period after the last deadline, the
//!   deadline passes as a miss (hold; the arbiter's safe stop after too many in a row).

use crate::core::hybrid::{
    newer, Arbiter, ArbiterConfig, Decision, Estimate, FrameKey, MethodId, Policy,
};
use crate::core::kinematics::TendonMm;

/// Timing of the control task.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ControlTiming {
    /// Camera frame period (also the time over which an applied step is spread).
    pub frame_period_ns: u64,
    /// Latest time after a frame's capture at which its estimates are still waited for.
    pub deadline_ns: u64,
}

/// Limits on what the actuator side measures (None: not checked). Either one tripped makes the
/// task stop applying steps (safe stop) until it clears: a setpoint that runs away from a robot
/// that does not follow it (a stalled plant, a servo without torque) or from a measurement
/// that no longer comes is never chased.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ActuatorGuard {
    /// |command - measured|inf above this trips it.
    pub max_tracking_error_mm: Option<f64>,
    /// A newest measurement older than this (or none yet) trips it.
    pub max_state_age_ns: Option<u64>,
}

/// The actuator side's newest measurement of the tendons (servo encoders, not the pose).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measured {
    pub q_mm: TendonMm,
    pub t_ns: u64,
}

/// One decision of the task, with what it was about.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decided {
    pub decision: Decision,
    /// The frame decided; None when a deadline passed without any estimate of a new frame.
    pub frame_seq: Option<u64>,
    /// The same frame's full key (its capture run and time).
    pub frame: Option<FrameKey>,
    /// The setpoint before the decision (`decision.q_mm` is the one after).
    pub setpoint_before_mm: TendonMm,
}

/// What one control cycle produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleOutput {
    /// The command for the actuators this cycle (always finite and within the limits).
    pub command_mm: TendonMm,
    /// The decision, in the cycles that took one.
    pub decided: Option<Decided>,
}

/// A straight move from `from_mm` to `to_mm` over `duration_ns` starting at `t_start_ns`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Ramp {
    from_mm: TendonMm,
    to_mm: TendonMm,
    t_start_ns: u64,
    duration_ns: u64,
}

impl Ramp {
    fn hold(q_mm: TendonMm) -> Self {
        Self {
            from_mm: q_mm,
            to_mm: q_mm,
            t_start_ns: 0,
            duration_ns: 0,
        }
    }

    /// Where the ramp is at `t_ns`: exactly `to_mm` from its end on.
    fn at(&self, t_ns: u64) -> TendonMm {
        let elapsed = t_ns.saturating_sub(self.t_start_ns);
        if elapsed >= self.duration_ns {
            return self.to_mm;
        }
        let f = elapsed as f64 / self.duration_ns as f64;
        self.from_mm + (self.to_mm - self.from_mm) * f
    }
}

/// The control task's state; everything is inline (no allocation per cycle).
#[derive(Debug, Clone)]
pub struct ControlTask {
    arbiter: Arbiter,
    timing: ControlTiming,
    /// Where the applied steps lead (the arbiter's setpoint).
    setpoint_mm: TendonMm,
    /// What is commanded: the ramp from the last command towards the setpoint.
    ramp: Ramp,
    command_mm: TendonMm,
    latest: [Option<Estimate>; 2],
    /// The newest frame decided (applied or missed) and when the next miss is due.
    decided: FrameKey,
    next_deadline_ns: Option<u64>,
    late_estimates: u64,
    future_estimates: u64,
    guard: ActuatorGuard,
    measured: Option<Measured>,
    /// Decisions the guard turned into a safe stop.
    guard_stops: u64,
}

impl ControlTask {
    pub fn new(cfg: ArbiterConfig, timing: ControlTiming, start_mm: TendonMm) -> Self {
        Self {
            arbiter: Arbiter::new(cfg),
            timing,
            setpoint_mm: start_mm,
            ramp: Ramp::hold(start_mm),
            command_mm: start_mm,
            latest: [None, None],
            decided: FrameKey::default(),
            next_deadline_ns: None,
            late_estimates: 0,
            future_estimates: 0,
            guard: ActuatorGuard::default(),
            measured: None,
            guard_stops: 0,
        }
    }

    /// The task with the actuator guard `guard` (off by default).
    pub fn with_guard(mut self, guard: ActuatorGuard) -> Self {
        self.guard = guard;
        self
    }

    /// The actuator side's newest measurement (an older one than held is ignored).
    pub fn observe(&mut self, m: Measured) {
        if self.measured.is_none_or(|h| m.t_ns >= h.t_ns) {
            self.measured = Some(m);
        }
    }

    /// Decisions the actuator guard turned into a safe stop.
    pub fn guard_stops(&self) -> u64 {
        self.guard_stops
    }

    /// Whether the actuator guard trips at `now_ns`.
    pub fn guard_tripped(&self, now_ns: u64) -> bool {
        let stale = self.guard.max_state_age_ns.is_some_and(|age| {
            self.measured.is_none_or(|m| {
                now_ns.saturating_sub(m.t_ns) > age || m.t_ns > now_ns.saturating_add(age)
            })
        });
        let runaway = self.guard.max_tracking_error_mm.is_some_and(|bound| {
            self.measured.is_some_and(|m| {
                let e = (self.command_mm - m.q_mm).amax();
                e > bound || e.is_nan()
            })
        });
        stale || runaway
    }

    pub fn arbiter(&self) -> &Arbiter {
        &self.arbiter
    }

    pub fn timing(&self) -> ControlTiming {
        self.timing
    }

    /// The setpoint the applied steps lead to.
    pub fn setpoint_mm(&self) -> TendonMm {
        self.setpoint_mm
    }

    /// Estimates that arrived after their frame's deadline (never applied).
    pub fn late_estimates(&self) -> u64 {
        self.late_estimates
    }

    /// Offers an estimate received at `now_ns`. Dropped: one from an older frame than the one
    /// held for its method, one that arrives after its frame's deadline (late), and one
    /// captured in the future (a clock or a stamp that cannot be trusted: it would make every
    /// real frame look older).
    pub fn offer(&mut self, e: Estimate, now_ns: u64) {
        if e.t_capture_ns > now_ns {
            self.future_estimates += 1;
            return;
        }
        if now_ns > e.t_capture_ns.saturating_add(self.timing.deadline_ns) {
            self.late_estimates += 1;
            return;
        }
        let held = &mut self.latest[e.method.slot()];
        if held.is_none_or(|h| e.frame() > h.frame()) {
            *held = Some(e);
        }
    }

    /// Estimates dropped for a capture time in the future.
    pub fn future_estimates(&self) -> u64 {
        self.future_estimates
    }

    /// The estimate of the newest frame offered so far (either method).
    pub fn newest(&self) -> Option<Estimate> {
        newer(self.latest[0].as_ref(), self.latest[1].as_ref()).copied()
    }

    fn of_frame(&self, m: MethodId, frame: FrameKey) -> Option<&Estimate> {
        self.latest[m.slot()]
            .as_ref()
            .filter(|e| e.frame() == frame)
    }

    /// Whether the newest frame `n` can be decided before its deadline: Algorithm 1's choice
    /// for it is there, and usable or with nothing better to wait for.
    fn ready(&self, n: &Estimate, now_ns: u64) -> bool {
        let preferred = self.arbiter.preferred(Some(n));
        let Some(e) = self.of_frame(preferred, n.frame()) else {
            return false;
        };
        self.arbiter.cfg.policy != Policy::Hybrid
            || self.of_frame(preferred.other(), n.frame()).is_some()
            || self
                .arbiter
                .check(Some(e), now_ns, &self.setpoint_mm)
                .is_ok()
    }

    /// The command at `t_ns` for the decisions taken so far (the interpolated setpoint).
    pub fn command_at(&self, t_ns: u64) -> TendonMm {
        self.ramp.at(t_ns)
    }

    /// One cycle at time `now_ns`.
    pub fn cycle(&mut self, now_ns: u64) -> CycleOutput {
        let frame = self.timing.frame_period_ns + self.timing.deadline_ns;
        let next_deadline = *self.next_deadline_ns.get_or_insert(now_ns + frame);
        let new_frame = self.newest().filter(|n| n.frame() > self.decided);
        let decide = match &new_frame {
            Some(n) => {
                self.ready(n, now_ns)
                    || now_ns >= n.t_capture_ns.saturating_add(self.timing.deadline_ns)
            }
            None => now_ns >= next_deadline,
        };
        let decided = decide.then(|| self.decide(now_ns, new_frame, next_deadline));
        let next = self.ramp.at(now_ns);
        let limit = self.arbiter.cfg.tendon_limit_mm;
        if next.iter().all(|v| v.is_finite() && v.abs() <= limit) {
            self.command_mm = next;
        }
        CycleOutput {
            command_mm: self.command_mm,
            decided,
        }
    }

    fn decide(&mut self, now_ns: u64, new_frame: Option<Estimate>, next_deadline: u64) -> Decided {
        let before = self.setpoint_mm;
        let d = if self.guard_tripped(now_ns) {
            self.guard_stops += 1;
            self.arbiter.stop_now(now_ns);
            self.arbiter.decide(now_ns, &before, None, None)
        } else {
            self.arbiter.decide(
                now_ns,
                &before,
                self.latest[0].as_ref(),
                self.latest[1].as_ref(),
            )
        };
        self.next_deadline_ns = Some(match &new_frame {
            Some(n) => {
                self.decided = n.frame();
                // A shared-memory stamp: saturate rather than overflow on a bogus one.
                n.t_capture_ns
                    .saturating_add(self.timing.frame_period_ns)
                    .saturating_add(self.timing.deadline_ns)
            }
            None => next_deadline.saturating_add(self.timing.frame_period_ns),
        });
        if d.applied.is_some() {
            // Spread the step over one frame period, from where the command is now.
            self.ramp = Ramp {
                from_mm: self.ramp.at(now_ns),
                to_mm: d.q_mm,
                t_start_ns: now_ns,
                duration_ns: self.timing.frame_period_ns,
            };
            self.setpoint_mm = d.q_mm;
        }
        Decided {
            decision: d,
            frame_seq: new_frame.map(|n| n.frame_seq),
            frame: new_frame.map(|n| n.frame()),
            setpoint_before_mm: before,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::hybrid::{Policy, Reason, Rejection};

    const CFG: ArbiterConfig = ArbiterConfig {
        policy: Policy::Hybrid,
        sad_threshold: 0.1,
        max_age_ns: 100_000_000,
        max_step_mm: 1.0,
        tendon_limit_mm: 15.0,
        max_consecutive_misses: 3,
        bumpless_floor_mm: None,
        stop_latch_ns: 0,
        noise_band: None,
        handover: None,
    };
    const TIMING: ControlTiming = ControlTiming {
        frame_period_ns: 33_000_000,
        deadline_ns: 30_000_000,
    };
    const MS: u64 = 1_000_000;

    fn est(method: MethodId, seq: u64, dq: [f64; 2], sad: f64, found: bool) -> Estimate {
        Estimate {
            method,
            epoch: 1,
            frame_seq: seq,
            t_capture_ns: seq * 33 * MS,
            t_published_ns: seq * 33 * MS,
            t_received_ns: seq * 33 * MS,
            t_done_ns: seq * 33 * MS + 5 * MS,
            unit_step_mm: [0.0; 2],
            dq_mm: dq,
            sad,
            features_found: found,
            valid: true,
        }
    }

    fn decision(out: CycleOutput) -> Option<Decision> {
        out.decided.map(|d| d.decision)
    }

    /// Offers `e` 5 ms after its capture and cycles then: the decision, if any.
    fn offer_and_decide(task: &mut ControlTask, e: Estimate) -> Option<Decision> {
        let t = e.t_capture_ns + 5 * MS;
        task.offer(e, t);
        decision(task.cycle(t))
    }

    #[test]
    fn the_actuator_guard_stops_a_runaway_or_unmeasured_setpoint_and_clears() {
        let guard = ActuatorGuard {
            max_tracking_error_mm: Some(0.5),
            max_state_age_ns: Some(100 * MS),
        };
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros()).with_guard(guard);
        let step = [0.3, 0.0];
        // No measurement yet: stopped, nothing applied.
        let d = offer_and_decide(&mut task, est(MethodId::Ibvs, 1, step, 0.05, true)).unwrap();
        assert_eq!((d.reason, d.applied), (Reason::Stop, None));
        // The robot follows: steps are applied.
        let at = |seq: u64| seq * 33 * MS + 5 * MS;
        task.observe(Measured {
            q_mm: TendonMm::zeros(),
            t_ns: at(2),
        });
        let d = offer_and_decide(&mut task, est(MethodId::Ibvs, 2, step, 0.05, true)).unwrap();
        assert!(d.applied.is_some());
        // The robot stops following (stalled): once the command is 0.5 mm past it, stopped.
        let mut applied = 1;
        for seq in 3..10 {
            let _ = task.cycle(at(seq) - 1);
            task.observe(Measured {
                q_mm: TendonMm::zeros(),
                t_ns: at(seq),
            });
            let d = offer_and_decide(&mut task, est(MethodId::Ibvs, seq, step, 0.05, true));
            applied += usize::from(d.is_some_and(|d| d.applied.is_some()));
        }
        assert_eq!(applied, 2, "0.3 + 0.3 mm: the second step is the last");
        assert!(task.arbiter().stopped() && task.guard_stops() >= 5);
        assert!(
            task.setpoint_mm().x <= 0.6 + 1e-12,
            "{:?}",
            task.setpoint_mm()
        );
        // The measurement stops coming: stale.
        let late = at(20);
        task.observe(Measured {
            q_mm: TendonMm::new(0.6, 0.0),
            t_ns: late - 200 * MS,
        });
        assert!(task.guard_tripped(late));
        // Fresh and caught up: it clears and servoing resumes.
        task.observe(Measured {
            q_mm: TendonMm::new(0.6, 0.0),
            t_ns: late,
        });
        assert!(!task.guard_tripped(late));
        let d = offer_and_decide(&mut task, est(MethodId::Ibvs, 20, step, 0.05, true)).unwrap();
        assert!(d.applied.is_some(), "{d:?}");
    }

    #[test]
    fn a_bogus_sequence_number_or_a_capture_restart_never_blocks_the_newer_frames() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        let step = [0.01, 0.0];
        assert!(
            offer_and_decide(&mut task, est(MethodId::Ibvs, 1, step, 0.05, true))
                .is_some_and(|d| d.applied.is_some())
        );
        // Frame 2 arrives with a corrupt, huge sequence number; frame 3 (normal number) is
        // still newer by its capture time and is applied.
        let bogus = Estimate {
            frame_seq: u64::MAX - 7,
            ..est(MethodId::Ibvs, 2, step, 0.05, true)
        };
        assert!(offer_and_decide(&mut task, bogus).is_some_and(|d| d.applied.is_some()));
        let third = offer_and_decide(&mut task, est(MethodId::Ibvs, 3, step, 0.05, true));
        assert!(third.is_some_and(|d| d.applied.is_some()), "{third:?}");
        // The capture restarts: a new epoch, numbers from 1 again, later capture times.
        let restarted = Estimate {
            epoch: 2,
            frame_seq: 1,
            ..est(MethodId::Ibvs, 4, step, 0.05, true)
        };
        let d = offer_and_decide(&mut task, restarted);
        assert!(d.is_some_and(|d| d.applied.is_some()), "{d:?}");
        // A frame of the old run that comes late is older than everything of the new one.
        let old = Estimate {
            epoch: 1,
            ..est(MethodId::Ibvs, 5, step, 0.05, true)
        };
        assert!(offer_and_decide(&mut task, old).is_none_or(|d| d.applied.is_none()));
    }

    #[test]
    fn an_estimate_captured_in_the_future_is_dropped_and_counted() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        let future = est(MethodId::Ibvs, 1000, [0.01, 0.0], 0.05, true);
        task.offer(future, 40 * MS);
        assert_eq!(task.future_estimates(), 1);
        assert_eq!(task.newest(), None, "it is not held");
        let d = offer_and_decide(&mut task, est(MethodId::Ibvs, 1, [0.01, 0.0], 0.05, true));
        assert!(d.is_some_and(|d| d.applied.is_some()));
    }

    #[test]
    fn applies_the_preferred_estimate_at_once_and_interpolates_over_a_frame() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        let t = 33 * MS + 6 * MS;
        task.offer(est(MethodId::Ibvs, 1, [0.33, -0.66], 0.05, true), t);
        let out = task.cycle(t);
        let decided = out.decided.expect("decided at once");
        let d = decided.decision;
        assert_eq!(
            (d.reason, d.applied.unwrap().method),
            (Reason::Preferred, MethodId::Ibvs)
        );
        assert_eq!(decided.frame_seq, Some(1));
        assert_eq!(decided.setpoint_before_mm, TendonMm::zeros());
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
        // One frame period after the decision the command is the setpoint, exactly.
        assert_eq!(task.command_at(t + 33 * MS), TendonMm::new(0.33, -0.66));
        let out = task.cycle(t + 40 * MS);
        assert_eq!(out.command_mm, TendonMm::new(0.33, -0.66));
        assert!(decision(out).is_none_or(|d| d.applied.is_none()));
    }

    #[test]
    fn waits_for_the_preferred_method_until_the_deadline_then_falls_back() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        // DLBVS is there first, but the frame is close and shows features: IBVS is preferred.
        task.offer(est(MethodId::Dlbvs, 1, [0.2, 0.0], 0.05, true), 40 * MS);
        assert!(task.cycle(33 * MS + 10 * MS).decided.is_none());
        let d = decision(task.cycle(33 * MS + 30 * MS)).expect("deadline");
        assert_eq!((d.preferred, d.reason), (MethodId::Ibvs, Reason::Fallback));
        assert_eq!(d.preferred_rejection, Some(Rejection::Missing));
    }

    #[test]
    fn an_unusable_preferred_estimate_waits_for_the_other_method_of_the_same_frame() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        let invalid = Estimate {
            valid: false,
            ..est(MethodId::Ibvs, 1, [0.0; 2], 0.05, true)
        };
        task.offer(invalid, 34 * MS);
        assert!(
            task.cycle(34 * MS).decided.is_none(),
            "DLBVS may still come"
        );
        task.offer(est(MethodId::Dlbvs, 1, [0.2, 0.0], 0.05, true), 36 * MS);
        let d = decision(task.cycle(36 * MS)).expect("both are there");
        assert_eq!(
            (d.reason, d.preferred_rejection),
            (Reason::Fallback, Some(Rejection::Invalid))
        );
        // Without a fallback (one method alone) there is nothing to wait for.
        let only = ArbiterConfig {
            policy: Policy::Only(MethodId::Ibvs),
            ..CFG
        };
        let mut task = ControlTask::new(only, TIMING, TendonMm::zeros());
        task.offer(invalid, 34 * MS);
        let d = decision(task.cycle(34 * MS)).expect("decided at once");
        assert_eq!(d.reason, Reason::Hold);
    }

    #[test]
    fn an_estimate_after_its_frames_deadline_is_late_and_never_applied() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::zeros());
        let e = est(MethodId::Ibvs, 1, [0.1, 0.0], 0.05, true);
        task.offer(e, e.t_capture_ns + TIMING.deadline_ns + 1);
        assert_eq!(task.late_estimates(), 1);
        assert_eq!(task.newest(), None);
        // Exactly at the deadline it is still in time.
        task.offer(e, e.t_capture_ns + TIMING.deadline_ns);
        assert_eq!(task.newest(), Some(e));
    }

    #[test]
    fn counts_a_miss_per_frame_without_estimates_and_stops() {
        let mut task = ControlTask::new(CFG, TIMING, TendonMm::new(1.0, 1.0));
        task.offer(est(MethodId::Ibvs, 1, [0.1, 0.0], 0.05, true), 40 * MS);
        task.cycle(40 * MS);
        // The estimators fall silent: one miss per frame period, then the safe stop.
        let mut reasons = Vec::new();
        let mut t = 40 * MS;
        while t < 40 * MS + 200 * MS {
            t += MS;
            if let Some(d) = task.cycle(t).decided {
                assert_eq!(d.frame_seq, None);
                reasons.push(d.decision.reason);
            }
        }
        assert_eq!(&reasons[..3], &[Reason::Hold, Reason::Hold, Reason::Stop]);
        assert!(task.arbiter().stopped());
        assert_eq!(
            task.setpoint_mm(),
            TendonMm::new(1.1, 1.0),
            "holds the last setpoint"
        );
        assert_eq!(task.command_at(t), TendonMm::new(1.1, 1.0));
    }
}
