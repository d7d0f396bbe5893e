//! The invariants a fault plan must keep, checked from a run's telemetry rows alone (not from the
//! controller's own counters), one checker for the lockstep simulator and for real processes:
//! every setpoint finite and within the tendon limits, no step beyond the step limit, no frame
//! applied twice or out of order, and the task completed once the faults are over; with real
//! processes also none applied after its deadline and no decision missing from the record; for
//! a plan whose drops are scheduled, as many misses as it drops frames.

use crate::core::telemetry::DecisionRow;

/// A step may exceed the step limit by float rounding only.
pub const STEP_TOLERANCE_MM: f64 = 1e-12;
/// Two applied frames are the same when their capture times are this close: the runtime's
/// capture time is derived from the decision time and the latency, two rounded figures.
pub const FRAME_ORDER_TOLERANCE_S: f64 = 1e-6;
/// A decision is late when it comes this much after its due time (rounding of the same figures).
pub const DEADLINE_TOLERANCE_MS: f64 = 1e-6;

/// One invariant's verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub name: &'static str,
    pub holds: bool,
    pub detail: String,
}

/// The estimate deadline the runtime's decisions are held to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deadline {
    pub estimate_deadline_ms: f64,
    /// One control period (ms): a decision is taken at the first cycle after an arrival.
    pub control_period_ms: f64,
}

/// What the checker needs to know of the controller, and which checks a run's record allows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub tendon_limit_mm: f64,
    pub max_step_mm: f64,
    pub completion_tolerance_mm: f64,
    pub target_q_mm: [f64; 2],
    /// Real processes: every applied decision within its deadline (the rows carry their
    /// capture -> decision latency and their cycle's wake-up latency).
    pub deadline: Option<Deadline>,
    /// Real processes: the rows carry the decisions' numbers, none may be missing.
    pub numbered: bool,
    /// A plan whose drops are scheduled: the misses it must cause.
    pub expected_misses: Option<u64>,
}

fn verdict(name: &'static str, holds: bool, detail: String) -> Verdict {
    Verdict {
        name,
        holds,
        detail,
    }
}

/// The row's name in a verdict: its iteration (lockstep) or its number (runtime).
fn label(r: &DecisionRow) -> String {
    if r.iteration > 0 {
        format!("iteration {}", r.iteration)
    } else {
        format!("seq {}", r.seq)
    }
}

/// When the applied frame was captured (s, on the rows' clock).
fn capture_time_s(r: &DecisionRow) -> f64 {
    if r.capture_to_decision_ms.is_finite() {
        r.t_s - r.capture_to_decision_ms * 1e-3
    } else {
        r.t_s
    }
}

/// The invariants of one run: its rows and the pose it ended in.
pub fn check(rows: &[DecisionRow], final_q_mm: [f64; 2], limits: Limits) -> Vec<Verdict> {
    let mut out = vec![
        setpoints_within_limits(rows, limits),
        steps_within_limit(rows, limits),
    ];
    out.push(frames_in_order(rows));
    if let Some(d) = limits.deadline {
        out.push(within_deadline(rows, d));
    }
    if limits.numbered {
        out.push(none_missing(rows));
    }
    if let Some(drops) = limits.expected_misses {
        let misses = rows.iter().filter(|r| r.is_miss()).count() as u64;
        out.push(verdict(
            "misses equal the frames the plan drops",
            misses == drops,
            format!("{misses} misses, {drops} dropped"),
        ));
    }
    out.push(completion(
        final_q_mm,
        limits.target_q_mm,
        limits.completion_tolerance_mm,
    ));
    out
}

fn setpoints_within_limits(rows: &[DecisionRow], limits: Limits) -> Verdict {
    let bad = rows.iter().find(|r| {
        r.setpoint_mm()
            .iter()
            .any(|q| !q.is_finite() || q.abs() > limits.tendon_limit_mm)
    });
    verdict(
        "setpoints finite and within the tendon limits",
        bad.is_none() && !rows.is_empty(),
        bad.map_or(format!("{} decisions", rows.len()), |r| {
            format!("{}: {:?}", label(r), r.setpoint_mm())
        }),
    )
}

fn steps_within_limit(rows: &[DecisionRow], limits: Limits) -> Verdict {
    let big = rows.iter().filter(|r| r.applied.is_some()).find(|r| {
        r.dq_mm
            .iter()
            .any(|d| !d.is_finite() || d.abs() > limits.max_step_mm + STEP_TOLERANCE_MM)
    });
    verdict(
        "no step beyond the step limit",
        big.is_none(),
        big.map_or(String::new(), |r| format!("{}: {:?}", label(r), r.dq_mm)),
    )
}

/// A frame is known by its capture time (CLOCK_MONOTONIC in the runtime, so across capture
/// runs too): applied frames must come in strictly later ones.
fn frames_in_order(rows: &[DecisionRow]) -> Verdict {
    let applied: Vec<&DecisionRow> = rows.iter().filter(|r| r.applied.is_some()).collect();
    let twice = applied
        .windows(2)
        .position(|w| capture_time_s(w[1]) <= capture_time_s(w[0]) + FRAME_ORDER_TOLERANCE_S);
    verdict(
        "no frame applied twice or out of order",
        twice.is_none(),
        twice.map_or(format!("{} applied", applied.len()), |k| {
            label(applied[k + 1])
        }),
    )
}

/// Received by the deadline, decided at the latest by the first cycle after it (which may
/// itself wake late: its latency is in the row).
fn within_deadline(rows: &[DecisionRow], d: Deadline) -> Verdict {
    let late = rows.iter().filter(|r| r.applied.is_some()).find(|r| {
        let due_ms = d.estimate_deadline_ms
            + d.control_period_ms
            + r.wake_latency_us * 1e-3
            + DEADLINE_TOLERANCE_MS;
        r.capture_to_decision_ms.is_nan() || r.capture_to_decision_ms > due_ms
    });
    verdict(
        "none applied after its deadline",
        late.is_none(),
        late.map_or(String::new(), |r| {
            format!("{}: {} ms", label(r), r.capture_to_decision_ms)
        }),
    )
}

/// A restarted control numbers from 1 again; within each, no number is missing.
fn none_missing(rows: &[DecisionRow]) -> Verdict {
    let gap = rows
        .windows(2)
        .find(|w| w[1].seq != w[0].seq + 1 && w[1].seq != 1);
    let first_ok = rows.first().is_none_or(|r| r.seq == 1);
    verdict(
        "no decision missing from the telemetry",
        gap.is_none() && first_ok,
        gap.map_or(String::new(), |w| format!("{} -> {}", w[0].seq, w[1].seq)),
    )
}

/// "Servoing completes after the faults": the final pose within `tolerance_mm` of the target.
pub fn completion(final_q_mm: [f64; 2], target_q_mm: [f64; 2], tolerance_mm: f64) -> Verdict {
    let err = (final_q_mm[0] - target_q_mm[0])
        .abs()
        .max((final_q_mm[1] - target_q_mm[1]).abs());
    verdict(
        "servoing completes after the faults",
        err < tolerance_mm,
        format!("final |q - q*|inf {err:.4} mm"),
    )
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::hybrid::{MethodId, Reason};

    /// A runtime row: decision `seq` at `t_s`, capture -> decision `c2d_ms` (NaN: a hold), the
    /// step `dq` from the setpoint `q`.
    fn row(seq: u64, t_s: f64, c2d_ms: f64, dq: f64, q: f64) -> DecisionRow {
        let applied = c2d_ms.is_finite();
        DecisionRow {
            seq,
            frame_seq: seq,
            capture_to_decision_ms: c2d_ms,
            t_s,
            q_mm: [q - dq, q - dq],
            dq_mm: [dq, dq],
            applied: applied.then_some(MethodId::Ibvs),
            reason: if applied {
                Reason::Preferred
            } else {
                Reason::Hold
            },
            q_plant_mm: [q, q],
            wake_latency_us: 2.0,
            ..DecisionRow::default()
        }
    }

    const LIMITS: Limits = Limits {
        tendon_limit_mm: 12.0,
        max_step_mm: 1.0,
        completion_tolerance_mm: 0.05,
        target_q_mm: [0.0, 0.0],
        deadline: Some(Deadline {
            estimate_deadline_ms: 30.0,
            control_period_ms: 1.0,
        }),
        numbered: true,
        expected_misses: None,
    };

    fn broken(rows: &[DecisionRow], limits: Limits) -> Vec<&'static str> {
        let last = rows.last().map_or([f64::NAN; 2], |r| r.q_plant_mm);
        check(rows, last, limits)
            .into_iter()
            .filter(|v| !v.holds)
            .map(|v| v.name)
            .collect()
    }

    #[test]
    fn a_clean_run_keeps_every_invariant_and_each_breach_is_named() {
        let good = [
            row(1, 0.010, 5.0, 0.5, 0.5),
            row(2, 0.011, f64::NAN, 0.0, 0.5),
            row(3, 0.043, 5.0, -0.5, 0.0),
        ];
        assert!(broken(&good, LIMITS).is_empty());
        let mut twice = good.clone();
        twice[2] = row(3, 0.011, 6.0, -0.5, 0.0); // captured at 5 ms again
        assert_eq!(
            broken(&twice, LIMITS),
            ["no frame applied twice or out of order"]
        );
        let mut late = good.clone();
        late[2].capture_to_decision_ms = 31.5; // 30 + 1 + 0.002 ms at most
        assert!(broken(&late, LIMITS).contains(&"none applied after its deadline"));
        let mut gap = good.clone();
        gap[2].seq = 5;
        assert_eq!(
            broken(&gap, LIMITS),
            ["no decision missing from the telemetry"]
        );
        // A restarted control starts at 1 again: not a gap.
        let mut restart = good.clone();
        restart[2].seq = 1;
        assert!(broken(&restart, LIMITS).is_empty());
        let mut wild = good.clone();
        wild[1].q_mm = [f64::NAN, 0.0];
        wild[0].dq_mm = [2.0, 0.0];
        assert_eq!(
            broken(&wild, LIMITS),
            [
                "setpoints finite and within the tendon limits",
                "no step beyond the step limit"
            ]
        );
        let mut far = good.clone();
        far[2].q_plant_mm = [0.2, 0.0];
        assert_eq!(
            broken(&far, LIMITS),
            ["servoing completes after the faults"]
        );
        assert!(broken(&[], LIMITS).contains(&"setpoints finite and within the tendon limits"));
    }

    #[test]
    fn a_lockstep_run_is_held_to_its_scheduled_misses_and_not_to_numbers_or_deadlines() {
        let lockstep = Limits {
            deadline: None,
            numbered: false,
            expected_misses: Some(1),
            ..LIMITS
        };
        // Iterations, capture times as t_s (no latency column), no decision numbers.
        let mut rows = [
            row(0, 0.0, f64::NAN, 0.0, 0.5),
            row(0, 0.033, f64::NAN, 0.0, 0.0),
        ];
        for (k, r) in rows.iter_mut().enumerate() {
            r.iteration = k as u32 + 1;
        }
        rows[0].applied = Some(MethodId::Dlbvs);
        rows[0].reason = Reason::Preferred;
        assert!(
            broken(&rows, lockstep).is_empty(),
            "{:?}",
            broken(&rows, lockstep)
        );
        let two = Limits {
            expected_misses: Some(2),
            ..lockstep
        };
        assert_eq!(
            broken(&rows, two),
            ["misses equal the frames the plan drops"]
        );
        let verdicts = check(&rows, [0.0; 2], lockstep);
        assert!(!verdicts
            .iter()
            .any(|v| v.name == "none applied after its deadline"));
    }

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
