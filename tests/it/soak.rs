//! `hvs soak` for two minutes (the one-hour soak is a command whose report is in
//! docs/measurements.md): back-to-back runs of five real-process fault plans, six seconds each,
//! every process measured; the soak passes only when nothing grows, no decision is lost and
//! every run's invariants hold, and its report says so run by run.

use crate::common;

use hvs::io::report::soak::SoakRecord;

#[test]
fn a_two_minute_soak_loses_no_decision_and_nothing_grows() {
    let out = common::tmpdir("soak");
    let mut soak = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"));
    soak.args(["soak", "--duration-s", "120", "--run-s", "6", "--seed", "7"]);
    for plan in [
        "rt-drop-random-50",
        "rt-estimator-crash",
        "rt-control-crash",
        "rt-bad-estimates",
        "rt-sequence-faults",
    ] {
        soak.arg("--plans")
            .arg(common::config_dir().join(format!("faults/{plan}.toml")));
    }
    soak.arg("--out").arg(&out).current_dir(common::repo());
    let r = soak.output().unwrap();
    assert!(
        r.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&r.stdout),
        String::from_utf8_lossy(&r.stderr)
    );
    let record: SoakRecord = serde_json::from_slice(&common::read(&out.join("soak.json"))).unwrap();
    assert!(record.failures.is_empty(), "{:?}", record.failures);
    assert!(
        record.runs.len() >= 10,
        "{} runs in two minutes",
        record.runs.len()
    );
    for run in &record.runs {
        assert!(run.broken.is_empty(), "{run:?}");
        assert!(
            run.decisions > 100 && run.lost == 0 && run.reconciled,
            "{run:?}"
        );
    }
    let plans: std::collections::BTreeSet<&str> =
        record.runs.iter().map(|r| r.plan.as_str()).collect();
    assert!(plans.len() >= 4, "the seeded draw took {plans:?}");
    // The machine after every run, and every process of every run, measured and judged.
    assert_eq!(record.after_runs.len(), record.runs.len());
    for process in [
        "soak",
        "control",
        "capture",
        "plant",
        "infer-ibvs",
        "infer-dlbvs",
    ] {
        assert!(
            record.samples.iter().any(|s| s.process == process),
            "{process} never measured"
        );
    }
    assert!(record.growth.iter().any(|g| g.measure == "node folders"));
    assert!(record.growth.iter().all(|g| g.holds));
    assert!(out.join("soak.md").exists() && out.join("soak.png").exists());
    let _ = std::fs::remove_dir_all(&out);
}
