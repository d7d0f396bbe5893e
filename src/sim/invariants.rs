//! The invariants a fault plan must keep, checked from a run's telemetry rows alone (not from the
//! controller's own counters): every setpoint finite and within the tendon limits, no step beyond
//! the step limit, no frame applied twice, as many misses as a scheduled plan drops frames, and
//! the task completed once the faults are over.

use crate::config::{FrameFaultKind, Scenario};
use crate::core::hybrid::Reason;
use crate::sim::lockstep::TelemetryRow;

/// One invariant's verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub name: &'static str,
    pub holds: bool,
    pub detail: String,
}

/// What the checker needs to know of the controller's limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub tendon_limit_mm: f64,
    pub max_step_mm: f64,
    pub completion_tolerance_mm: f64,
}

/// Frames a plan drops for certain: its `drop` faults with probability 1, when nothing else in
/// it can make a frame miss (None otherwise: the count is not known in advance). The last frame
/// does not count: its miss would fall due one frame period after the run has ended.
pub fn scheduled_drops(scenario: &Scenario) -> Option<u64> {
    let faults = &scenario.spec.frame_faults;
    let all_scheduled_drops = !faults.is_empty()
        && faults
            .iter()
            .all(|f| f.kind == FrameFaultKind::Drop && f.probability >= 1.0);
    if !all_scheduled_drops {
        return None;
    }
    let n = scenario.spec.iterations;
    let mut hit = vec![false; n as usize + 1];
    for f in faults {
        for k in f.from_iteration.max(1)..=f.to_iteration.min(n.saturating_sub(1)) {
            hit[k as usize] = true;
        }
    }
    Some(hit.iter().filter(|h| **h).count() as u64)
}

/// When a run settled: the time of the first of the rows from which the pose stays within
/// `tolerance_mm` of the target to the end (None when the last row is outside it). `rows` are
/// (time, pose) in time order.
pub fn settled_at_s<I>(rows: I, target_q_mm: [f64; 2], tolerance_mm: f64) -> Option<f64>
where
    I: DoubleEndedIterator<Item = (f64, [f64; 2])>,
{
    let mut settled = None;
    for (t_s, q) in rows.rev() {
        let err = (q[0] - target_q_mm[0])
            .abs()
            .max((q[1] - target_q_mm[1]).abs());
        if err.is_nan() || err >= tolerance_mm {
            break;
        }
        settled = Some(t_s);
    }
    settled
}

/// The invariants of one run of `scenario`.
pub fn check(
    scenario: &Scenario,
    rows: &[TelemetryRow],
    final_q_mm: [f64; 2],
    limits: Limits,
) -> Vec<Verdict> {
    let verdict = |name, holds, detail: String| Verdict {
        name,
        holds,
        detail,
    };
    let mut out = Vec::new();
    let bad_setpoint = rows.iter().find(|r| {
        (0..2).any(|k| {
            let q = r.q_mm[k] + r.dq_mm[k];
            !q.is_finite() || q.abs() > limits.tendon_limit_mm
        })
    });
    out.push(verdict(
        "setpoints finite and within the tendon limits",
        bad_setpoint.is_none(),
        bad_setpoint.map_or(String::new(), |r| format!("iteration {}", r.iteration)),
    ));
    let big_step = rows.iter().filter(|r| r.applied.is_some()).find(|r| {
        r.dq_mm
            .iter()
            .any(|d| d.is_nan() || d.abs() > limits.max_step_mm + 1e-12)
    });
    out.push(verdict(
        "no step beyond the step limit",
        big_step.is_none(),
        big_step.map_or(String::new(), |r| {
            format!("{:?} at iteration {}", r.dq_mm, r.iteration)
        }),
    ));
    // A frame is known by its capture time: applied frames must come in strictly later ones.
    let applied: Vec<f64> = rows
        .iter()
        .filter(|r| r.applied.is_some())
        .map(|r| r.t_s)
        .collect();
    let twice = applied.windows(2).position(|w| w[1] <= w[0]);
    out.push(verdict(
        "no frame applied twice or out of order",
        twice.is_none(),
        twice.map_or(String::new(), |k| {
            format!("capture time {} s", applied[k + 1])
        }),
    ));
    let misses = rows
        .iter()
        .filter(|r| matches!(r.reason, Reason::Hold | Reason::Stop))
        .count() as u64;
    if let Some(drops) = scheduled_drops(scenario) {
        out.push(verdict(
            "misses equal the frames the plan drops",
            misses == drops,
            format!("{misses} misses, {drops} dropped"),
        ));
    }
    out.push(completion(
        final_q_mm,
        scenario.spec.target_q_mm,
        limits.completion_tolerance_mm,
    ));
    out
}

/// "Servoing completes after the faults": the final pose within `tolerance_mm` of the target.
pub fn completion(final_q_mm: [f64; 2], target_q_mm: [f64; 2], tolerance_mm: f64) -> Verdict {
    let err = (final_q_mm[0] - target_q_mm[0])
        .abs()
        .max((final_q_mm[1] - target_q_mm[1]).abs());
    Verdict {
        name: "servoing completes after the faults",
        holds: err < tolerance_mm,
        detail: format!("final |q - q*|inf {err:.4} mm"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_settles_when_it_enters_the_tolerance_for_good() {
        let q = |e: f64| [e, -e];
        let rows = [
            (0.0, q(5.0)),
            (1.0, q(0.01)),
            (2.0, q(0.2)),
            (3.0, q(0.02)),
            (4.0, q(0.0)),
        ];
        assert_eq!(settled_at_s(rows.into_iter(), [0.0; 2], 0.05), Some(3.0));
        let unsettled = [(0.0, q(0.0)), (1.0, q(0.1))];
        assert_eq!(settled_at_s(unsettled.into_iter(), [0.0; 2], 0.05), None);
    }
}
