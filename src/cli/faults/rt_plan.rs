//! `hvs faults run --mode rt`: a fault plan through real processes. The plan's changes are
//! merged into its base runtime config (written beside the run's files as `rt.toml`, under an
//! instance of the plan's own), `hvs run`'s supervisor runs it, and the invariants of
//! `hvs::core::invariants` are checked from the `telemetry.csv` it wrote. Its figures come from
//! the run's typed record (`summary.json`, `bus-timing.json`, the processes' fault logs).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::Checked;
use hvs::config::{PlanMode, RtPlanFile};
use hvs::core::invariants::{self, Deadline, Limits, Verdict};
use hvs::core::telemetry::DecisionRow;
use hvs::io::report::runtime::RunRecord;
use hvs::io::telemetry::{self, FaultNames};
use hvs::runtime::actuate::BusRun;
use hvs::runtime::fault_log::FaultLog;
use hvs::runtime::RuntimeSetup;

/// Time a plan made for the simulator gets in real processes beyond its iterations' span (the
/// processes start and the servos settle).
const SIM_PLAN_EXTRA_S: f64 = 3.0;

fn read_table(path: &Path) -> Result<toml::Table> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    text.parse::<toml::Table>()
        .with_context(|| format!("{}: not TOML", path.display()))
}

/// A plan made for the simulator as an rt plan: its frame faults, start, target and seed on
/// `base`, run for its iterations' span.
pub fn from_sim_plan(path: &Path, base: &Path) -> Result<RtPlanFile> {
    let scenario = hvs::config::Scenario::load(path)?;
    let table = read_table(path)?;
    let spec = &scenario.spec;
    let mut rt = toml::Table::new();
    if let Some(f) = table.get("frame_faults") {
        rt.insert("frame_faults".into(), f.clone());
    }
    rt.insert("fault_seed".into(), toml::Value::Integer(spec.seed as i64));
    let pair = |q: [f64; 2]| toml::Value::Array(q.iter().map(|v| toml::Value::Float(*v)).collect());
    rt.insert("target_q_mm".into(), pair(spec.target_q_mm));
    let mut plant = toml::Table::new();
    plant.insert("start_q_mm".into(), pair(spec.start_q_mm[0]));
    rt.insert("plant".into(), toml::Value::Table(plant));
    Ok(RtPlanFile {
        name: spec.name.clone(),
        description: spec.description.clone(),
        mode: PlanMode::Rt,
        base: std::path::absolute(base)?,
        method: spec.methods[0],
        duration_s: f64::from(spec.iterations) * spec.period_s + SIM_PLAN_EXTRA_S,
        rt,
    })
}

/// Writes the plan's runtime config into `out/rt.toml` and loads it.
fn derive_config(plan_path: &Path, plan: &RtPlanFile, out: &Path) -> Result<RuntimeSetup> {
    let (table, base_path) = plan.merged(plan_path)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("rt.toml");
    let text = format!(
        "# {} (fault plan {}, on {})\n{}",
        plan.description,
        plan_path.display(),
        base_path.display(),
        toml::to_string(&table)?
    );
    hvs::io::report::write_atomic(&path, text.as_bytes())?;
    RuntimeSetup::load(&path).with_context(|| format!("fault plan {}", plan_path.display()))
}

/// What was said to be injected: the plan's frame, process, serial and plant faults.
fn describe_faults(rt: &RuntimeSetup) -> Vec<String> {
    let mut faults: Vec<String> = rt
        .rt
        .frame_faults
        .iter()
        .map(|f| format!("{} p={}", f.kind.name(), f.probability))
        .collect();
    faults.extend(rt.rt.process_faults.iter().map(|f| f.describe()));
    if !rt.rt.dynamixel.emulator_faults.is_empty() && rt.rt.actuator != Default::default() {
        faults.push(format!(
            "serial {}",
            rt.rt.dynamixel.emulator_faults.join(" ")
        ));
    }
    let plant = &rt.rt.plant;
    if plant.actuator_noise_sigma_mm > 0.0 {
        faults.push(format!(
            "actuator noise {} mm",
            plant.actuator_noise_sigma_mm
        ));
    }
    if !plant.impacts.is_empty() {
        let at: Vec<String> = plant
            .impacts
            .iter()
            .map(|i| format!("{} s", i.at_s))
            .collect();
        faults.push(format!("impacts at {}", at.join(", ")));
    }
    faults
}

/// A JSON file of the run, typed; None when the run did not write it.
fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<T>> {
    match std::fs::read_to_string(path) {
        Ok(text) => Ok(Some(
            serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?,
        )),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("{}: cannot read", path.display())),
    }
}

/// The invariants' limits of `rt`'s controller, as real processes are held to them.
fn limits(rt: &RuntimeSetup) -> Limits {
    let cfg = &rt.config;
    Limits {
        tendon_limit_mm: cfg.robot.tendon_limit_mm,
        max_step_mm: cfg.controller.hybrid.max_step_mm,
        completion_tolerance_mm: cfg.controller.metrics.completion_tolerance_mm,
        target_q_mm: rt.rt.target_q_mm,
        deadline: Some(Deadline {
            estimate_deadline_ms: rt.rt.estimate_deadline_ms,
            control_period_ms: 1e3 / rt.rt.control_rate_hz,
        }),
        numbered: true,
        expected_misses: None,
    }
}

/// What else noticed the faults: each process's refusals, the bus bridge, the supervisor, the
/// control loop's guard.
fn detected(logs: &[FaultLog], record: &RunRecord, bus: Option<&BusRun>) -> Vec<String> {
    let mut detected: Vec<String> = logs
        .iter()
        .flat_map(|l| {
            l.detected
                .iter()
                .map(move |(k, v)| format!("{k} {v} ({})", l.process))
        })
        .collect();
    let guard_stops = record.control_timing.as_ref().map_or(0, |t| t.guard_stops);
    let counts = [
        ("bus holds", bus.map_or(0, |b| b.holds)),
        ("bus faults", bus.map_or(0, |b| b.bus_faults)),
        ("bus recoveries", bus.map_or(0, |b| u64::from(b.recoveries))),
        ("estimator restarts", record.estimator_restarts),
        ("estimator hangs", record.estimator_hangs),
        ("control restarts", record.control_restarts),
        ("guard stops", guard_stops),
    ];
    for (name, n) in counts {
        if n > 0 {
            detected.push(format!("{name} {n}"));
        }
    }
    detected
}

/// Runs `plan` with real processes into `out` and checks its invariants.
pub fn check(plan_path: &Path, plan: &RtPlanFile, out: &Path) -> Result<Checked> {
    let rt = derive_config(plan_path, plan, out)?;
    for old in fault_log_paths(out) {
        let _ = std::fs::remove_file(old);
    }
    let faults = describe_faults(&rt);
    // Nothing of an earlier run in the folder may count for this one (a run that cannot start
    // writes no summary: an old one would pass for it).
    for old in [
        "bus-timing.json",
        "summary.json",
        "telemetry.csv",
        "faults.csv",
    ] {
        let _ = std::fs::remove_file(out.join(old));
    }
    println!(
        "{}: running {:.1} s with real processes ...",
        plan.name, plan.duration_s
    );
    let outcome = hvs::runtime::supervisor::run(&rt, plan.method, plan.duration_s, out);
    // A run that failed still wrote what it recorded (`failure` in its summary).
    let (record, failure) = match outcome {
        Ok(record) => (record, None),
        Err(e) => match read_json::<RunRecord>(&out.join("summary.json"))? {
            Some(record) => (record, Some(e)),
            // It never got as far as recording (a process did not start): a failed plan.
            None => return Ok(not_run(plan, faults, Some(e))),
        },
    };
    let rows = telemetry::read(&out.join("telemetry.csv"), &[], FaultNames::default())?;
    let last = rows.last().map_or([f64::NAN; 2], |r| r.q_plant_mm);
    let mut verdicts = invariants::check(&rows, last, limits(&rt));
    verdicts.push(Verdict {
        name: "the run ends without a failure",
        holds: failure.is_none(),
        detail: failure.map_or(String::new(), |e| e.to_string()),
    });
    let logs = fault_logs(out);
    write_fault_events(out, &record, &logs, &rows)?;
    let bus: Option<BusRun> = read_json(&out.join("bus-timing.json"))?;
    let injected = logs.iter().flat_map(|l| l.injected.values()).sum::<u64>()
        + record.process_faults.values().sum::<u64>();
    let t = rt.rt.target_q_mm;
    // The last fault: the end of the last process fault, or the last frame or estimate hit.
    let first_ns = record.first_decision_ns.unwrap_or(0) as f64;
    let last_fault_s = record
        .process_fault_events
        .iter()
        .map(|e| e.1)
        .chain(
            logs.iter()
                .filter_map(|l| l.last_hit_ns)
                .map(|t| (t as f64 - first_ns) * 1e-9),
        )
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.max(t))));
    let tolerance = rt.config.controller.metrics.completion_tolerance_mm;
    let timing = record.control_timing.as_ref();
    Ok(Checked {
        last_fault_s,
        settled_s: invariants::settled_at_s(
            rows.iter().map(|r| (r.t_s, r.q_plant_mm)),
            t,
            tolerance,
        ),
        plan: plan.name.clone(),
        mode: "rt",
        method: plan.method.name(),
        run: 1,
        faults: faults.join(", "),
        injected,
        misses: rows.iter().filter(|r| r.is_miss()).count(),
        late: timing.map_or(0, |t| t.late_estimates),
        future: timing.map_or(0, |t| t.future_estimates),
        detected: detected(&logs, &record, bus.as_ref()).join(", "),
        final_error_mm: (last[0] - t[0]).abs().max((last[1] - t[1]).abs()),
        verdicts,
    })
}

/// A plan whose processes never ran.
fn not_run(
    plan: &RtPlanFile,
    faults: Vec<String>,
    error: Option<hvs::runtime::RuntimeError>,
) -> Checked {
    Checked {
        plan: plan.name.clone(),
        mode: "rt",
        method: plan.method.name(),
        run: 1,
        faults: faults.join(", "),
        injected: 0,
        misses: 0,
        late: 0,
        future: 0,
        detected: String::new(),
        final_error_mm: f64::NAN,
        last_fault_s: None,
        settled_s: None,
        verdicts: vec![Verdict {
            name: "the run ends without a failure",
            holds: false,
            detail: error.map_or("no summary.json".into(), |e| e.to_string()),
        }],
    }
}

/// `faults.csv`: each injected fault and what the controller did. A process fault: when it
/// started (s after the first decision, as telemetry.csv's `t_s`) and the decisions of the
/// second after it by reason; a frame fault: the capture frame it hit and the decision that
/// applied that frame, if one did (an estimate fault: the estimator's estimate number).
fn write_fault_events(
    out: &Path,
    record: &RunRecord,
    logs: &[FaultLog],
    rows: &[DecisionRow],
) -> Result<()> {
    use std::fmt::Write as _;
    let mut csv = String::from("t_s,frame,process,fault,decisions\n");
    for (t_s, _, name) in &record.process_fault_events {
        let mut reasons = std::collections::BTreeMap::<&str, u32>::new();
        for r in rows.iter().filter(|r| r.t_s >= *t_s && r.t_s < t_s + 1.0) {
            *reasons.entry(r.reason.name()).or_default() += 1;
        }
        let next: Vec<String> = reasons.iter().map(|(k, n)| format!("{k} {n}")).collect();
        let _ = writeln!(csv, "{t_s:.3},,supervisor,{name},{}", next.join(" "));
    }
    for log in logs {
        for (kind, frames) in &log.frames {
            for k in frames {
                let decided = if log.process == "capture" {
                    rows.iter()
                        .find(|r| r.applied.is_some() && r.frame_seq == *k)
                        .map_or("never applied", |r| r.reason.name())
                } else {
                    ""
                };
                let _ = writeln!(csv, ",{k},{},{kind},{decided}", log.process);
            }
        }
    }
    hvs::io::report::write_atomic(&out.join("faults.csv"), csv.as_bytes())?;
    Ok(())
}

/// The `faults-<process>.json` files the run's capture and estimators wrote.
fn fault_logs(out: &Path) -> Vec<FaultLog> {
    fault_log_paths(out)
        .iter()
        .filter_map(|p| serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok())
        .collect()
}

fn fault_log_paths(out: &Path) -> Vec<PathBuf> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(out)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("faults-") && n.ends_with(".json"))
        })
        .collect();
    paths.sort();
    paths
}
