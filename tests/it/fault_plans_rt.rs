//! Fault plans with real processes (`mode = "rt"` in `rt-config/faults/`): `hvs faults run PLAN`
//! starts `hvs run`'s processes with the plan merged into its runtime config, and exits 0 only
//! when every invariant of `hvs::core::invariants` holds in the telemetry it recorded. Each
//! plan here is also checked for where its fault was injected and where it was detected. The
//! plans run one after another in one test: in parallel they would share the two CPUs. Each
//! runs a short version (`--duration-s`): its faults over and the pose settled (within about
//! 1 s of the first decision, 2.8 s for the frozen camera) with a second or more to spare; the
//! fault matrix runs them for their full `duration_s`.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hvs::core::hybrid::Reason;
use hvs::core::telemetry::DecisionRow;
use hvs::io::telemetry::{self, FaultNames};
use hvs::runtime::fault_log::FaultLog;

/// Runs one plan for `duration_s`; its output folder.
fn run_plan(name: &str, duration_s: f64) -> PathBuf {
    let out = common::tmpdir(&format!("rt-plan-{name}"));
    let plan = common::config_dir().join(format!("faults/{name}.toml"));
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["faults", "run"])
        .arg(&plan)
        .args(["--duration-s", &duration_s.to_string(), "--out"])
        .arg(&out)
        .current_dir(common::repo())
        .output()
        .unwrap();
    assert!(
        r.status.success(),
        "{name}: {}\n{}",
        String::from_utf8_lossy(&r.stdout),
        String::from_utf8_lossy(&r.stderr)
    );
    out
}

fn summary(out: &Path) -> serde_json::Value {
    common::json_without_duplicates(&common::read(&out.join("summary.json"))).unwrap()
}

/// The fault logs of the run's processes, by process.
fn logs(out: &Path) -> BTreeMap<String, FaultLog> {
    ["capture", "infer-ibvs", "infer-dlbvs", "plant"]
        .iter()
        .filter_map(|p| {
            let text = std::fs::read_to_string(out.join(format!("faults-{p}.json"))).ok()?;
            Some((p.to_string(), serde_json::from_str(&text).unwrap()))
        })
        .collect()
}

fn rows(out: &Path) -> Vec<DecisionRow> {
    telemetry::read(&out.join("telemetry.csv"), &[], FaultNames::default()).unwrap()
}

fn frozen_camera() {
    let out = run_plan("rt-frozen-camera", 6.0);
    let logs = logs(&out);
    assert_eq!(logs["capture"].injected["frozen"], 60, "frames 5-64 frozen");
    for m in ["infer-ibvs", "infer-dlbvs"] {
        let n = logs[m].detected.get("frozen_frames").copied().unwrap_or(0);
        assert!(n >= 50, "{m} refused {n} of the 60 frozen frames");
    }
    // The setpoint while the pictures are frozen: from the last frame before the freeze to the
    // first after it, it moves at most the configured motion plus one step.
    let rows = rows(&out);
    let frames: Vec<u64> = rows.iter().map(|r| r.frame_seq).collect();
    let cfg = hvs::config::Config::load_dir(&common::config_dir()).unwrap();
    let bound = 0.2 + cfg.controller.hybrid.max_step_mm;
    // The last row before the freeze, whatever frame it applied (on a loaded machine control
    // may log none of frames 1-4); the setpoint then is where the freeze found the robot.
    let frozen_from = frames.iter().position(|&f| f >= 5).unwrap();
    let start = frozen_from.saturating_sub(1);
    let end = frames.iter().position(|&f| f >= 65).unwrap();
    let q0 = rows[start].setpoint_mm();
    let travel = rows[start..end]
        .iter()
        .map(|r| {
            let q = r.setpoint_mm();
            (q[0] - q0[0]).abs().max((q[1] - q0[1]).abs())
        })
        .fold(0.0, f64::max);
    assert!(
        travel <= bound,
        "setpoint moved {travel} mm while frozen (bound {bound})"
    );
    assert!(
        rows[start..end].iter().any(|r| r.reason == Reason::Stop),
        "a safe stop while frozen"
    );
}

fn estimator_hang() {
    let s = summary(&run_plan("rt-estimator-hang", 9.0));
    assert!(s["estimator_hangs"].as_u64().unwrap() >= 1, "{s}");
    assert!(s["estimator_restarts"].as_u64().unwrap() >= 1, "{s}");
    assert_eq!(s["process_faults"]["stop infer-ibvs"], 1, "{s}");
}

fn control_crash() {
    let s = summary(&run_plan("rt-control-crash", 5.0));
    assert_eq!(s["process_faults"]["kill control"], 1, "{s}");
    assert_eq!(s["control_restarts"], 1, "a second control took over: {s}");
    // The second control's rows are exactly the decisions it counted.
    assert_eq!(s["telemetry_reconciled"], true, "{s}");
}

fn slow_consumer() {
    let s = summary(&run_plan("rt-slow-consumer", 8.0));
    assert_eq!(s["process_faults"]["slow_consumer"], 3, "{s}");
    assert_eq!(s["telemetry_lost"], 0, "{s}");
    assert_eq!(s["telemetry_reconciled"], true, "{s}");
}

fn bad_estimates_and_sequences() {
    let out = run_plan("rt-bad-estimates", 4.0);
    let bad = logs(&out);
    for m in ["infer-ibvs", "infer-dlbvs"] {
        let l = &bad[m];
        assert!(
            l.injected["non_finite"] > 0 && l.injected["absurd"] > 0,
            "{l:?}"
        );
    }
    let out = run_plan("rt-sequence-faults", 4.0);
    let capture = &logs(&out)["capture"];
    assert_eq!(capture.injected["huge_sequence"], 2, "{capture:?}");
    assert_eq!(capture.injected["capture_restart"], 1, "{capture:?}");
    // Frames stamped in the future are refused by the estimators, counted, and do not make
    // the frames after them look old.
    let all = logs(&out);
    for m in ["infer-ibvs", "infer-dlbvs"] {
        let l = &all[m];
        assert!(l.detected["future_dated_frames"] > 0, "{l:?}");
        let stale = l.detected.get("stale_frames").copied().unwrap_or(0);
        assert!(stale < 10, "{m}: {stale} frames refused as old: {l:?}");
    }
}

fn dropped_frames() {
    let out = run_plan("rt-drop-burst-1s", 5.0);
    // faults.csv: each dropped frame, and that no decision applied it.
    let events = std::fs::read_to_string(out.join("faults.csv")).unwrap();
    let dropped: Vec<&str> = events
        .lines()
        .filter(|l| l.contains(",capture,drop,"))
        .collect();
    assert_eq!(dropped.len(), 30, "{events}");
    assert!(
        dropped.iter().all(|l| l.ends_with("never applied")),
        "{events}"
    );
    let rows = rows(&out);
    assert!(
        rows.iter().any(|r| r.reason == Reason::Stop),
        "the safe stop during the burst"
    );
    // Half the frames lost at random: still completes (the plan's exit status says so).
    run_plan("rt-drop-random-50", 5.0);
}

#[test]
fn real_process_fault_plans_keep_their_invariants_and_each_fault_is_detected() {
    dropped_frames();
    frozen_camera();
    estimator_hang();
    control_crash();
    slow_consumer();
    bad_estimates_and_sequences();
}

/// A process killed by SIGKILL keeps its fault log up to its last fault: `hvs capture` with
/// every frame dropped writes `faults-capture.json` through, so the file read after the kill
/// lists at least the frames it listed before the kill, and its count matches its list.
#[test]
fn a_sigkilled_capture_keeps_its_fault_log_up_to_its_last_fault() {
    let dir = common::tmpdir("fault-log-kill");
    let config = common::rt_config_with(
        &dir,
        "[[frame_faults]]\nkind = \"drop\"\nprobability = 1.0\n",
    );
    let log_path = dir.join("faults-capture.json");
    let mut capture = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["capture", "--instance", "fault-log-kill", "--config"])
        .arg(&config)
        .arg("--fault-log")
        .arg(&log_path)
        .spawn()
        .unwrap();
    let read = || -> Option<FaultLog> {
        serde_json::from_str(&std::fs::read_to_string(&log_path).ok()?).ok()
    };
    let listed = |log: &FaultLog| log.frames.get("drop").map_or(0, Vec::len);
    let t0 = std::time::Instant::now();
    let before = loop {
        match read() {
            Some(log) if listed(&log) >= 5 => break log,
            _ if t0.elapsed().as_secs() > 30 => panic!("no fault log with 5 drops in 30 s"),
            _ => std::thread::sleep(std::time::Duration::from_millis(20)),
        }
    };
    capture.kill().unwrap();
    capture.wait().unwrap();
    let after = read().expect("the fault log is whole after the kill");
    assert!(listed(&after) >= listed(&before), "{before:?} -> {after:?}");
    assert_eq!(after.injected["drop"], listed(&after) as u64);
    let frames = &after.frames["drop"];
    assert!(
        frames.windows(2).all(|w| w[1] == w[0] + 1) && frames[0] == 1,
        "every frame from the first was dropped: {frames:?}"
    );
    assert!(after.last_hit_ns.is_some());
    let _ = std::fs::remove_dir_all(&dir);
}
