//! The record of a control task's run: everything non-deterministic it was given (each
//! estimate with the cycle time it was offered at, each actuator measurement, each cycle's
//! clock reading) and everything it produced (each cycle's command, each decision), as text
//! lines with every float as its 64 bits in hex, so a replay of the inputs through the same
//! [`ControlTask`] must reproduce the outputs byte for byte. A what-if replay re-runs the
//! inputs through changed limits and gains ([`StepLaw`] re-derives each estimate's step from
//! its unit-gain step); it is open-loop: the recorded estimates are what the camera saw of the
//! recorded commands, not of the changed ones.

use std::fmt::Write as _;

use crate::core::control::{ActuatorGuard, ControlTask, ControlTiming, CycleOutput, Measured};
use crate::core::estimators::StepLaw;
use crate::core::hybrid::{ArbiterConfig, Estimate, MethodId};
use crate::core::kinematics::TendonMm;

/// What the task is built from (`record.json`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TaskSetup {
    pub arbiter: ArbiterConfig,
    pub timing: ControlTiming,
    pub guard: ActuatorGuard,
    pub start_q_mm: [f64; 2],
}

impl TaskSetup {
    pub fn task(&self) -> ControlTask {
        ControlTask::new(self.arbiter, self.timing, TendonMm::from(self.start_q_mm))
            .with_guard(self.guard)
    }
}

/// The record's files in its folder.
pub const SETUP_FILE: &str = "record.json";
pub const INPUTS_FILE: &str = "inputs.log";
pub const OUTPUTS_FILE: &str = "outputs.log";

/// `record.json`: how the task was built, and whether the record is whole.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RecordInfo {
    pub method: String,
    pub setup: TaskSetup,
    /// The runtime config the run was started with (for reference; the setup is what replays).
    pub rt_config: std::path::PathBuf,
    pub inputs: u64,
    pub cycles: u64,
    /// Events the ring could not take (a record with any does not replay), and whether the
    /// writer finished (false: the process died first; the files end where it stopped).
    pub dropped_events: u64,
    pub complete: bool,
}

/// One input of the task, in the order it was given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// `ControlTask::offer(estimate, now_ns)`.
    Estimate { estimate: Estimate, now_ns: u64 },
    /// `ControlTask::observe(measured)`.
    Measured(Measured),
    /// `ControlTask::cycle(now_ns)`.
    Cycle { now_ns: u64 },
}

/// A record line that does not decode.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LineError {
    #[error("unknown kind {0:?} (E, M or C)")]
    Kind(String),
    #[error("{found} fields, {expected} expected")]
    Fields { found: usize, expected: usize },
    #[error("field {index} = {value:?}: not a {what}")]
    Value {
        index: usize,
        value: String,
        what: &'static str,
    },
}

fn hex(x: f64) -> String {
    format!("{:016x}", x.to_bits())
}

fn method_code(m: MethodId) -> u8 {
    m as u8
}

/// Appends the line of `input` (newline included).
pub fn encode_input(input: &Input, out: &mut String) {
    match input {
        Input::Cycle { now_ns } => {
            let _ = writeln!(out, "C {now_ns}");
        }
        Input::Measured(m) => {
            let q: [f64; 2] = m.q_mm.into();
            let _ = writeln!(out, "M {} {} {}", hex(q[0]), hex(q[1]), m.t_ns);
        }
        Input::Estimate {
            estimate: e,
            now_ns,
        } => {
            let _ = writeln!(
                out,
                "E {} {} {} {} {} {} {} {} {} {} {} {} {} {} {}",
                method_code(e.method),
                e.epoch,
                e.frame_seq,
                e.t_capture_ns,
                e.t_published_ns,
                e.t_received_ns,
                e.t_done_ns,
                hex(e.dq_mm[0]),
                hex(e.dq_mm[1]),
                hex(e.unit_step_mm[0]),
                hex(e.unit_step_mm[1]),
                hex(e.sad),
                u8::from(e.features_found),
                u8::from(e.valid),
                now_ns
            );
        }
    }
}

/// The fields of one line, with typed access that names the field that fails.
struct Fields<'a>(Vec<&'a str>);

impl Fields<'_> {
    fn bad(&self, index: usize, what: &'static str) -> LineError {
        LineError::Value {
            index,
            value: self.0[index].to_string(),
            what,
        }
    }
    fn u64(&self, k: usize) -> Result<u64, LineError> {
        self.0[k].parse().map_err(|_| self.bad(k, "whole number"))
    }
    fn f64(&self, k: usize) -> Result<f64, LineError> {
        u64::from_str_radix(self.0[k], 16)
            .ok()
            .filter(|_| self.0[k].len() == 16)
            .map(f64::from_bits)
            .ok_or_else(|| self.bad(k, "64-bit hex float"))
    }
    fn flag(&self, k: usize) -> Result<bool, LineError> {
        match self.0[k] {
            "0" => Ok(false),
            "1" => Ok(true),
            _ => Err(self.bad(k, "0 or 1")),
        }
    }
    fn method(&self, k: usize) -> Result<MethodId, LineError> {
        match self.0[k] {
            "1" => Ok(MethodId::Ibvs),
            "2" => Ok(MethodId::Dlbvs),
            _ => Err(self.bad(k, "method (1 IBVS, 2 DLBVS)")),
        }
    }
    fn expect(&self, n: usize) -> Result<(), LineError> {
        if self.0.len() == n {
            Ok(())
        } else {
            Err(LineError::Fields {
                found: self.0.len(),
                expected: n,
            })
        }
    }
}

/// The input of one line (without its newline).
pub fn decode_input(line: &str) -> Result<Input, LineError> {
    let f = Fields(line.split(' ').collect());
    match f.0[0] {
        "C" => {
            f.expect(2)?;
            Ok(Input::Cycle { now_ns: f.u64(1)? })
        }
        "M" => {
            f.expect(4)?;
            Ok(Input::Measured(Measured {
                q_mm: TendonMm::new(f.f64(1)?, f.f64(2)?),
                t_ns: f.u64(3)?,
            }))
        }
        "E" => {
            f.expect(16)?;
            Ok(Input::Estimate {
                estimate: Estimate {
                    method: f.method(1)?,
                    epoch: f.u64(2)?,
                    frame_seq: f.u64(3)?,
                    t_capture_ns: f.u64(4)?,
                    t_published_ns: f.u64(5)?,
                    t_received_ns: f.u64(6)?,
                    t_done_ns: f.u64(7)?,
                    dq_mm: [f.f64(8)?, f.f64(9)?],
                    unit_step_mm: [f.f64(10)?, f.f64(11)?],
                    sad: f.f64(12)?,
                    features_found: f.flag(13)?,
                    valid: f.flag(14)?,
                },
                now_ns: f.u64(15)?,
            })
        }
        other => Err(LineError::Kind(other.to_string())),
    }
}

/// Appends the lines of cycle `cycle`'s output: its command (`c`), and its decision (`d`:
/// preferred, applied method or 0, reason, applied frame or 0, step scale, the setpoint after).
pub fn encode_output(cycle: u64, out: &CycleOutput, text: &mut String) {
    let q: [f64; 2] = out.command_mm.into();
    let _ = writeln!(text, "c {cycle} {} {}", hex(q[0]), hex(q[1]));
    if let Some(d) = &out.decided {
        let dec = &d.decision;
        let s: [f64; 2] = dec.q_mm.into();
        let _ = writeln!(
            text,
            "d {cycle} {} {} {} {} {} {} {}",
            method_code(dec.preferred),
            dec.applied.map_or(0, |e| method_code(e.method)),
            dec.reason.code(),
            dec.applied.map_or(0, |e| e.frame_seq),
            hex(dec.step_scale),
            hex(s[0]),
            hex(s[1])
        );
    }
}

/// One output line, decoded (for comparing two runs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    Command {
        cycle: u64,
        q_mm: [f64; 2],
    },
    Decision {
        cycle: u64,
        /// The applied method's code (0 none, 1 IBVS, 2 DLBVS) and the reason's.
        applied: u8,
        reason: u8,
        setpoint_mm: [f64; 2],
    },
}

/// The output of one line (without its newline).
pub fn decode_output(line: &str) -> Result<Output, LineError> {
    let f = Fields(line.split(' ').collect());
    match f.0[0] {
        "c" => {
            f.expect(4)?;
            Ok(Output::Command {
                cycle: f.u64(1)?,
                q_mm: [f.f64(2)?, f.f64(3)?],
            })
        }
        "d" => {
            f.expect(9)?;
            let code = |k| f.u64(k).map(|v| v.min(255) as u8);
            Ok(Output::Decision {
                cycle: f.u64(1)?,
                applied: code(3)?,
                reason: code(4)?,
                setpoint_mm: [f.f64(7)?, f.f64(8)?],
            })
        }
        other => Err(LineError::Kind(other.to_string())),
    }
}

/// How two output logs of the same inputs differ (a what-if against the record).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Comparison {
    pub cycles: u64,
    pub decisions: [u64; 2],
    /// Decisions that applied another method or reason, or led to another setpoint.
    pub differing_decisions: u64,
    /// The first output line that differs (1-based), if any.
    pub first_difference_line: Option<usize>,
    pub first_difference_cycle: Option<u64>,
    /// Per log: decisions that applied IBVS, DLBVS, and that held or stopped.
    pub ibvs: [u64; 2],
    pub dlbvs: [u64; 2],
    pub held_or_stopped: [u64; 2],
    /// The last command of each, and the largest |a - b|inf between the commands of a cycle.
    pub final_command_mm: [[f64; 2]; 2],
    pub max_command_difference_mm: f64,
}

/// Compares two output logs line by line (the same inputs give the same cycles).
pub fn compare(a: &str, b: &str) -> Result<Comparison, LineError> {
    let mut c = Comparison::default();
    let decode = |l: Option<&str>| l.map(decode_output).transpose();
    let (mut la, mut lb) = (a.lines(), b.lines());
    for n in 1.. {
        let (x, y) = (la.next(), lb.next());
        if x.is_none() && y.is_none() {
            break;
        }
        if x != y && c.first_difference_line.is_none() {
            c.first_difference_line = Some(n);
        }
        let (x, y) = (decode(x)?, decode(y)?);
        for (k, o) in [x, y].iter().enumerate() {
            match o {
                Some(Output::Command { q_mm, .. }) => c.final_command_mm[k] = *q_mm,
                Some(Output::Decision { applied, .. }) => {
                    c.decisions[k] += 1;
                    match applied {
                        1 => c.ibvs[k] += 1,
                        2 => c.dlbvs[k] += 1,
                        _ => c.held_or_stopped[k] += 1,
                    }
                }
                None => {}
            }
        }
        match (x, y) {
            (Some(Output::Command { cycle, q_mm: p }), Some(Output::Command { q_mm: q, .. })) => {
                c.cycles = c.cycles.max(cycle);
                let d = (p[0] - q[0]).abs().max((p[1] - q[1]).abs());
                c.max_command_difference_mm = c.max_command_difference_mm.max(d);
            }
            (Some(p @ Output::Decision { cycle, .. }), q) if Some(p) != q => {
                c.differing_decisions += 1;
                c.first_difference_cycle.get_or_insert(cycle);
            }
            (x, Some(Output::Decision { cycle, .. })) if x.is_none() => {
                c.differing_decisions += 1;
                c.first_difference_cycle.get_or_insert(cycle);
            }
            _ => {}
        }
    }
    Ok(c)
}

/// Re-derives an estimate's step with another law (what-if); invalid estimates keep theirs.
pub fn with_law(e: Estimate, law: &StepLaw) -> Estimate {
    if !e.valid {
        return e;
    }
    Estimate {
        dq_mm: law.step(e.method, &TendonMm::from(e.unit_step_mm)).into(),
        ..e
    }
}

/// Runs `inputs` through the task of `setup` and returns the output lines, as the recording
/// wrote them; with `law`, each estimate's step is re-derived first (what-if).
pub fn replay<'a>(
    setup: &TaskSetup,
    inputs: impl IntoIterator<Item = &'a Input>,
    law: Option<&StepLaw>,
) -> String {
    let mut task = setup.task();
    let mut text = String::new();
    let mut cycle = 0u64;
    for input in inputs {
        match *input {
            Input::Estimate { estimate, now_ns } => {
                let e = law.map_or(estimate, |l| with_law(estimate, l));
                task.offer(e, now_ns);
            }
            Input::Measured(m) => task.observe(m),
            Input::Cycle { now_ns } => {
                cycle += 1;
                encode_output(cycle, &task.cycle(now_ns), &mut text);
            }
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::hybrid::Policy;

    fn setup() -> TaskSetup {
        TaskSetup {
            arbiter: ArbiterConfig {
                policy: Policy::Hybrid,
                sad_threshold: 0.18,
                max_age_ns: 100_000_000,
                max_step_mm: 1.0,
                tendon_limit_mm: 20.0,
                max_consecutive_misses: 10,
                bumpless_floor_mm: Some(0.01),
                stop_latch_ns: 0,
                noise_band: None,
                handover: None,
            },
            timing: ControlTiming {
                frame_period_ns: 33_000_000,
                deadline_ns: 30_000_000,
            },
            guard: ActuatorGuard::default(),
            start_q_mm: [2.0, -1.0],
        }
    }

    fn estimate(method: MethodId, seq: u64, unit: f64) -> Estimate {
        let t = seq * 33_000_000;
        Estimate {
            method,
            epoch: 1,
            frame_seq: seq,
            t_capture_ns: t,
            t_published_ns: t + 1,
            t_received_ns: t + 2,
            t_done_ns: t + 3_000_000,
            dq_mm: [unit * 0.35, -unit * 0.35],
            unit_step_mm: [unit, -unit],
            sad: 0.05,
            features_found: true,
            valid: true,
        }
    }

    /// 60 frames at 30 Hz, IBVS and DLBVS estimates of each, cycles at 1 kHz.
    fn inputs() -> Vec<Input> {
        let mut v = Vec::new();
        for ms in 0..2_000u64 {
            let now_ns = ms * 1_000_000;
            if ms % 33 == 5 {
                let seq = ms / 33;
                for m in [MethodId::Dlbvs, MethodId::Ibvs] {
                    v.push(Input::Estimate {
                        estimate: estimate(m, seq, -0.5 / (seq + 1) as f64),
                        now_ns,
                    });
                }
            }
            v.push(Input::Measured(Measured {
                q_mm: TendonMm::new(1.0 + ms as f64 * 1e-4, f64::from(0.1f32)),
                t_ns: now_ns,
            }));
            v.push(Input::Cycle { now_ns });
        }
        v
    }

    #[test]
    fn every_input_line_decodes_to_the_input_it_was_made_of() {
        let mut text = String::new();
        let inputs = inputs();
        for i in &inputs {
            encode_input(i, &mut text);
        }
        let back: Vec<Input> = text.lines().map(|l| decode_input(l).unwrap()).collect();
        assert_eq!(back, inputs);
        let nan = Input::Measured(Measured {
            q_mm: TendonMm::new(f64::NAN, -0.0),
            t_ns: 1,
        });
        let mut line = String::new();
        encode_input(&nan, &mut line);
        let Input::Measured(m) = decode_input(line.trim_end()).unwrap() else {
            panic!()
        };
        assert!(m.q_mm[0].is_nan() && m.q_mm[1].to_bits() == (-0.0f64).to_bits());
    }

    #[test]
    fn bad_lines_name_what_is_wrong() {
        assert_eq!(decode_input("X 1"), Err(LineError::Kind("X".into())));
        assert_eq!(
            decode_input("C 1 2"),
            Err(LineError::Fields {
                found: 3,
                expected: 2
            })
        );
        let e = decode_input("M 3ff0000000000000 zz 5").unwrap_err();
        assert!(e.to_string().contains("field 2 = \"zz\""), "{e}");
        let e = decode_input("C -4").unwrap_err().to_string();
        assert!(e.contains("whole number"), "{e}");
    }

    #[test]
    fn a_replay_reproduces_the_outputs_and_a_what_if_changes_them() {
        let inputs = inputs();
        let a = replay(&setup(), &inputs, None);
        assert_eq!(a, replay(&setup(), &inputs, None), "deterministic");
        assert_eq!(a.lines().filter(|l| l.starts_with("c ")).count(), 2_000);
        let decisions = a.lines().filter(|l| l.starts_with("d ")).count();
        assert!((55..=61).contains(&decisions), "{decisions} decisions");
        // The same law as the estimators used reproduces their steps bit for bit.
        let law = |gain| StepLaw {
            ibvs: crate::core::ibvs::IbvsParams {
                gain,
                adaptive_gain: None,
                depth_mm: 145.0,
                svd_cutoff: 1e-6,
                max_step_mm: 1.0,
                interaction: crate::core::ibvs::InteractionAt::Current,
            },
            dlbvs_alpha: 0.35,
            dlbvs_max_step_mm: 1.0,
        };
        assert_eq!(replay(&setup(), &inputs, Some(&law(0.35))), a);
        let b = replay(&setup(), &inputs, Some(&law(0.7)));
        assert_ne!(a, b, "another gain, other setpoints");
        assert_eq!(
            a.lines().count(),
            b.lines().count(),
            "the same decisions taken"
        );
        let same = compare(&a, &a).unwrap();
        assert_eq!(same.first_difference_line, None);
        assert_eq!((same.cycles, same.differing_decisions), (2_000, 0));
        let c = compare(&a, &b).unwrap();
        assert_eq!(c.decisions, [decisions as u64; 2]);
        assert!(
            c.differing_decisions > 0 && c.first_difference_cycle.is_some(),
            "{c:?}"
        );
        assert!(c.max_command_difference_mm > 0.0);
    }
}
