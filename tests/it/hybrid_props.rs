//! Property tests of the freshness arbiter: for random streams of estimates (late, duplicated,
//! reordered, NaN, out of bounds, missing), no applied estimate is stale, repeated, non-finite or
//! outside the limits, a usable estimate is never passed over, and misses are counted exactly;
//! with the bumpless switch, an applied step is its estimate's scaled by a factor in (0, 1], and
//! the first IBVS step after a DLBVS step is no larger than it (or than the floor); with the
//! noise band, each tendon's step is further scaled by a factor in (0, 1]; with the handover, a
//! re-referenced DLBVS step is still fresh, unique, finite and within the limits.

use hvs::core::handover::HandoverParams;
use hvs::core::hybrid::{Arbiter, ArbiterConfig, Estimate, MethodId, Policy, Reason};
use hvs::core::kinematics::TendonMm;
use hvs::core::noise_band::NoiseBandParams;
use proptest::prelude::*;

const CFG: ArbiterConfig = ArbiterConfig {
    policy: Policy::Hybrid,
    sad_threshold: 0.06,
    max_age_ns: 50_000_000,
    max_step_mm: 1.0,
    tendon_limit_mm: 15.0,
    max_consecutive_misses: 4,
    bumpless_floor_mm: None,
    stop_latch_ns: 0,
    noise_band: None,
    handover: None,
};
const PERIOD_NS: u64 = 33_000_000;
const HANDOVER: HandoverParams = HandoverParams {
    max_gap_ms: 50.0,
    max_offset_mm: 0.5,
    offset_sigmas: 0.0,
};
const BAND: NoiseBandParams = NoiseBandParams {
    noise_weight: 0.2,
    band_sigmas: 5.0,
    min_scale: 0.02,
    clip_sigmas: 4.0,
    warmup: 3,
    learn_max_step_mm: 0.5,
    error_weight: 0.0,
};

fn dq_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => -1.2f64..1.2,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => -40.0f64..40.0,
    ]
}

/// A candidate relative to the deadline's newest frame `k`: its frame lags 0..4 frames behind
/// (lag 0 = the newest; older ones are late, duplicated or reordered arrivals), or is missing.
fn candidate() -> impl Strategy<Value = Option<(u64, [f64; 2], f64, bool, bool)>> {
    prop::option::weighted(
        0.8,
        (
            0u64..4,
            [dq_value(), dq_value()],
            0.0f64..0.2,
            any::<bool>(),
            prop::bool::weighted(0.9),
        ),
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn applied_estimates_are_fresh_unique_finite_and_within_limits(
        stream in prop::collection::vec((candidate(), candidate(), 0u64..40_000_000), 1..120),
        q0 in (-14.0f64..14.0, -14.0f64..14.0),
        policy in prop_oneof![
            2 => Just(Policy::Hybrid),
            1 => Just(Policy::Only(MethodId::Ibvs)),
            1 => Just(Policy::Only(MethodId::Dlbvs)),
        ],
        bumpless_floor_mm in prop::option::of(0.001f64..0.5),
        noise_band in prop::option::of(Just(BAND)),
        handover in prop::option::of(Just(HANDOVER)),
    ) {
        let mut arbiter = Arbiter::new(ArbiterConfig { policy, bumpless_floor_mm, noise_band, handover, ..CFG });
        // A re-referenced DLBVS estimate is checked as re-referenced: its step is not the given
        // one, and the given one's usability says nothing about it.
        let rereferenced = |m| handover.is_some() && policy == Policy::Hybrid && m == MethodId::Dlbvs;
        let mut last_step: Option<(MethodId, f64, Reason)> = None;
        let mut q = TendonMm::new(q0.0, q0.1);
        let mut last_applied: Option<u64> = None;
        let mut misses = 0u64;
        let mut run = 0u32;
        for (k, (ibvs, dlbvs, jitter_ns)) in stream.iter().enumerate() {
            let newest = k as u64 + 10;
            let now = newest * PERIOD_NS + jitter_ns;
            let make = |method, c: &Option<(u64, [f64; 2], f64, bool, bool)>| {
                c.map(|(lag, dq, sad, found, valid)| {
                    let seq = newest - lag;
                    Estimate {
                        method,
                        epoch: 1,
                        frame_seq: seq,
                        t_capture_ns: seq * PERIOD_NS,
                        t_published_ns: seq * PERIOD_NS,
                        t_received_ns: seq * PERIOD_NS,
                        t_done_ns: seq * PERIOD_NS + 5_000_000,
                        unit_step_mm: [dq[0] / 0.35, dq[1] / 0.35],
                        dq_mm: dq,
                        sad,
                        features_found: found,
                        valid,
                    }
                })
            };
            let (i, d) = (make(MethodId::Ibvs, ibvs), make(MethodId::Dlbvs, dlbvs));
            // Under a single-method policy only that method's estimates count as usable.
            let allowed = |m| policy == Policy::Hybrid || policy == Policy::Only(m);
            let usable = (allowed(MethodId::Ibvs) && arbiter.check(i.as_ref(), now, &q).is_ok())
                || (allowed(MethodId::Dlbvs)
                    && !rereferenced(MethodId::Dlbvs)
                    && arbiter.check(d.as_ref(), now, &q).is_ok());
            let decision = arbiter.decide(now, &q, i.as_ref(), d.as_ref());
            match decision.applied {
                Some(e) => {
                    prop_assert!(last_applied.is_none_or(|s| e.frame_seq > s), "repeated or older frame");
                    prop_assert!(e.t_capture_ns <= now && now - e.t_capture_ns <= CFG.max_age_ns, "stale");
                    prop_assert!(e.valid);
                    prop_assert!(allowed(e.method), "a method outside the policy was applied");
                    prop_assert!(e.dq_mm.iter().all(|v| v.is_finite() && v.abs() <= CFG.max_step_mm));
                    prop_assert!(decision.q_mm.iter().all(|v| v.is_finite() && v.abs() <= CFG.tendon_limit_mm));
                    prop_assert_eq!(decision.q_mm, q + TendonMm::from(e.dq_mm));
                    // The applied step is the estimate's, scaled only by the bumpless switch and
                    // the noise band.
                    let given = match e.method { MethodId::Ibvs => i, MethodId::Dlbvs => d }.unwrap();
                    prop_assert_eq!(given.frame_seq, e.frame_seq);
                    let s = decision.step_scale;
                    prop_assert!(s > 0.0 && s <= 1.0, "scale {s}");
                    if bumpless_floor_mm.is_none() || policy != Policy::Hybrid || e.method == MethodId::Dlbvs {
                        prop_assert_eq!(s, 1.0);
                    }
                    let n = decision.noise_scale;
                    prop_assert!(n.iter().all(|&f| f > 0.0 && f <= 1.0), "noise scale {n:?}");
                    if noise_band.is_none() {
                        prop_assert_eq!(n, [1.0; 2]);
                    }
                    if !rereferenced(e.method) {
                        for ((applied, asked), nk) in e.dq_mm.iter().zip(given.dq_mm).zip(n) {
                            prop_assert_eq!(*applied, asked * s * nk);
                        }
                    }
                    let inf = e.dq_mm[0].abs().max(e.dq_mm[1].abs());
                    let capped = (given.dq_mm[0] * s).abs().max((given.dq_mm[1] * s).abs());
                    if let (Some(floor), Policy::Hybrid, MethodId::Ibvs, Some((MethodId::Dlbvs, prev, Reason::Preferred))) =
                        (bumpless_floor_mm, policy, e.method, last_step)
                    {
                        prop_assert!(inf <= prev.max(floor) * (1.0 + 1e-12), "jump {prev} -> {inf}");
                    }
                    if let (Some(floor), true) = (bumpless_floor_mm, s < 1.0) {
                        prop_assert!(capped >= floor * (1.0 - 1e-12), "capped below the floor: {capped}");
                    }
                    last_step = Some((e.method, inf, decision.reason));
                    prop_assert!(matches!(decision.reason, Reason::Preferred | Reason::Fallback));
                    prop_assert_eq!(decision.reason == Reason::Preferred, e.method == decision.preferred);
                    last_applied = Some(e.frame_seq);
                    run = 0;
                }
                None => {
                    last_step = None;
                    prop_assert!(!usable, "a usable estimate was passed over");
                    prop_assert_eq!(decision.q_mm, q, "a hold must keep the setpoint");
                    misses += 1;
                    run += 1;
                    let expect = if run >= CFG.max_consecutive_misses { Reason::Stop } else { Reason::Hold };
                    prop_assert_eq!(decision.reason, expect);
                }
            }
            prop_assert_eq!(arbiter.total_misses(), misses);
            prop_assert_eq!(arbiter.consecutive_misses(), run);
            q = decision.q_mm;
        }
    }
}
