//! HVS in the lockstep simulator: the paper's simulation (switching sequence), Scenario 1,
//! Scenario 2 / Table 2 relations, Scenario 3 disturbances, determinism, and the `report`,
//! `sweep` and `calibrate` commands.

use crate::common;

use std::process::Command;

use hvs::config::{Method, Scenario};
use hvs::core::hybrid::{MethodId, Reason};
use hvs::io::report::telemetry_csv;
use hvs::sim::lockstep::Lockstep;
use hvs::sim::runs::{self as sim, RunResult};

fn run_all(file: &str, method: Method) -> (Scenario, Vec<RunResult>) {
    let scenario = Scenario::load(&common::scenario(file)).unwrap();
    let mut lockstep = Lockstep::new(&scenario, method).unwrap();
    let results = sim::run_specs(&scenario)
        .iter()
        .map(|spec| sim::run(&mut lockstep, &scenario, spec, |_| {}).unwrap())
        .collect();
    (scenario, results)
}

/// The scenario's first run with `method` (a scenario changed in place, e.g. a control run).
fn run_first(scenario: &Scenario, method: Method) -> RunResult {
    let mut lockstep = Lockstep::new(scenario, method).unwrap();
    let spec = &sim::run_specs(scenario)[0];
    sim::run(&mut lockstep, scenario, spec, |_| {}).unwrap()
}

fn only(file: &str) -> RunResult {
    run_all(file, Method::Hvs).1.remove(0)
}

/// The largest |q - q*|inf of the plant while the block is occluded after IBVS first converged
/// (within the scenario's tolerance).
fn worst_occluded_after_convergence_mm(r: &RunResult, tolerance_mm: f64) -> f64 {
    let target = r.spec.target_q_mm;
    let err = |q: [f64; 2]| (q[0] - target.x).abs().max((q[1] - target.y).abs());
    let converged = r
        .rows
        .iter()
        .position(|row| row.applied == Some(MethodId::Ibvs) && err(row.q_plant_mm) < tolerance_mm)
        .expect("IBVS converges before the first occlusion");
    r.rows[converged..]
        .iter()
        .filter(|row| row.occluded)
        .map(|row| err(row.q_plant_mm))
        .fold(0.0, f64::max)
}

/// The paper's simulation (Sec. 3.2): HVS starts in DLBVS, switches to IBVS and falls back to
/// DLBVS during each occlusion, exactly over it. Issue 15: while the block is occluded after
/// IBVS has converged, HVS holds the pose within 0.05 mm (the handover re-references DLBVS to
/// IBVS's last estimate); without it (the control experiment, same run otherwise) the network's
/// error on the occluded view moves the robot. The same run again is byte-identical.
#[test]
fn simulation_switches_at_each_occlusion_holds_the_converged_pose_and_repeats_bit_for_bit() {
    let mut scenario = Scenario::load(&common::scenario("simulation.toml")).unwrap();
    let result = run_first(&scenario, Method::Hvs);

    let segments = result.segments();
    let methods: Vec<Option<MethodId>> = segments.iter().map(|s| s.0).collect();
    let (i, d) = (Some(MethodId::Ibvs), Some(MethodId::Dlbvs));
    assert_eq!(methods, [d, i, d, i, d, i, d, i], "segments {segments:?}");
    // DLBVS first, because the start view is far from the target (SAD above the threshold).
    assert!(result.rows[0].sad >= scenario.config.controller.hybrid.sad_threshold);
    assert!(segments[0].2 < scenario.spec.occlusions[0].from_iteration);
    // Each fallback to DLBVS spans exactly one occlusion, with the features lost.
    for (seg, occ) in segments[2..]
        .iter()
        .step_by(2)
        .zip(&scenario.spec.occlusions)
    {
        assert_eq!((seg.1, seg.2), (occ.from_iteration, occ.to_iteration));
    }
    for r in &result.rows {
        if r.occluded {
            assert!(
                !r.features_found && r.applied == d,
                "iteration {}",
                r.iteration
            );
        }
    }
    assert!(result
        .rows
        .iter()
        .all(|r| r.reason == Reason::Preferred && r.preferred == r.applied.unwrap()));
    assert!(result.metrics.task_completed, "{:?}", result.metrics);
    assert_eq!(result.segments().last().unwrap().2, 300);

    let tolerance_mm = scenario.config.controller.metrics.completion_tolerance_mm;
    let held = worst_occluded_after_convergence_mm(&result, tolerance_mm);
    assert!(held < 0.05, "|q - q*| reached {held} mm while occluded");
    let again = run_first(&scenario, Method::Hvs);
    assert_eq!(telemetry_csv(&result.rows), telemetry_csv(&again.rows));
    scenario.config.controller.hybrid.handover = None;
    let without = run_first(&scenario, Method::Hvs);
    let drifted = worst_occluded_after_convergence_mm(&without, tolerance_mm);
    println!("while occluded: {held:.4} mm with the handover, {drifted:.4} mm without");
    assert!(drifted > held, "{drifted} vs {held}");
}

#[test]
fn scenario1_completes_from_all_four_quadrants() {
    let (_, results) = run_all("scenario1.toml", Method::Hvs);
    assert_eq!(results.len(), 4);
    for r in &results {
        assert!(
            r.metrics.task_completed,
            "{:?}: {:?}",
            r.spec.start_q_mm, r.metrics
        );
        // DLBVS brings the view close, IBVS finishes.
        let m: Vec<_> = r.segments().iter().map(|s| s.0).collect();
        assert_eq!(m, [Some(MethodId::Dlbvs), Some(MethodId::Ibvs)]);
    }
}

#[test]
fn table2_relations_hold_for_scenario2() {
    let (_, hvs) = run_all("scenario2-table2.toml", Method::Hvs);
    let (_, dlbvs) = run_all("scenario2-table2.toml", Method::Dlbvs);
    let (h, d) = (&hvs[0].metrics, &dlbvs[0].metrics);
    assert!(h.task_completed && d.task_completed, "{h:?} {d:?}");
    // Final SAD: the paper's HVS ends below its DLBVS (0.0493 vs 0.0588) because that DLBVS stops
    // short of the target. Ours, zero where the images agree, ends as close as IBVS (0.001 vs
    // 0.002 mm here) and both final SADs sit on the floor the camera noise sets (0.0089-0.0092 over
    // eight seeds, docs/measurements.md): what holds is that HVS ends on that floor too. 5 % above
    // DLBVS's is about 0.005 mm of final error.
    assert!(h.final_sad < 1.05 * d.final_sad, "final SAD {h:?} {d:?}");
    // TPL: the paper's DLBVS jitters (its TPL 2.4x HVS's); ours is as smooth as HVS, and which
    // of the two is lower is decided by noise: over eight camera-noise seeds HVS's is the lower on
    // both tendons in 2 of 8 with the strided network of 2026-12-21, 0, 0 and 1 of 8 with three
    // training seeds of the patch network (docs/measurements.md, "Which TPL is lower"). What holds
    // is that HVS is as smooth: within 2.5 % of DLBVS's (those 32 runs: at most 2.3 % above),
    // where without the bumpless switch it would be 46 % above.
    for i in 0..2 {
        assert!(h.tpl[i] < 1.025 * d.tpl[i], "TPL {h:?} {d:?}");
    }
    let mut jumpy = Scenario::load(&common::scenario("scenario2-table2.toml")).unwrap();
    jumpy.config.controller.hybrid.bumpless_floor_mm = None;
    let j = run_first(&jumpy, Method::Hvs).metrics;
    println!(
        "TPL: HVS {:?}, without the bumpless switch {:?}, DLBVS {:?}",
        h.tpl, j.tpl, d.tpl
    );
    assert!((0..2).all(|i| j.tpl[i] > 1.1 * d.tpl[i]), "{j:?} {d:?}");
    // Convergence: HVS before DLBVS here; issue 4's 0.7x bar is checked on the seeds' mean below.
    assert!(
        h.convergence_iteration.unwrap() < d.convergence_iteration.unwrap(),
        "{h:?} {d:?}"
    );
    // The bumpless switch: where IBVS takes over, the step does not grow.
    let rows = &hvs[0].rows;
    let k = rows
        .iter()
        .position(|r| r.applied == Some(MethodId::Ibvs))
        .unwrap();
    let inf = |dq: [f64; 2]| dq[0].abs().max(dq[1].abs());
    assert_eq!(rows[k - 1].applied, Some(MethodId::Dlbvs));
    assert!(inf(rows[k].dq_mm) <= inf(rows[k - 1].dq_mm) * (1.0 + 1e-12));
    assert_eq!(rows[k].detail, "bumpless");
    // HVS runs the network only until IBVS takes over: the source of its shorter iteration time
    // (the times themselves are measured by `hvs sim` and `cargo bench`, not asserted here).
    let network_iterations = hvs[0].applied_count(Some(MethodId::Dlbvs));
    assert!(network_iterations * 5 < dlbvs[0].applied_count(Some(MethodId::Dlbvs)));
}

/// Issue 4's bar, HVS needs at most 0.7x DLBVS's convergence iterations in Scenario 2, on the
/// mean over eight camera-noise seeds: one seed's ratio sits on the iteration grid's edge (17 or
/// 18 against 25, 0.68x or 0.72x: at iteration 17 the SAD is within 0.001 of the 0.06 threshold;
/// docs/measurements.md has the per-seed table). A short version: 100 of the 300 iterations,
/// the SAD on the camera-noise floor (0.009, a seventh of the threshold) long before; the full
/// runs are `hvs sim --scenario rt-config/scenarios/scenario2-table2.toml --seeds 1-8`.
#[test]
fn hvs_converges_in_at_most_0_7x_dlbvs_iterations_over_eight_seeds() {
    let mut scenario = Scenario::load(&common::scenario("scenario2-table2.toml")).unwrap();
    scenario.spec.iterations = 100;
    let convergence = |scenario: &Scenario, method: Method| {
        let r = run_first(scenario, method);
        r.metrics.convergence_iteration.expect("converges") as f64
    };
    let (mut hvs, mut dlbvs) = (0.0, 0.0);
    for seed in 1..=8 {
        scenario.spec.seed = seed;
        hvs += convergence(&scenario, Method::Hvs) / 8.0;
        dlbvs += convergence(&scenario, Method::Dlbvs) / 8.0;
    }
    println!("mean convergence iteration: HVS {hvs}, DLBVS {dlbvs}");
    assert!(hvs <= 0.7 * dlbvs, "HVS {hvs} vs DLBVS {dlbvs}");
}

/// Scenario 3's four disturbances each complete with HVS; the noisy one, run again, is
/// byte-identical (the same seed gives the same noise).
#[test]
fn scenario3_each_disturbance_completes_with_hvs_and_repeats_bit_for_bit() {
    let occlusion = only("scenario3-occlusion.toml");
    assert!(occlusion.metrics.task_completed, "{:?}", occlusion.metrics);
    // The occlusion over the block during IBVS hands control to DLBVS and back.
    let during: Vec<_> = occlusion.rows[59..90].iter().map(|r| r.applied).collect();
    assert!(during.iter().all(|a| *a == Some(MethodId::Dlbvs)));
    assert_eq!(occlusion.rows[95].applied, Some(MethodId::Ibvs));

    let lights = only("scenario3-lights.toml");
    assert!(lights.metrics.task_completed, "{:?}", lights.metrics);
    let switched = lights.rows.iter().filter(|r| r.light_intensity != 0.8);
    assert!(switched.clone().count() > 40);
    assert!(switched.clone().any(|r| r.applied == Some(MethodId::Dlbvs)));
    assert!(lights.switches() >= 4);

    let noise = only("scenario3-noise.toml");
    assert!(noise.metrics.task_completed, "{:?}", noise.metrics);
    let jitter: Vec<f64> = noise
        .rows
        .iter()
        .map(|r| r.q_plant_mm[0] - r.q_mm[0])
        .collect();
    let rms = (jitter.iter().map(|v| v * v).sum::<f64>() / jitter.len() as f64).sqrt();
    assert!((rms - 0.03).abs() < 0.006, "actuator noise RMS {rms}");
    let again = only("scenario3-noise.toml");
    assert_eq!(telemetry_csv(&noise.rows), telemetry_csv(&again.rows));

    let impacts = only("scenario3-impacts.toml");
    assert!(impacts.metrics.task_completed, "{:?}", impacts.metrics);
    // The hard knock at iteration 140 throws the block out of the IBVS range: DLBVS recovers.
    assert_eq!(impacts.rows[138].applied, Some(MethodId::Ibvs));
    assert!(impacts.rows[140..150]
        .iter()
        .any(|r| r.applied == Some(MethodId::Dlbvs)));
}

#[test]
fn report_builds_table2_and_figures_from_saved_runs_and_names_bad_files() {
    let dir = common::tmpdir("report");
    let hvs = |args: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_hvs"));
        cmd.args(args).current_dir(common::repo());
        cmd
    };
    let runs = dir.join("runs");
    // A short version of Scenario 2 (60 of its 300 iterations: both methods have converged).
    let scenario = common::short_scenario("report-scenario", "scenario2-table2.toml", 60);
    common::succeed(&mut hvs(&[
        "sim",
        "--scenario",
        scenario.to_str().unwrap(),
        "--methods",
        "hvs,dlbvs",
        "--out",
        runs.to_str().unwrap(),
    ]));
    let report_dir = dir.join("report");
    common::succeed(&mut hvs(&[
        "report",
        runs.to_str().unwrap(),
        "--out",
        report_dir.to_str().unwrap(),
    ]));
    let md = String::from_utf8(common::read(&report_dir.join("report.md"))).unwrap();
    assert!(
        md.contains("| scenario2-table2 | HVS | 0 | (10.00, -8.00) | Yes |"),
        "{md}"
    );
    assert!(md.contains("| scenario2-table2 | DLBVS | 0 |"));
    assert!(md.contains("| paper | HVS | - | (10, -8) | Yes | 0.0932 |"));
    assert!(md.contains("| paper | DLBVS | - | (10, -8) | Yes | 0.1443 |"));
    assert_eq!(
        &common::read(&report_dir.join("scenario2-table2.png"))[1..4],
        b"PNG"
    );

    // A damaged telemetry file is refused with its path and line.
    let telemetry = runs.join("hvs/telemetry.csv");
    let text = String::from_utf8(common::read(&telemetry)).unwrap();
    let broken = text.replacen("\n2,", "\n2x,", 1);
    std::fs::write(&telemetry, broken).unwrap();
    let out = hvs(&[
        "report",
        runs.to_str().unwrap(),
        "--out",
        report_dir.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("telemetry.csv") && err.contains("line 3"),
        "{err}"
    );
}

#[test]
fn sim_over_seeds_runs_each_seed_as_the_scenario_with_that_seed() {
    let dir = common::tmpdir("sim-seeds");
    // A short version of Scenario 2 (60 of its 300 iterations, converged by 25): what is
    // compared is the runs' figures, seed by seed.
    let scenario = common::short_scenario("sim-seeds-scenario", "scenario2-table2.toml", 60);
    let sim = |out: &std::path::Path, extra: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_hvs"));
        cmd.args([
            "sim",
            "--scenario",
            scenario.to_str().unwrap(),
            "--methods",
            "hvs",
        ])
        .args(["--out", out.to_str().unwrap()])
        .args(extra)
        .current_dir(common::repo());
        String::from_utf8(common::succeed(&mut cmd).stdout).unwrap()
    };
    let table = sim(&dir.join("seeds"), &["--seeds", "1-2"]);
    assert!(table.contains("   hvs   mean       2/2"), "{table}");
    let all: Vec<serde_json::Value> =
        serde_json::from_slice(&common::read(&dir.join("seeds/seeds-summary.json"))).unwrap();
    assert_eq!(
        all.iter()
            .map(|s| s["seed"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        [1, 2]
    );
    // The scenario's own seed is 1: its plain run is the first seed's run, figure for figure
    // (the measured wall-clock times aside).
    sim(&dir.join("plain"), &[]);
    let figures = |mut s: serde_json::Value| {
        let s_map = s.as_object_mut().unwrap();
        s_map.remove("mean_iteration_time_s");
        s_map.remove("mean_control_time_s");
        s
    };
    let read = |path: std::path::PathBuf| serde_json::from_slice(&common::read(&path)).unwrap();
    let seed1 = figures(read(dir.join("seeds/seed-1/summary.json")));
    assert_eq!(seed1, figures(read(dir.join("plain/summary.json"))));
    assert_eq!(seed1, figures(all[0].clone()));
    assert_ne!(all[0]["tpl"], all[1]["tpl"], "the seeds' noise differs");
}

#[test]
fn sweep_reports_completion_per_method() {
    let dir = common::tmpdir("sweep");
    common::succeed(
        Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args([
                "sweep",
                "--starts",
                "2",
                "--pairs",
                "1",
                "--methods",
                "hvs,ibvs",
            ])
            // A short version of the sweep's runs: 120 of their 300 iterations (HVS is at the
            // target by about 60 from the farthest starts).
            .arg("--scenario")
            .arg(common::short_scenario("sweep-scenario", "sweep.toml", 120))
            .arg("--out")
            .arg(&dir),
    );
    let json: serde_json::Value =
        serde_json::from_slice(&common::read(&dir.join("sweep.json"))).unwrap();
    let groups = json["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 4, "{groups:?}");
    assert_eq!(json["runs"].as_array().unwrap().len(), 6);
    for g in groups {
        let (runs, done) = (
            g["runs"].as_u64().unwrap(),
            g["completed"].as_u64().unwrap(),
        );
        assert!(done <= runs);
        if g["method"] == "hvs" {
            assert_eq!(done, runs, "{g}");
        }
    }
    assert!(String::from_utf8(common::read(&dir.join("sweep.md")))
        .unwrap()
        .contains("| HVS |"));
}

#[test]
fn committed_threshold_is_below_every_sampled_ibvs_failure() {
    // A coarse version of `hvs calibrate`: every start whose first frame shows the features and
    // whose SAD is below the committed threshold must converge with IBVS alone (within 60 of the
    // scenario's 100 iterations: IBVS converges in 7-12 inside its basin).
    let mut scenario = Scenario::load(&common::scenario("ibvs-basin.toml")).unwrap();
    scenario.spec.iterations = 60;
    let cfg = hvs::config::CalibrationConfig {
        scenario: "unused".into(),
        directions: 6,
        step_mm: 1.0,
        max_radius_mm: 5.0,
        margin: 1.0,
    };
    let report = hvs::sim::calibrate::calibrate(&scenario, &cfg, 2, &|| {}).unwrap();
    let threshold = scenario.config.controller.hybrid.sad_threshold;
    let handed_to_ibvs: Vec<_> = report
        .starts
        .iter()
        .filter(|s| s.start_features_found && s.start_sad < threshold)
        .collect();
    assert!(handed_to_ibvs.len() >= 12, "{:?}", report.starts);
    for s in handed_to_ibvs {
        assert!(s.converged, "{s:?}");
    }
    if let Some(f) = report.smallest_failing_sad {
        assert!(threshold < f);
    }
}
