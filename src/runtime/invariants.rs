//! The invariants of a fault plan run with real processes, checked from the `telemetry.csv`
//! that `hvs run` wrote (not from the controller's own counters): every setpoint finite and
//! within the tendon limits, no step beyond the step limit, no frame applied twice or out of
//! order, none applied after its deadline, no decision missing from the record, and the task
//! completed once the faults are over.

use std::path::Path;

use crate::sim::invariants::Verdict;

/// One row of `telemetry.csv`, the columns the checker reads.
#[derive(Debug, Clone, PartialEq)]
pub struct CsvRow {
    pub seq: u64,
    /// The frame of the applied estimate (0 when none was applied).
    pub frame_seq: u64,
    /// Capture -> decision (ms) of an applied estimate; NaN when none was applied.
    pub capture_to_decision_ms: f64,
    pub t_s: f64,
    pub setpoint_mm: [f64; 2],
    pub dq_mm: [f64; 2],
    pub applied: bool,
    pub reason: String,
    pub plant_q_mm: [f64; 2],
    /// How late the decision's control cycle woke (us).
    pub wake_latency_us: f64,
}

/// What the checker needs to know of the controller's limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtLimits {
    pub tendon_limit_mm: f64,
    pub max_step_mm: f64,
    pub completion_tolerance_mm: f64,
    pub estimate_deadline_ms: f64,
    /// One control period (ms): a decision is taken at the first cycle after an arrival.
    pub control_period_ms: f64,
    pub target_q_mm: [f64; 2],
}

/// Reads `telemetry.csv` by its header's names.
pub fn read_telemetry(path: &Path) -> Result<Vec<CsvRow>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| format!("{}: no column `{name}`", path.display()))
    };
    let cols = [
        "seq",
        "t_s",
        "capture_to_decision_ms",
        "q1_mm",
        "q2_mm",
        "dq1_mm",
        "dq2_mm",
        "applied",
        "reason",
        "q1_plant_mm",
        "q2_plant_mm",
        "wake_latency_us",
        "frame_seq",
    ]
    .map(col);
    let mut k = [0usize; 13];
    for (i, c) in cols.into_iter().enumerate() {
        k[i] = c?;
    }
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let bad = || format!("{}: line {}: {line:?}", path.display(), n + 2);
        let num = |i: usize| -> Result<f64, String> {
            f.get(k[i]).and_then(|v| v.parse().ok()).ok_or_else(bad)
        };
        let int = |i: usize| -> Result<u64, String> {
            f.get(k[i]).and_then(|v| v.parse().ok()).ok_or_else(bad)
        };
        rows.push(CsvRow {
            seq: int(0)?,
            t_s: num(1)?,
            capture_to_decision_ms: num(2)?,
            setpoint_mm: [num(3)?, num(4)?],
            dq_mm: [num(5)?, num(6)?],
            applied: f.get(k[7]).ok_or_else(bad)? != &"none",
            reason: f.get(k[8]).ok_or_else(bad)?.to_string(),
            plant_q_mm: [num(9)?, num(10)?],
            wake_latency_us: num(11)?,
            frame_seq: int(12)?,
        });
    }
    Ok(rows)
}

/// The invariants of one real-process run.
pub fn check(rows: &[CsvRow], limits: RtLimits) -> Vec<Verdict> {
    let verdict = |name, holds, detail: String| Verdict {
        name,
        holds,
        detail,
    };
    let mut out = Vec::new();
    let bad = rows.iter().find(|r| {
        r.setpoint_mm
            .iter()
            .any(|q| !q.is_finite() || q.abs() > limits.tendon_limit_mm)
    });
    out.push(verdict(
        "setpoints finite and within the tendon limits",
        bad.is_none() && !rows.is_empty(),
        bad.map_or(format!("{} decisions", rows.len()), |r| {
            format!("seq {}: {:?}", r.seq, r.setpoint_mm)
        }),
    ));
    let applied: Vec<&CsvRow> = rows.iter().filter(|r| r.applied).collect();
    let big = applied.iter().find(|r| {
        r.dq_mm
            .iter()
            .any(|d| !d.is_finite() || d.abs() > limits.max_step_mm + 1e-12)
    });
    out.push(verdict(
        "no step beyond the step limit",
        big.is_none(),
        big.map_or(String::new(), |r| format!("seq {}: {:?}", r.seq, r.dq_mm)),
    ));
    // A frame is known by its capture time (CLOCK_MONOTONIC, so across capture runs too).
    let capture_s: Vec<f64> = applied
        .iter()
        .map(|r| r.t_s - r.capture_to_decision_ms * 1e-3)
        .collect();
    let twice = capture_s.windows(2).position(|w| w[1] <= w[0] + 1e-6);
    out.push(verdict(
        "no frame applied twice or out of order",
        twice.is_none(),
        twice.map_or(format!("{} applied", applied.len()), |k| {
            format!("seq {}", applied[k + 1].seq)
        }),
    ));
    // Received by the deadline, decided at the latest by the first cycle after it (which may
    // itself wake late: its latency is in the row).
    let late = applied.iter().find(|r| {
        let due_ms = limits.estimate_deadline_ms
            + limits.control_period_ms
            + r.wake_latency_us * 1e-3
            + 1e-6;
        r.capture_to_decision_ms.is_nan() || r.capture_to_decision_ms > due_ms
    });
    out.push(verdict(
        "none applied after its deadline",
        late.is_none(),
        late.map_or(String::new(), |r| {
            format!("seq {}: {} ms", r.seq, r.capture_to_decision_ms)
        }),
    ));
    // A restarted control numbers from 1 again; within each, no number is missing.
    let gap = rows
        .windows(2)
        .find(|w| w[1].seq != w[0].seq + 1 && w[1].seq != 1);
    let first_ok = rows.first().is_none_or(|r| r.seq == 1);
    out.push(verdict(
        "no decision missing from the telemetry",
        gap.is_none() && first_ok,
        gap.map_or(String::new(), |w| format!("{} -> {}", w[0].seq, w[1].seq)),
    ));
    let last = rows.last().map_or([f64::NAN; 2], |r| r.plant_q_mm);
    out.push(crate::sim::invariants::completion(
        last,
        limits.target_q_mm,
        limits.completion_tolerance_mm,
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seq: u64, t_s: f64, c2d_ms: f64, dq: f64, q: f64) -> CsvRow {
        CsvRow {
            seq,
            frame_seq: seq,
            capture_to_decision_ms: c2d_ms,
            t_s,
            setpoint_mm: [q, q],
            dq_mm: [dq, dq],
            applied: c2d_ms.is_finite(),
            reason: if c2d_ms.is_finite() {
                "preferred"
            } else {
                "hold"
            }
            .into(),
            plant_q_mm: [q, q],
            wake_latency_us: 2.0,
        }
    }

    const LIMITS: RtLimits = RtLimits {
        tendon_limit_mm: 12.0,
        max_step_mm: 1.0,
        completion_tolerance_mm: 0.05,
        estimate_deadline_ms: 30.0,
        control_period_ms: 1.0,
        target_q_mm: [0.0, 0.0],
    };

    fn broken(rows: &[CsvRow]) -> Vec<&'static str> {
        check(rows, LIMITS)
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
        assert!(broken(&good).is_empty());
        let mut twice = good.clone();
        twice[2] = row(3, 0.011, 6.0, -0.5, 0.0); // captured at 5 ms again
        assert_eq!(broken(&twice), ["no frame applied twice or out of order"]);
        let mut late = good.clone();
        late[2].capture_to_decision_ms = 31.5; // 30 + 1 + 0.002 ms at most
        assert!(broken(&late).contains(&"none applied after its deadline"));
        let mut gap = good.clone();
        gap[2].seq = 5;
        assert_eq!(broken(&gap), ["no decision missing from the telemetry"]);
        // A restarted control starts at 1 again: not a gap.
        let mut restart = good.clone();
        restart[2].seq = 1;
        assert!(broken(&restart).is_empty());
        let mut wild = good.clone();
        wild[1].setpoint_mm = [f64::NAN, 0.0];
        wild[0].dq_mm = [2.0, 0.0];
        assert_eq!(
            broken(&wild),
            [
                "setpoints finite and within the tendon limits",
                "no step beyond the step limit"
            ]
        );
        let mut far = good.clone();
        far[2].plant_q_mm = [0.2, 0.0];
        assert_eq!(broken(&far), ["servoing completes after the faults"]);
    }
}
