//! Every simulator fault plan of `rt-config/faults/` (`tests/fault_plans_rt.rs` runs the
//! real-process ones) through the lockstep simulator (the runtime's control
//! task under a simulated clock): the invariants of `hvs::core::invariants`, checked from the
//! telemetry rows, hold in every plan, and a plan's faults hit the same frames every run.

use crate::common;

use hvs::config::{Method, Scenario};
use hvs::core::invariants;
use hvs::sim::runs::{self as sim, RunResult};

/// Iterations of a short version of a 300-iteration plan: every scheduled fault of those plans
/// is over by iteration 40 and HVS has servoed to the target by about 35 (80 with half of
/// the frames dropped), the random ones hit as often. The paper's disturbances (400
/// iterations, the last impact at 260) run whole; `hvs faults matrix` runs every plan whole.
const SHORT_PLAN_ITERATIONS: u32 = 150;

fn plans() -> Vec<Scenario> {
    let mut paths: Vec<_> = std::fs::read_dir(common::config_dir().join("faults"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    paths.sort();
    paths
        .iter()
        .filter(|p| hvs::config::plan_mode(p).unwrap() == hvs::config::PlanMode::Sim)
        .map(|p| {
            let mut plan = Scenario::load(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            if plan.spec.iterations == 300 {
                plan.spec.iterations = SHORT_PLAN_ITERATIONS;
            }
            plan
        })
        .collect()
}

fn run(plan: &Scenario) -> RunResult {
    let spec = sim::run_specs(plan)[0];
    sim::run_one(plan, Method::Hvs, &spec).unwrap()
}

#[test]
fn every_invariant_holds_in_every_fault_plan() {
    let plans = plans();
    assert!(plans.len() >= 12, "{} plans", plans.len());
    let mut failed = Vec::new();
    for plan in &plans {
        let limits = plan.lockstep_limits();
        let r = run(plan);
        // The plans whose faults make the controller refuse a frame's estimates show it as
        // misses: the faults were really injected.
        let refusing = !plan.spec.name.starts_with("late-within")
            && ["drop", "late", "non-finite", "absurd", "future", "combined"]
                .iter()
                .any(|k| plan.spec.name.starts_with(k));
        if r.faults_injected == 0 {
            failed.push(format!("{}: no fault was injected", plan.spec.name));
        }
        let misses = r.rows.iter().filter(|row| row.applied.is_none()).count();
        if refusing && misses == 0 {
            failed.push(format!("{}: no frame was refused", plan.spec.name));
        }
        for v in invariants::check(&r.rows, r.final_q_mm.into(), limits) {
            eprintln!(
                "{:<22} {:<48} {} {}",
                plan.spec.name,
                v.name,
                if v.holds { "ok  " } else { "FAIL" },
                v.detail
            );
            if !v.holds {
                failed.push(format!("{}: {} ({})", plan.spec.name, v.name, v.detail));
            }
        }
    }
    assert!(failed.is_empty(), "{failed:#?}");
}

#[test]
fn a_scheduled_burst_misses_exactly_its_frames_and_a_random_plan_is_repeatable() {
    let plans = plans();
    let by_name = |n: &str| plans.iter().find(|p| p.spec.name == n).unwrap();
    let burst = by_name("drop-burst-1s");
    assert_eq!(burst.scheduled_drops(), Some(30));
    let r = run(burst);
    let misses: Vec<u32> = r
        .rows
        .iter()
        .filter(|row| row.applied.is_none())
        .map(|row| row.iteration)
        .collect();
    assert_eq!(misses.len(), 30, "{misses:?}");
    let random = by_name("combined");
    let (a, b) = (run(random), run(random));
    let key = |r: &RunResult| -> Vec<(u32, Option<&'static str>)> {
        r.rows
            .iter()
            .map(|row| (row.iteration, row.applied.map(|m| m.name())))
            .collect()
    };
    assert_eq!(key(&a), key(&b), "the same frames are hit every run");
}

#[test]
fn hvs_faults_matrix_writes_the_table_and_fails_when_an_invariant_breaks() {
    let dir = common::tmpdir("fault-matrix");
    let plans = dir.join("plans");
    std::fs::create_dir_all(&plans).unwrap();
    let src = common::config_dir().join("faults/drop-burst-1s.toml");
    let text = std::fs::read_to_string(&src).unwrap().replacen(
        "iterations = 300",
        &format!("iterations = {SHORT_PLAN_ITERATIONS}"),
        1,
    );
    let at = format!(
        "config_dir = {:?}\n",
        common::config_dir().display().to_string()
    );
    std::fs::write(plans.join("a-burst.toml"), format!("{at}{text}")).unwrap();
    // Every frame dropped: the robot never moves, so "servoing completes" must fail.
    let never = text
        .replace("name = \"drop-burst-1s\"", "name = \"drop-everything\"")
        .replace("from_iteration = 10\nto_iteration = 39\n", "");
    assert_ne!(never, text);
    let out = dir.join("out");
    let matrix = |plans: &std::path::Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args(["faults", "matrix", "--jobs", "2", "--dir"])
            .arg(plans)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let ok = matrix(&plans);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let md = std::fs::read_to_string(out.join("matrix.md")).unwrap();
    assert!(
        md.contains("| drop-burst-1s | sim | hvs | 0 | drop p=1 | 30 |"),
        "{md}"
    );
    assert!(md.contains("all 5 hold"), "{md}");
    std::fs::write(plans.join("b-never.toml"), format!("{at}{never}")).unwrap();
    let failed = matrix(&plans);
    assert!(!failed.status.success());
    let md = std::fs::read_to_string(out.join("matrix.md")).unwrap();
    assert!(md.contains("| drop-everything | sim | hvs | 0 |"), "{md}");
    assert!(
        md.contains("FAILED: servoing completes after the faults"),
        "{md}"
    );
    assert!(String::from_utf8_lossy(&failed.stderr).contains("1 of 2 run(s) broke an invariant"));
}
