//! Hybrid visual servoing: the paper's Algorithm 1 and the freshness arbiter of DESIGN.md
//! ("HVS switching and the deadline"). Pure: time, estimates and the setpoint are passed in.
//!
//! Algorithm 1 prefers IBVS while `SAD < threshold` and the four features are detected, DLBVS
//! otherwise. The arbiter then decides at each control deadline what to apply:
//! - an estimate is applied at most once, and never one whose frame is not newer than the last
//!   applied frame (duplicates and reordered arrivals are dropped);
//! - never one whose frame is older than the deadline (`now - t_capture > max_age`);
//! - never a non-finite one, one marked invalid, one with a step beyond `max_step_mm` or one that
//!   would take the setpoint outside the tendon limits;
//! - if the preferred method has no usable estimate, the other method's usable estimate is applied
//!   (fallback); if neither has one, the setpoint is held and a miss is counted;
//! - after `max_consecutive_misses` misses in a row the arbiter enters a safe stop (hold, flagged)
//!   and leaves it as soon as a usable estimate arrives;
//! - bumpless switch (optional): when IBVS takes over from DLBVS (Algorithm 1's choice, not a
//!   fallback), its steps are scaled down to no more than the last applied DLBVS step (|dq|_inf,
//!   at least `bumpless_floor_mm`), so the tendon velocity does not jump up at the switch; the cap
//!   holds for that IBVS segment until the step IBVS asks for exceeds the one it asked for at the
//!   switch (the error grew past it: a disturbance, corrected at the full step from then on). A
//!   hold forgets the last step, so IBVS resumes after a miss uncapped;
//! - noise band (optional, [`crate::core::noise_band`]): each method's step is scaled down per
//!   tendon once the error it sees is inside the noise it shows (estimated online);
//! - handover (optional, [`crate::core::handover`]): a DLBVS segment entered from IBVS takes its
//!   task error relative to the offset between the network and IBVS's last estimate.

use crate::core::handover::{Handover, HandoverParams};
use crate::core::kinematics::TendonMm;
use crate::core::noise_band::{BandView, NoiseBand, NoiseBandParams};

pub use crate::core::estimate::{newer, Estimate, FrameKey, MethodId};

/// Algorithm 1: IBVS when `SAD < threshold` and the features are detected, else DLBVS.
pub fn preferred_method(sad: f64, features_found: bool, threshold: f64) -> MethodId {
    if sad < threshold && features_found {
        MethodId::Ibvs
    } else {
        MethodId::Dlbvs
    }
}

/// Which estimates the arbiter may apply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Policy {
    /// HVS: Algorithm 1 picks the preferred method; the other one is the fallback.
    Hybrid,
    /// One method alone (IBVS or DLBVS baseline): always preferred, no fallback.
    Only(MethodId),
}

/// Limits of the arbiter.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ArbiterConfig {
    pub policy: Policy,
    /// Algorithm 1's SAD threshold.
    pub sad_threshold: f64,
    /// Oldest frame (capture time) an applied estimate may come from.
    pub max_age_ns: u64,
    /// Largest applied step, |dq|_inf.
    pub max_step_mm: f64,
    /// |q_i| limit of the setpoint.
    pub tendon_limit_mm: f64,
    /// Misses in a row before the safe stop.
    pub max_consecutive_misses: u32,
    /// Bumpless switch DLBVS -> IBVS (see the module docs); None = off.
    pub bumpless_floor_mm: Option<f64>,
    /// A safe stop lasts at least this long (0: it clears on the first usable estimate).
    pub stop_latch_ns: u64,
    /// Noise-aware step scaling per method (see the module docs); None = off.
    #[serde(default)]
    pub noise_band: Option<NoiseBandParams>,
    /// DLBVS re-referenced at the handover from IBVS (see the module docs); None = off.
    #[serde(default)]
    pub handover: Option<HandoverParams>,
}

/// Why an estimate was applied, or why nothing was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    /// Algorithm 1's choice had a usable estimate.
    Preferred,
    /// Algorithm 1's choice had none; the other method's was used.
    Fallback,
    /// Nothing usable: the setpoint is held and a miss counted.
    Hold,
    /// Safe stop after too many misses in a row (hold, flagged).
    Stop,
}

impl Reason {
    /// The reason's code on the wire and in records (0 preferred, 1 fallback, 2 hold, 3 stop).
    pub fn code(self) -> u8 {
        match self {
            Reason::Preferred => 0,
            Reason::Fallback => 1,
            Reason::Hold => 2,
            Reason::Stop => 3,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Reason::Preferred => "preferred",
            Reason::Fallback => "fallback",
            Reason::Hold => "hold",
            Reason::Stop => "stop",
        }
    }
}

/// Why a candidate estimate was not usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    Missing,
    AlreadyApplied,
    Stale,
    Invalid,
    NonFinite,
    StepTooLarge,
    OutOfLimits,
}

impl Rejection {
    pub fn name(self) -> &'static str {
        match self {
            Rejection::Missing => "missing",
            Rejection::AlreadyApplied => "already-applied",
            Rejection::Stale => "stale",
            Rejection::Invalid => "invalid",
            Rejection::NonFinite => "non-finite",
            Rejection::StepTooLarge => "step-too-large",
            Rejection::OutOfLimits => "out-of-limits",
        }
    }
}

/// The arbiter's decision at one deadline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The estimate applied, if any.
    pub applied: Option<Estimate>,
    /// Algorithm 1's choice for this deadline.
    pub preferred: MethodId,
    pub reason: Reason,
    /// Why the preferred method's estimate was not used (None when it was).
    pub preferred_rejection: Option<Rejection>,
    /// The new setpoint (unchanged unless an estimate was applied).
    pub q_mm: TendonMm,
    /// Factor in (0, 1] the applied estimate's step was scaled by (bumpless switch), 1 if not.
    pub step_scale: f64,
    /// Factors in (0, 1] per tendon of the noise band (after the bumpless one), 1 if off.
    pub noise_scale: [f64; 2],
    /// Both methods' noise bands after the decision.
    pub bands: BandView,
}

/// State of the freshness arbiter.
#[derive(Debug, Clone, PartialEq)]
pub struct Arbiter {
    pub cfg: ArbiterConfig,
    last_applied_frame: Option<FrameKey>,
    consecutive_misses: u32,
    total_misses: u64,
    stopped: bool,
    /// When the current safe stop began.
    stopped_at_ns: u64,
    /// Method, |dq|_inf and reason of the last applied step (None after a miss).
    last_step: Option<(MethodId, f64, Reason)>,
    /// Bumpless cap of the current IBVS segment: (cap, step IBVS asked for at the switch).
    ibvs_cap: Option<(f64, f64)>,
    /// The noise band of IBVS and of DLBVS, when on.
    noise: Option<[NoiseBand; 2]>,
    /// The IBVS -> DLBVS handover, when on (hybrid policy only).
    handover: Option<Handover>,
}

impl Arbiter {
    pub fn new(cfg: ArbiterConfig) -> Self {
        Self {
            cfg,
            last_applied_frame: None,
            consecutive_misses: 0,
            total_misses: 0,
            stopped: false,
            stopped_at_ns: 0,
            last_step: None,
            ibvs_cap: None,
            noise: cfg.noise_band.map(|c| [NoiseBand::new(c); 2]),
            handover: cfg
                .handover
                .filter(|_| cfg.policy == Policy::Hybrid)
                .map(Handover::new),
        }
    }

    /// The noise band: scales a checked step per tendon by factors in (0, 1], which keeps it
    /// finite, within the step limit and within the tendon limits (as for the bumpless switch).
    fn noise_scaled(&mut self, mut e: Estimate, q_mm: &TendonMm) -> (Estimate, [f64; 2]) {
        let Some(bands) = &mut self.noise else {
            return (e, [1.0; 2]);
        };
        let other = bands[e.method.other().slot()];
        let band = &mut bands[e.method.slot()];
        band.seed_from(&other);
        let s = band.apply(&e.unit_step_mm, q_mm);
        e.dq_mm = [e.dq_mm[0] * s[0], e.dq_mm[1] * s[1]];
        (e, s)
    }

    pub fn total_misses(&self) -> u64 {
        self.total_misses
    }

    pub fn consecutive_misses(&self) -> u32 {
        self.consecutive_misses
    }

    /// Enters the safe stop now (the actuator guard tripped); a usable estimate ends it as
    /// after misses (after the latch).
    pub fn stop_now(&mut self, now_ns: u64) {
        if !self.stopped {
            self.stopped = true;
            self.stopped_at_ns = now_ns;
        }
    }

    pub fn stopped(&self) -> bool {
        self.stopped
    }

    /// Checks one candidate against the freshness and bounds rules.
    pub fn check(
        &self,
        e: Option<&Estimate>,
        now_ns: u64,
        q_mm: &TendonMm,
    ) -> Result<Estimate, Rejection> {
        let e = *e.ok_or(Rejection::Missing)?;
        if self
            .last_applied_frame
            .is_some_and(|last| e.frame() <= last)
        {
            return Err(Rejection::AlreadyApplied);
        }
        if e.t_capture_ns > now_ns || now_ns - e.t_capture_ns > self.cfg.max_age_ns {
            return Err(Rejection::Stale);
        }
        if !e.valid {
            return Err(Rejection::Invalid);
        }
        if !e.dq_mm.iter().all(|v| v.is_finite()) {
            return Err(Rejection::NonFinite);
        }
        if e.dq_mm.iter().any(|v| v.abs() > self.cfg.max_step_mm) {
            return Err(Rejection::StepTooLarge);
        }
        let next = q_mm + TendonMm::from(e.dq_mm);
        if !next
            .iter()
            .all(|v| v.is_finite() && v.abs() <= self.cfg.tendon_limit_mm)
        {
            return Err(Rejection::OutOfLimits);
        }
        Ok(e)
    }

    /// The method the arbiter prefers given the estimate of the newest frame: Algorithm 1 under
    /// [`Policy::Hybrid`], the only method otherwise. Estimators that run lazily (the lockstep
    /// simulator computes the fallback only when needed) ask this first.
    pub fn preferred(&self, newest: Option<&Estimate>) -> MethodId {
        match self.cfg.policy {
            Policy::Only(m) => m,
            Policy::Hybrid => newest.map_or(MethodId::Dlbvs, |e| {
                preferred_method(e.sad, e.features_found, self.cfg.sad_threshold)
            }),
        }
    }

    /// The bumpless switch: caps the step of a checked IBVS estimate in a segment entered from
    /// DLBVS. Scaling by a factor in (0, 1] keeps a checked step finite, within the step limit
    /// and (the limits being a box around the origin that holds q) within the tendon limits.
    fn bumpless(&mut self, mut e: Estimate) -> (Estimate, f64) {
        let Some(floor_mm) = self.cfg.bumpless_floor_mm else {
            return (e, 1.0);
        };
        if e.method != MethodId::Ibvs || self.cfg.policy != Policy::Hybrid {
            self.ibvs_cap = None;
            return (e, 1.0);
        }
        let asked = amax(&e.dq_mm);
        if self.ibvs_cap.is_none() {
            if let Some((MethodId::Dlbvs, last, Reason::Preferred)) = self.last_step {
                self.ibvs_cap = Some((last.max(floor_mm), asked));
            }
        }
        let Some((cap, asked_at_switch)) = self.ibvs_cap else {
            return (e, 1.0);
        };
        if asked > asked_at_switch {
            self.ibvs_cap = None;
            return (e, 1.0);
        }
        if asked <= cap {
            return (e, 1.0);
        }
        let scale = cap / asked;
        e.dq_mm = [e.dq_mm[0] * scale, e.dq_mm[1] * scale];
        (e, scale)
    }

    /// Returns to the initial state (no frame applied, no misses) for a new run.
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg);
    }

    /// The decision at deadline `now_ns` for setpoint `q_mm`, given the latest estimate of each
    /// method (None if there is none). Algorithm 1 uses the SAD and feature flag of the newest
    /// frame among the candidates.
    pub fn decide(
        &mut self,
        now_ns: u64,
        q_mm: &TendonMm,
        ibvs: Option<&Estimate>,
        dlbvs: Option<&Estimate>,
    ) -> Decision {
        let mut decision = self.decide_step(now_ns, q_mm, ibvs, dlbvs);
        decision.bands = self.band_view();
        decision
    }

    /// [`Arbiter::decide`] before the bands' view is attached.
    fn decide_step(
        &mut self,
        now_ns: u64,
        q_mm: &TendonMm,
        ibvs: Option<&Estimate>,
        dlbvs: Option<&Estimate>,
    ) -> Decision {
        let newest = newer(ibvs, dlbvs);
        let preferred = self.preferred(newest);
        if self.stopped && now_ns.saturating_sub(self.stopped_at_ns) < self.cfg.stop_latch_ns {
            // Latched: nothing is applied until the stop has lasted its minimum time.
            return Decision::no_step(preferred, Reason::Stop, None, q_mm);
        }
        // The DLBVS candidate as the handover would apply it (checked as such below).
        let (dlbvs, offset_mm) = match (&self.handover, dlbvs) {
            (Some(h), Some(e)) => {
                let (e, off) = h.rereferenced(*e, q_mm, &self.disagreement_noise_mm());
                (Some(e), off)
            }
            _ => (dlbvs.copied(), [0.0; 2]),
        };
        let pick = |m: MethodId| match m {
            MethodId::Ibvs => ibvs,
            MethodId::Dlbvs => dlbvs.as_ref(),
        };
        let first = self.check(pick(preferred), now_ns, q_mm);
        let (chosen, reason) = match first {
            Ok(e) => (Some(e), Reason::Preferred),
            Err(_) if self.cfg.policy != Policy::Hybrid => (None, Reason::Hold),
            Err(_) => match self.check(pick(preferred.other()), now_ns, q_mm) {
                Ok(e) => (Some(e), Reason::Fallback),
                Err(_) => (None, Reason::Hold),
            },
        };
        let rejection = first.err();
        let mut decision = match chosen {
            Some(e) => self.apply(e, reason, q_mm, offset_mm),
            None => self.miss(now_ns, q_mm),
        };
        decision.preferred = preferred;
        decision.preferred_rejection = rejection;
        decision
    }

    /// The noise bands as they stand.
    pub fn band_view(&self) -> BandView {
        self.noise.as_ref().map_or(BandView::OFF, BandView::of)
    }

    /// The standard deviation per tendon of a handover's disagreement between IBVS's error (as
    /// the handover keeps it) and one DLBVS frame, from the noise bands (zeros without them).
    fn disagreement_noise_mm(&self) -> [f64; 2] {
        let Some([ibvs, dlbvs]) = &self.noise else {
            return [0.0; 2];
        };
        let frame = if dlbvs.untrained() { ibvs } else { dlbvs }.sigma_mm();
        let error = ibvs.error_sigma_mm();
        std::array::from_fn(|i| error[i].hypot(frame[i]))
    }

    /// Applies a checked estimate: the handover follows it, then the bumpless cap and the noise
    /// band scale its step.
    fn apply(
        &mut self,
        e: Estimate,
        reason: Reason,
        q_mm: &TendonMm,
        offset_mm: [f64; 2],
    ) -> Decision {
        let (e, step_scale) = self.bumpless(e);
        let (e, noise_scale) = self.noise_scaled(e, q_mm);
        if let Some(h) = &mut self.handover {
            // IBVS's view of the error for the next handover: its filtered error when the band
            // keeps one (one frame's noise would be carried through the whole DLBVS segment).
            let filtered = match (e.method, &self.noise) {
                (MethodId::Ibvs, Some(bands)) => bands[e.method.slot()].error_mm(),
                _ => None,
            };
            let seen = Estimate {
                unit_step_mm: filtered.unwrap_or(e.unit_step_mm),
                ..e
            };
            h.applied(&seen, q_mm, offset_mm);
        }
        self.last_step = Some((e.method, amax(&e.dq_mm), reason));
        self.last_applied_frame = Some(e.frame());
        self.consecutive_misses = 0;
        self.stopped = false;
        Decision {
            applied: Some(e),
            preferred: e.method,
            reason,
            preferred_rejection: None,
            q_mm: q_mm + TendonMm::from(e.dq_mm),
            step_scale,
            noise_scale,
            // Attached by `decide`.
            bands: BandView::OFF,
        }
    }

    /// No usable estimate: a hold, or a safe stop after too many in a row.
    fn miss(&mut self, now_ns: u64, q_mm: &TendonMm) -> Decision {
        self.last_step = None;
        self.consecutive_misses = self.consecutive_misses.saturating_add(1);
        self.total_misses += 1;
        if self.consecutive_misses >= self.cfg.max_consecutive_misses && !self.stopped {
            self.stopped = true;
            self.stopped_at_ns = now_ns;
        }
        let reason = if self.stopped {
            Reason::Stop
        } else {
            Reason::Hold
        };
        Decision::no_step(MethodId::Ibvs, reason, None, q_mm)
    }
}

impl Decision {
    /// A decision that applies nothing: the setpoint stays at `q_mm`.
    fn no_step(
        preferred: MethodId,
        reason: Reason,
        preferred_rejection: Option<Rejection>,
        q_mm: &TendonMm,
    ) -> Self {
        Decision {
            applied: None,
            preferred,
            reason,
            preferred_rejection,
            q_mm: *q_mm,
            step_scale: 1.0,
            noise_scale: [1.0; 2],
            bands: BandView::OFF,
        }
    }
}

/// |v|_inf of a step.
fn amax(v: &[f64; 2]) -> f64 {
    v[0].abs().max(v[1].abs())
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: ArbiterConfig = ArbiterConfig {
        policy: Policy::Hybrid,
        sad_threshold: 0.06,
        max_age_ns: 100_000_000,
        max_step_mm: 1.0,
        tendon_limit_mm: 15.0,
        max_consecutive_misses: 3,
        bumpless_floor_mm: None,
        stop_latch_ns: 0,
        noise_band: None,
        handover: None,
    };

    #[test]
    fn bumpless_switch_caps_ibvs_at_the_last_dlbvs_step_until_the_error_grows() {
        let mut a = Arbiter::new(ArbiterConfig {
            bumpless_floor_mm: Some(0.01),
            sad_threshold: 0.5,
            ..CFG
        });
        let mut q = TendonMm::new(5.0, -4.0);
        let seq = std::cell::Cell::new(0u64);
        let step = |a: &mut Arbiter, q: &mut TendonMm, m: MethodId, dq: [f64; 2]| {
            seq.set(seq.get() + 1);
            let t = seq.get() * 33_000_000;
            let e = est(
                m,
                seq.get(),
                t,
                dq,
                if m == MethodId::Ibvs { 0.1 } else { 0.9 },
                true,
            );
            let (i, d) = match m {
                MethodId::Ibvs => (Some(e), None),
                MethodId::Dlbvs => (None, Some(e)),
            };
            let dec = a.decide(t + 1_000_000, q, i.as_ref(), d.as_ref());
            assert_eq!(dec.applied.unwrap().method, m);
            *q = dec.q_mm;
            (dec.applied.unwrap().dq_mm, dec.step_scale)
        };
        assert_eq!(
            step(&mut a, &mut q, MethodId::Dlbvs, [-0.3, 0.2]),
            ([-0.3, 0.2], 1.0)
        );
        // The switch: IBVS asks for 0.9, gets the DLBVS step's 0.3 in its own direction.
        let (dq, s) = step(&mut a, &mut q, MethodId::Ibvs, [-0.9, 0.6]);
        assert!(
            (s - 1.0 / 3.0).abs() < 1e-12 && (dq[0] + 0.3).abs() < 1e-12,
            "{dq:?} {s}"
        );
        // Still capped while IBVS asks for less than at the switch ...
        let (dq, _) = step(&mut a, &mut q, MethodId::Ibvs, [-0.6, 0.5]);
        assert!((dq[0] + 0.3).abs() < 1e-12);
        // ... and untouched once it asks for less than the cap.
        assert_eq!(
            step(&mut a, &mut q, MethodId::Ibvs, [-0.2, 0.1]),
            ([-0.2, 0.1], 1.0)
        );
        // The error grew past the switch's (a knock): full step, and the cap is gone.
        assert_eq!(
            step(&mut a, &mut q, MethodId::Ibvs, [0.95, 0.0]),
            ([0.95, 0.0], 1.0)
        );
        assert_eq!(
            step(&mut a, &mut q, MethodId::Ibvs, [0.7, 0.0]),
            ([0.7, 0.0], 1.0)
        );
        // A switch after a zero DLBVS step is capped at the floor, not frozen.
        step(&mut a, &mut q, MethodId::Dlbvs, [0.0, 0.0]);
        let (dq, _) = step(&mut a, &mut q, MethodId::Ibvs, [0.5, 0.0]);
        assert!((dq[0] - 0.01).abs() < 1e-12, "{dq:?}");
        // A DLBVS fallback inside an IBVS segment does not arm the cap.
        let t = 100 * 33_000_000;
        let fallback = est(MethodId::Dlbvs, 100, t, [0.05, 0.0], 0.1, true);
        let dec = a.decide(t + 1_000_000, &q, None, Some(&fallback));
        assert_eq!(dec.reason, Reason::Fallback);
        q = dec.q_mm;
        seq.set(100);
        assert_eq!(
            step(&mut a, &mut q, MethodId::Ibvs, [0.4, 0.0]),
            ([0.4, 0.0], 1.0)
        );
        // After a reset (or a miss) nothing is remembered: IBVS starts uncapped.
        step(&mut a, &mut q, MethodId::Dlbvs, [0.0, 0.0]);
        a.reset();
        assert_eq!(
            step(&mut a, &mut q, MethodId::Ibvs, [0.5, 0.0]),
            ([0.5, 0.0], 1.0)
        );
        // Off: nothing is scaled.
        let mut off = Arbiter::new(ArbiterConfig {
            sad_threshold: 0.5,
            ..CFG
        });
        step(&mut off, &mut q, MethodId::Dlbvs, [-0.3, 0.2]);
        assert_eq!(
            step(&mut off, &mut q, MethodId::Ibvs, [-0.9, 0.6]),
            ([-0.9, 0.6], 1.0)
        );
    }

    fn est(method: MethodId, seq: u64, t_ns: u64, dq: [f64; 2], sad: f64, found: bool) -> Estimate {
        Estimate {
            method,
            epoch: 1,
            frame_seq: seq,
            t_capture_ns: t_ns,
            t_published_ns: t_ns,
            t_received_ns: t_ns,
            t_done_ns: t_ns + 1_000_000,
            unit_step_mm: [0.0; 2],
            dq_mm: dq,
            sad,
            features_found: found,
            valid: true,
        }
    }

    #[test]
    fn algorithm_1_prefers_ibvs_only_below_threshold_with_features() {
        assert_eq!(preferred_method(0.05, true, 0.06), MethodId::Ibvs);
        assert_eq!(preferred_method(0.05, false, 0.06), MethodId::Dlbvs);
        assert_eq!(preferred_method(0.07, true, 0.06), MethodId::Dlbvs);
        assert_eq!(preferred_method(f64::NAN, true, 0.06), MethodId::Dlbvs);
    }

    #[test]
    fn falls_back_then_holds_then_stops_and_resumes() {
        let mut a = Arbiter::new(CFG);
        let q = TendonMm::zeros();
        let i = est(MethodId::Ibvs, 1, 0, [0.1, 0.0], 0.03, true);
        let mut d = est(MethodId::Dlbvs, 1, 0, [0.2, 0.0], 0.03, true);
        let r = a.decide(10, &q, Some(&i), Some(&d));
        assert_eq!((r.preferred, r.reason), (MethodId::Ibvs, Reason::Preferred));
        assert_eq!(r.q_mm, TendonMm::new(0.1, 0.0));
        // Same frame again: nothing new -> hold, one miss.
        let r = a.decide(20, &r.q_mm, Some(&i), Some(&d));
        assert_eq!(r.reason, Reason::Hold);
        assert_eq!(a.total_misses(), 1);
        // IBVS missing for frame 2, DLBVS has it: fallback.
        d.frame_seq = 2;
        let r = a.decide(30, &q, None, Some(&d));
        assert_eq!((r.preferred, r.reason), (MethodId::Ibvs, Reason::Fallback));
        assert_eq!(r.preferred_rejection, Some(Rejection::Missing));
        // Three misses in a row -> safe stop; fresh data resumes.
        for k in 0..3 {
            let r = a.decide(40 + k, &q, None, None);
            assert_eq!(r.reason, if k < 2 { Reason::Hold } else { Reason::Stop });
        }
        assert!(a.stopped());
        d.frame_seq = 3;
        let r = a.decide(50, &q, None, Some(&d));
        assert_eq!(r.reason, Reason::Fallback);
        assert!(r.applied.is_some() && !a.stopped());
        assert_eq!(a.consecutive_misses(), 0);
    }

    #[test]
    fn a_latched_safe_stop_ignores_usable_estimates_until_its_time_is_up() {
        let mut a = Arbiter::new(ArbiterConfig {
            stop_latch_ns: 500,
            ..CFG
        });
        let q = TendonMm::zeros();
        for k in 0..3 {
            let _ = a.decide(100 + k, &q, None, None);
        }
        assert!(a.stopped(), "stopped at t = 102");
        let mut d = est(MethodId::Dlbvs, 1, 0, [0.2, 0.0], 0.5, false);
        let r = a.decide(300, &q, None, Some(&d));
        assert_eq!((r.reason, r.applied), (Reason::Stop, None), "latched");
        assert_eq!(a.total_misses(), 3, "a latched decision is not a miss");
        d.frame_seq = 2;
        let r = a.decide(602, &q, None, Some(&d));
        assert_eq!(r.reason, Reason::Preferred, "the latch is over: resumes");
        assert!(!a.stopped());
    }

    #[test]
    fn a_single_method_policy_never_falls_back() {
        let mut a = Arbiter::new(ArbiterConfig {
            policy: Policy::Only(MethodId::Ibvs),
            ..CFG
        });
        let q = TendonMm::zeros();
        // Algorithm 1 would pick DLBVS (SAD above the threshold); the policy keeps IBVS.
        let i = est(MethodId::Ibvs, 1, 0, [0.1, 0.0], 0.5, true);
        let d = est(MethodId::Dlbvs, 2, 0, [0.2, 0.0], 0.5, true);
        let r = a.decide(10, &q, Some(&i), Some(&d));
        assert_eq!((r.preferred, r.reason), (MethodId::Ibvs, Reason::Preferred));
        let r = a.decide(20, &r.q_mm, None, Some(&d));
        assert_eq!(r.reason, Reason::Hold);
        assert_eq!(r.applied, None);
        a.reset();
        assert_eq!((a.total_misses(), a.stopped()), (0, false));
    }

    #[test]
    fn rejects_stale_non_finite_large_and_out_of_limit_steps() {
        let a = Arbiter::new(CFG);
        let q = TendonMm::new(14.5, 0.0);
        let base = est(MethodId::Dlbvs, 5, 1_000, [0.1, 0.0], 0.1, false);
        assert_eq!(
            a.check(Some(&base), 1_000 + CFG.max_age_ns + 1, &q),
            Err(Rejection::Stale)
        );
        let nan = Estimate {
            dq_mm: [f64::NAN, 0.0],
            ..base
        };
        assert_eq!(a.check(Some(&nan), 2_000, &q), Err(Rejection::NonFinite));
        let big = Estimate {
            dq_mm: [0.0, 1.5],
            ..base
        };
        assert_eq!(a.check(Some(&big), 2_000, &q), Err(Rejection::StepTooLarge));
        let out = Estimate {
            dq_mm: [0.6, 0.0],
            ..base
        };
        assert_eq!(a.check(Some(&out), 2_000, &q), Err(Rejection::OutOfLimits));
        let invalid = Estimate {
            valid: false,
            ..base
        };
        assert_eq!(a.check(Some(&invalid), 2_000, &q), Err(Rejection::Invalid));
        let future = Estimate {
            t_capture_ns: 3_000,
            ..base
        };
        assert_eq!(a.check(Some(&future), 2_000, &q), Err(Rejection::Stale));
        assert!(a.check(Some(&base), 2_000, &q).is_ok());
    }
}
