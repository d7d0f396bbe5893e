//! Faults injected into what the controller receives of each frame (fault plans): a frame whose
//! estimates never arrive or arrive late, twice, with a non-finite or absurd step, stamped in
//! the future, with a corrupt sequence number, or a camera that restarts. Pure and seeded: the
//! same plan and seed hit the same frames every run, so a fault test is exact.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::core::estimate::Estimate;

/// What happens to the estimates of a frame the fault hits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameFault {
    /// They never arrive (a dropped frame).
    Drop,
    /// They arrive this much later.
    Late { delay_ns: u64 },
    /// Each arrives twice.
    Duplicate,
    /// Their step is NaN.
    NonFinite,
    /// Their step is this many mm on both tendons.
    Absurd { dq_mm: f64 },
    /// Their capture time lies this far in the future.
    FutureDated { ahead_ns: u64 },
    /// Their sequence number is corrupt (huge).
    HugeSequence,
    /// The camera restarts at this frame: a new capture run, numbers from 1 again.
    CaptureRestart,
    /// The camera delivers the previous frame's pixels again with a fresh stamp (a frozen
    /// driver): a fault of the capture process only; estimates pass [`FrameFaults::apply`] as
    /// they are.
    Frozen,
    /// The frame's pixels are garbled (a torn or corrupted transfer); its header is intact.
    /// A fault of the capture process only, like [`Self::Frozen`].
    Corrupt,
}

impl FrameFault {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Drop => "drop",
            Self::Late { .. } => "late",
            Self::Duplicate => "duplicate",
            Self::NonFinite => "non-finite",
            Self::Absurd { .. } => "absurd",
            Self::FutureDated { .. } => "future-dated",
            Self::HugeSequence => "huge-sequence",
            Self::CaptureRestart => "capture-restart",
            Self::Frozen => "frozen",
            Self::Corrupt => "corrupt",
        }
    }

    /// Whether the real-time runtime injects it in the capture process (what is published of a
    /// frame) rather than in the estimator (what is estimated of it).
    pub fn in_capture(&self) -> bool {
        !matches!(self, Self::NonFinite | Self::Absurd { .. })
    }
}

/// What the capture process does with the current frame under its faults.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CaptureEffects {
    /// Not published at all.
    pub dropped: bool,
    /// Published this much after its capture.
    pub delay_ns: u64,
    /// Published twice.
    pub duplicated: bool,
    /// Stamped this far in the future.
    pub ahead_ns: u64,
    /// Its sequence number is corrupt (huge).
    pub huge_sequence: bool,
    /// A new capture run starts with it (new epoch, numbers from 1).
    pub restart: bool,
    /// The previous frame's pixels again.
    pub frozen: bool,
    /// Garbled pixels.
    pub corrupt: bool,
}

/// A fault of a plan: which frames it may hit (1-based, inclusive) and how likely.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedFault {
    pub fault: FrameFault,
    pub from_iteration: u32,
    pub to_iteration: u32,
    pub probability: f64,
}

/// Most planned faults of one plan (the frame's hits are kept inline).
pub const MAX_PLANNED_FAULTS: usize = 16;

/// A plan in progress: which faults hit the current frame, and how often each hit so far.
#[derive(Debug, Clone)]
pub struct FrameFaults {
    plan: heapless::Vec<PlannedFault, MAX_PLANNED_FAULTS>,
    rng: ChaCha8Rng,
    hit: [bool; MAX_PLANNED_FAULTS],
    injected: [u64; MAX_PLANNED_FAULTS],
    /// Capture restarts so far, and the sequence number the current run starts after.
    restarts: u64,
    seq_base: u64,
}

impl FrameFaults {
    /// The plan's faults beyond [`MAX_PLANNED_FAULTS`] are dropped (the config refuses them).
    pub fn new(plan: &[PlannedFault], seed: u64) -> Self {
        Self {
            plan: plan.iter().copied().take(MAX_PLANNED_FAULTS).collect(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            hit: [false; MAX_PLANNED_FAULTS],
            injected: [0; MAX_PLANNED_FAULTS],
            restarts: 0,
            seq_base: 0,
        }
    }

    /// Draws which faults hit frame `iteration` (one draw per fault and frame, inside its window
    /// or not, so that a window does not shift the others' draws).
    pub fn begin_frame(&mut self, iteration: u32) {
        for (k, f) in self.plan.iter().enumerate() {
            let draw: f64 = self.rng.gen();
            let inside = (f.from_iteration..=f.to_iteration).contains(&iteration);
            self.hit[k] = inside && draw < f.probability;
            if self.hit[k] {
                self.injected[k] += 1;
                if f.fault == FrameFault::CaptureRestart {
                    self.restarts += 1;
                    self.seq_base = u64::from(iteration) - 1;
                }
            }
        }
    }

    /// Which planned faults hit the current frame: bit k for the plan's fault k.
    pub fn hits(&self) -> u16 {
        self.hit[..self.plan.len()]
            .iter()
            .enumerate()
            .filter(|(_, h)| **h)
            .fold(0, |m, (k, _)| m | 1 << k)
    }

    /// Frames each planned fault hit so far (in plan order).
    pub fn injected(&self) -> &[u64] {
        &self.injected[..self.plan.len()]
    }

    /// What becomes of one estimate of the current frame, due at `arrives_ns`: none, one or two
    /// deliveries `(arrival time, estimate)`.
    pub fn apply(&self, arrives_ns: u64, e: Estimate) -> heapless::Vec<(u64, Estimate), 2> {
        let mut e = Estimate {
            epoch: e.epoch + self.restarts,
            frame_seq: e.frame_seq - self.seq_base.min(e.frame_seq - 1),
            ..e
        };
        let (mut at, mut copies) = (arrives_ns, 1);
        for (f, _) in self.plan.iter().zip(&self.hit).filter(|(_, h)| **h) {
            match f.fault {
                FrameFault::Drop => copies = 0,
                FrameFault::Late { delay_ns } => at += delay_ns,
                FrameFault::Duplicate => copies = copies.min(1) * 2,
                // The unit-gain step too, so that a what-if replay with other gains keeps the
                // fault (it re-derives the step from it).
                FrameFault::NonFinite => (e.dq_mm, e.unit_step_mm) = ([f64::NAN; 2], [f64::NAN; 2]),
                FrameFault::Absurd { dq_mm } => {
                    (e.dq_mm, e.unit_step_mm) = ([dq_mm; 2], [dq_mm; 2])
                }
                FrameFault::FutureDated { ahead_ns } => e.t_capture_ns += ahead_ns,
                FrameFault::HugeSequence => e.frame_seq += u64::MAX / 2,
                FrameFault::CaptureRestart | FrameFault::Frozen | FrameFault::Corrupt => {}
            }
        }
        (0..copies).map(|_| (at, e)).collect()
    }

    /// The capture process's share of the current frame's hits.
    pub fn capture_effects(&self) -> CaptureEffects {
        let mut fx = CaptureEffects::default();
        for (f, _) in self.plan.iter().zip(&self.hit).filter(|(_, h)| **h) {
            match f.fault {
                FrameFault::Drop => fx.dropped = true,
                FrameFault::Late { delay_ns } => fx.delay_ns += delay_ns,
                FrameFault::Duplicate => fx.duplicated = true,
                FrameFault::FutureDated { ahead_ns } => fx.ahead_ns += ahead_ns,
                FrameFault::HugeSequence => fx.huge_sequence = true,
                FrameFault::CaptureRestart => fx.restart = true,
                FrameFault::Frozen => fx.frozen = true,
                FrameFault::Corrupt => fx.corrupt = true,
                FrameFault::NonFinite | FrameFault::Absurd { .. } => {}
            }
        }
        fx
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::estimate::MethodId;

    fn est(seq: u64) -> Estimate {
        Estimate {
            method: MethodId::Dlbvs,
            epoch: 1,
            frame_seq: seq,
            t_capture_ns: seq * 1_000,
            t_published_ns: seq * 1_000,
            t_received_ns: seq * 1_000,
            t_done_ns: seq * 1_000,
            unit_step_mm: [0.0; 2],
            dq_mm: [0.1, 0.2],
            sad: 0.3,
            features_found: false,
            valid: true,
        }
    }

    fn planned(fault: FrameFault, from: u32, to: u32, p: f64) -> PlannedFault {
        PlannedFault {
            fault,
            from_iteration: from,
            to_iteration: to,
            probability: p,
        }
    }

    #[test]
    fn scheduled_faults_hit_their_frames_and_transform_the_estimates() {
        let plan = [
            planned(FrameFault::Drop, 2, 3, 1.0),
            planned(FrameFault::Late { delay_ns: 50 }, 4, 4, 1.0),
            planned(FrameFault::Duplicate, 5, 5, 1.0),
            planned(FrameFault::NonFinite, 6, 6, 1.0),
            planned(FrameFault::CaptureRestart, 7, 7, 1.0),
        ];
        let mut f = FrameFaults::new(&plan, 1);
        let mut out = Vec::new();
        for k in 1..=8u32 {
            f.begin_frame(k);
            out.push(f.apply(10, est(u64::from(k))));
        }
        assert_eq!(out[0].len(), 1);
        assert!(out[1].is_empty() && out[2].is_empty(), "dropped");
        assert_eq!(out[3][0].0, 60, "late by 50");
        assert_eq!(out[4].len(), 2, "twice");
        assert!(out[5][0].1.dq_mm[0].is_nan());
        // The restart: a new epoch, numbers from 1 at frame 7.
        assert_eq!((out[6][0].1.epoch, out[6][0].1.frame_seq), (2, 1));
        assert_eq!((out[7][0].1.epoch, out[7][0].1.frame_seq), (2, 2));
        assert_eq!(f.injected(), [2, 1, 1, 1, 1]);
        assert_eq!(f.hits(), 0, "frame 8: no fault");
        f.begin_frame(5);
        assert_eq!(
            f.hits(),
            0b100,
            "frame 5: the duplicate (the plan's third fault)"
        );
    }

    #[test]
    fn capture_effects_sum_the_capture_faults_of_a_frame() {
        let plan = [
            planned(FrameFault::Late { delay_ns: 5 }, 1, 2, 1.0),
            planned(FrameFault::Frozen, 2, 2, 1.0),
            planned(FrameFault::NonFinite, 1, 2, 1.0),
        ];
        let mut f = FrameFaults::new(&plan, 3);
        f.begin_frame(1);
        let one = f.capture_effects();
        assert_eq!((one.delay_ns, one.frozen, one.dropped), (5, false, false));
        f.begin_frame(2);
        assert!(f.capture_effects().frozen);
        f.begin_frame(3);
        assert_eq!(f.capture_effects(), CaptureEffects::default());
        assert!(!FrameFault::NonFinite.in_capture() && FrameFault::Frozen.in_capture());
    }

    #[test]
    fn random_faults_are_seeded() {
        let plan = [planned(FrameFault::Drop, 1, u32::MAX, 0.3)];
        let run = |seed| {
            let mut f = FrameFaults::new(&plan, seed);
            (1..=1000u32)
                .map(|k| {
                    f.begin_frame(k);
                    f.apply(0, est(u64::from(k))).is_empty()
                })
                .collect::<Vec<bool>>()
        };
        assert_eq!(run(7), run(7));
        let dropped = run(7).iter().filter(|d| **d).count();
        assert!(
            (250..350).contains(&dropped),
            "{dropped} of 1000 at p = 0.3"
        );
    }
}
