//! IBVS alone in the lockstep simulator: convergence from seeded starts inside the basin, the
//! basin's size, and bit-identical telemetry.

use crate::common;

use std::process::Command;

use hvs::config::{Method, Scenario};
use hvs::core::hybrid::MethodId;
use hvs::core::kinematics::TendonMm;
use hvs::io::report::telemetry_csv;
use hvs::sim::lockstep::Lockstep;
use hvs::sim::runs::{self as sim, RunSpec};

#[test]
fn converges_from_20_seeded_starts_inside_the_basin() {
    let mut scenario = Scenario::load(&common::scenario("ibvs-basin-multistart.toml")).unwrap();
    let runs = sim::run_specs(&scenario);
    assert_eq!(runs.len(), 20);
    assert!(scenario.spec.iterations <= 100);
    // A short version: 40 of its 100 iterations (IBVS converges in 7-12 from these starts).
    scenario.spec.iterations = 40;
    let mut lockstep = Lockstep::new(&scenario, Method::Ibvs).unwrap();
    for spec in &runs {
        let result = sim::run(&mut lockstep, &scenario, spec, |_| {}).unwrap();
        let err = (result.final_q_mm - spec.target_q_mm).amax();
        assert!(
            err < 0.05,
            "start {:?}: |q - q*|_inf = {err} mm after {} iterations",
            spec.start_q_mm,
            scenario.spec.iterations
        );
        assert!(result.metrics.task_completed);
        assert!(result
            .rows
            .iter()
            .all(|r| r.applied == Some(MethodId::Ibvs)));
    }
}

#[test]
fn basin_is_at_least_3_mm() {
    // Eight directions at 3 mm (`hvs basin` measures 3.25 mm over 16 directions; the issue asks
    // for at least 2 mm), each run 40 of the scenario's 100 iterations.
    let mut scenario = Scenario::load(&common::scenario("ibvs-basin.toml")).unwrap();
    scenario.spec.iterations = 40;
    let mut lockstep = Lockstep::new(&scenario, Method::Ibvs).unwrap();
    for d in 0..8 {
        let a = std::f64::consts::TAU * d as f64 / 8.0;
        let spec = RunSpec {
            index: d,
            kind: sim::RunKind::Fixed,
            start_q_mm: TendonMm::new(3.0 * a.cos(), 3.0 * a.sin()),
            target_q_mm: TendonMm::zeros(),
        };
        let result = sim::run(&mut lockstep, &scenario, &spec, |_| {}).unwrap();
        assert!(
            result.metrics.task_completed,
            "start {:?} did not converge: {:?}",
            spec.start_q_mm, result.metrics
        );
    }
}

#[test]
fn holds_when_the_block_is_occluded_and_resumes() {
    let mut scenario = Scenario::load(&common::scenario("ibvs-basin.toml")).unwrap();
    scenario.spec.occlusions = vec![hvs::config::OcclusionConfig {
        from_iteration: 3,
        to_iteration: 6,
        rect_px: [60, 60, 100, 100],
    }];
    let spec = sim::run_specs(&scenario)[0];
    let result = sim::run_one(&scenario, Method::Ibvs, &spec).unwrap();
    for r in &result.rows {
        let occluded = (3..=6).contains(&r.iteration);
        assert_eq!(r.applied.is_none(), occluded, "iteration {}", r.iteration);
        if occluded {
            assert_eq!(r.dq_mm, [0.0, 0.0]);
            assert!(!r.features_found);
        }
    }
    assert!(result.metrics.task_completed);
}

#[test]
fn telemetry_is_byte_identical_across_runs() {
    let scenario = Scenario::load(&common::scenario("ibvs-basin.toml")).unwrap();
    let spec = sim::run_specs(&scenario)[0];
    let a = telemetry_csv(&sim::run_one(&scenario, Method::Ibvs, &spec).unwrap().rows);
    // A reused simulator gives the same bytes as a fresh one.
    let mut lockstep = Lockstep::new(&scenario, Method::Ibvs).unwrap();
    for _ in 0..2 {
        let b = telemetry_csv(
            &sim::run(&mut lockstep, &scenario, &spec, |_| {})
                .unwrap()
                .rows,
        );
        assert_eq!(a, b);
    }

    // And through the CLI, which also writes the summary and the figure.
    let dir = common::tmpdir("determinism");
    for out in ["a", "b"] {
        let status = Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args(["sim", "--scenario"])
            .arg(common::scenario("ibvs-basin.toml"))
            .arg("--out")
            .arg(dir.join(out))
            .status()
            .unwrap();
        assert!(status.success());
    }
    let ta = common::read(&dir.join("a/telemetry.csv"));
    assert_eq!(ta, common::read(&dir.join("b/telemetry.csv")));
    assert_eq!(ta, a.as_bytes());
    // One value per name (a parser that keeps the last of two would hide a second definition).
    let summary =
        common::json_without_duplicates(&common::read(&dir.join("a/summary.json"))).unwrap();
    for key in [
        "method",
        "task_completed",
        "iterations",
        "mean_iteration_time_s",
        "convergence_iteration",
        "final_sad",
        "dq_std",
        "tpl",
        "final_q_error_mm",
    ] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(summary["task_completed"], true);
    assert_eq!(summary["iterations"], 100);
    let png = common::read(&dir.join("a/plot.png"));
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn the_summary_parser_refuses_a_key_given_twice() {
    let ok = common::json_without_duplicates(br#"{"a": 1, "b": {"c": [1, 2.5, null]}}"#).unwrap();
    assert_eq!(ok["b"]["c"][1], 2.5);
    let err = common::json_without_duplicates(
        br#"{"x": {"final_q_error_mm": 0.0082, "final_q_error_mm": 0.01}}"#,
    )
    .unwrap_err();
    assert!(err.contains("duplicate key `final_q_error_mm`"), "{err}");
}
