//! The runtime's control task in the deterministic lockstep simulator: a scenario whose DLBVS
//! estimates arrive after the deadline (`rt-config/scenarios/fault-dlbvs-late.toml`) gives
//! exactly the fallbacks, misses and safe stops its frames imply, the same way every run.

use crate::common;

use hvs::config::{Method, Scenario};
use hvs::core::hybrid::{MethodId, Reason};
use hvs::io::report::telemetry_csv;
use hvs::sim::runs::{self as sim, RunResult};

fn late_scenario() -> Scenario {
    Scenario::load(&common::repo().join("rt-config/scenarios/fault-dlbvs-late.toml")).unwrap()
}

fn run(scenario: &Scenario) -> RunResult {
    let spec = sim::run_specs(scenario)[0];
    sim::run_one(scenario, Method::Hvs, &spec).unwrap()
}

#[test]
fn dlbvs_beyond_the_deadline_falls_back_to_ibvs_or_misses_as_the_frames_imply() {
    let scenario = late_scenario();
    let n = scenario.spec.iterations as usize;
    let r = run(&scenario);
    // One decision per frame, in frame order: nothing is decided twice or skipped.
    assert_eq!(r.rows.len(), n);
    for (k, row) in r.rows.iter().enumerate() {
        assert_eq!(row.frame_seq, k as u64 + 1);
    }
    // No DLBVS estimate is ever applied: every one of them (HVS computes both estimators when
    // a latency is modelled) arrives 45 ms after capture, beyond the 30 ms deadline.
    assert!(r
        .rows
        .iter()
        .all(|row| row.applied != Some(MethodId::Dlbvs)));
    assert_eq!(r.late_estimates, n as u64);
    let (mut fallbacks, mut misses) = (0, 0);
    for row in &r.rows {
        match (row.preferred, row.features_found) {
            // Algorithm 1 wants DLBVS, IBVS has the features: IBVS at the deadline.
            (MethodId::Dlbvs, true) => {
                assert_eq!(
                    (row.reason, row.applied, &*row.detail),
                    (Reason::Fallback, Some(MethodId::Ibvs), "missing"),
                    "frame {}",
                    row.iteration
                );
                fallbacks += 1;
            }
            // Neither method has anything: a miss.
            (MethodId::Dlbvs, false) => {
                assert!(matches!(row.reason, Reason::Hold | Reason::Stop));
                assert_eq!(row.applied, None);
                misses += 1;
            }
            (MethodId::Ibvs, _) => assert_eq!(row.reason, Reason::Preferred),
        }
    }
    // The flicker overexposes every other frame of 20..=49 (15 frames; the features stay in
    // view): 15 fallbacks. The block is covered for 12 frames (80..=91): 12 misses, the 10th
    // in a row and the ones after it a safe stop.
    assert_eq!(fallbacks, 15);
    assert_eq!(misses, 12);
    let occluded: Vec<_> = r.rows.iter().filter(|row| row.occluded).collect();
    assert_eq!(occluded.len(), 12);
    let reasons: Vec<Reason> = occluded.iter().map(|row| row.reason).collect();
    assert_eq!(&reasons[..9], &[Reason::Hold; 9]);
    assert_eq!(&reasons[9..], &[Reason::Stop; 3]);
    // Fresh frames end the safe stop, and IBVS completes the task.
    assert_eq!(r.rows[91].reason, Reason::Preferred);
    assert!(r.metrics.task_completed, "{:?}", r.metrics);
    // Deterministic: the same scenario gives the same telemetry, byte for byte.
    assert_eq!(telemetry_csv(&r.rows), telemetry_csv(&run(&scenario).rows));
}

#[test]
fn without_the_latency_the_same_frames_apply_dlbvs() {
    // The control experiment: DLBVS in time, the frames that fell back now apply DLBVS.
    let mut scenario = late_scenario();
    scenario.spec.latency_ms.dlbvs = 0.0;
    let r = run(&scenario);
    assert_eq!(r.late_estimates, 0);
    let dlbvs = r
        .rows
        .iter()
        .filter(|row| row.applied == Some(MethodId::Dlbvs))
        .count();
    assert!(dlbvs >= 15, "{dlbvs} DLBVS steps");
    assert!(r.rows.iter().all(|row| row.reason != Reason::Fallback));
    assert!(r.rows.iter().all(|row| row.reason != Reason::Stop));
}

#[test]
fn a_latency_within_the_deadline_delays_the_decision_but_applies_dlbvs() {
    let mut scenario = late_scenario();
    scenario.spec.latency_ms.dlbvs = 20.0;
    let r = run(&scenario);
    assert_eq!(r.late_estimates, 0);
    assert!(r
        .rows
        .iter()
        .any(|row| row.applied == Some(MethodId::Dlbvs) && row.reason == Reason::Preferred));
    assert!(r.rows.iter().all(|row| row.reason != Reason::Fallback));
}
