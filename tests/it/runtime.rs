//! The multi-process runtime with real processes: `hvs run` servoes Scenario 2 in real time,
//! survives `kill -9` of an estimator, and shuts everything down on SIGINT without leftovers.

use crate::common;

use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// The runs share two cores; one at a time keeps each in real time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn hvs_run(instance: &str, duration_s: f64, out: &std::path::Path) -> Child {
    hvs_run_with("rt.toml", instance, duration_s, out)
}

/// `hvs run` of rt-config/`config` for `duration_s` into `out`, not started yet.
fn hvs_run_command(
    config: &str,
    instance: &str,
    duration_s: f64,
    out: &std::path::Path,
) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hvs"));
    c.args(["run", "--instance", instance])
        .args(["--duration-s", &duration_s.to_string()])
        .arg("--config")
        .arg(common::config_dir().join(config))
        .arg("--out")
        .arg(out);
    c
}

fn hvs_run_with(config: &str, instance: &str, duration_s: f64, out: &std::path::Path) -> Child {
    hvs_run_command(config, instance, duration_s, out)
        .spawn()
        .unwrap()
}

/// `hvs run` of rt-config/`config` for `duration_s` as instance `instance` into `out`, waited
/// for: it exits 0 with its task completed and no telemetry lost; its summary.
fn completed_run(
    config: &str,
    instance: &str,
    duration_s: f64,
    out: &std::path::Path,
) -> serde_json::Value {
    let status = hvs_run_with(config, instance, duration_s, out)
        .wait()
        .unwrap();
    assert!(status.success());
    let s = summary(out);
    assert_eq!(s["task_completed"], true, "{s}");
    assert_eq!(s["telemetry_lost"], 0);
    s
}

/// The run's summary.json, with one value per name (a key given twice fails the test).
fn summary(out: &std::path::Path) -> serde_json::Value {
    common::json_without_duplicates(&common::read(&out.join("summary.json"))).unwrap()
}

fn is_root() -> bool {
    // SAFETY: plain getter.
    unsafe { libc::geteuid() == 0 }
}

#[test]
fn run_through_the_servo_bus_completes_scenario2() {
    // control -> blackboard -> hvs actuate -> pty -> emulated XL430 servos -> pose -> capture.
    let _serial = serial();
    let instance = format!("test-run-dxl-{}", std::process::id());
    let out = common::tmpdir("rt-run-dxl");
    let s = completed_run("rt-dynamixel.toml", &instance, 5.0, &out);
    assert_eq!(s["failure"], serde_json::Value::Null);
    // One row per decision the control process counted, none missing.
    assert_eq!(s["telemetry_reconciled"], true, "{s}");
    assert!(
        !out.join("telemetry.partial.csv").exists(),
        "the journal is removed at the end"
    );
    assert_eq!(s["decisions_by_control"], s["decisions"]);
    let csv = String::from_utf8(common::read(&out.join("telemetry.csv"))).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let last: Vec<&str> = csv.lines().last().unwrap().split(',').collect();
    // The servos' measured tendons are recorded beside the command, and agree at the end to
    // within a tick (0.015 mm), with no hold.
    for k in 1..=2 {
        let commanded: f64 = last[col(&format!("q{k}_mm"))].parse().unwrap();
        let measured: f64 = last[col(&format!("q{k}_measured_mm"))].parse().unwrap();
        assert!(
            (commanded - measured).abs() < 0.02,
            "q{k}: {commanded} vs {measured}"
        );
    }
    assert_eq!(last[col("servo_holding")], "0");
    // The bridge's per-cycle timing over the whole run (5 s at 200 Hz, from its start-up).
    let bus: serde_json::Value =
        serde_json::from_slice(&common::read(&out.join("bus-timing.json"))).unwrap();
    assert!(bus["cycles"].as_u64().unwrap() > 500, "{bus}");
    for stage in ["compute_us", "write_us", "read_us", "cycle_us"] {
        assert!(bus[stage]["p50"].as_f64().unwrap() >= 0.0, "{bus}");
    }
    assert!(bus["cycle_us"]["max"].as_f64().unwrap() > 0.0, "{bus}");
    // Command -> actuator is the bridge's SYNC WRITE of the new goals here: within a bus cycle
    // (5 ms at 200 Hz) plus the write, for most decisions.
    let actuator = &s["latency_stages_us"]["ibvs"]["command_to_actuator"];
    assert!(actuator["samples"].as_u64().unwrap() >= 50, "{s}");
    assert!(actuator["p50"].as_f64().unwrap() < 10_000.0, "{actuator}");
    assert!(
        common::pids_with(&["--instance", &instance]).is_empty(),
        "no process of the run is left"
    );
}

#[test]
fn run_completes_scenario2_in_real_time_and_loses_no_telemetry() {
    let _serial = serial();
    let instance = format!("test-run-{}", std::process::id());
    let out = common::tmpdir("rt-run");
    let run = hvs_run_command("rt.toml", &instance, 5.0, &out)
        .stdout(std::process::Stdio::piped())
        .output()
        .unwrap();
    assert!(run.status.success());
    // One status line a second: state, method, SAD, |e|, wake-up, misses, rates.
    let stdout = String::from_utf8_lossy(&run.stdout);
    let lines: Vec<&str> = stdout.lines().filter(|l| l.starts_with("t ")).collect();
    assert!((4..=6).contains(&lines.len()), "{stdout}");
    let states = common::CONTROLLER_STATES;
    assert!(
        lines.iter().all(|l| states.iter().any(|s| l.contains(s))),
        "{stdout}"
    );
    let last = lines.last().unwrap();
    assert!(
        last.contains("converged") && last.contains("wake p50"),
        "{stdout}"
    );
    assert!(
        lines[3..].iter().all(|l| l.contains("estimates ibvs")
            && l.contains("dlbvs")
            && !l.contains("applied 0/s")),
        "{stdout}"
    );
    let s = summary(&out);
    assert_eq!(s["task_completed"], true, "{s}");
    assert_eq!(s["telemetry_lost"], 0);
    // 30 frames per second for 5 s, one decision each (minus start-up).
    assert!(s["decisions"].as_u64().unwrap() >= 100, "{s}");
    let timing = &s["control_timing"];
    assert!(
        timing["cycles"].as_u64().unwrap() >= 4_500,
        "1 kHz loop: {timing}"
    );
    if is_root() {
        assert_eq!(timing["sched_fifo_priority"], 80, "{timing}");
    }
    let csv = String::from_utf8(common::read(&out.join("telemetry.csv"))).unwrap();
    assert!(csv.lines().any(|l| l.contains(",dlbvs,dlbvs,preferred,")));
    assert!(csv.lines().any(|l| l.contains(",ibvs,ibvs,preferred,")));
    assert_eq!(&common::read(&out.join("plot.png"))[1..4], b"PNG");
    assert_eq!(&common::read(&out.join("stages.png"))[1..4], b"PNG");
    assert_stages_add_up(&csv, &s, &stdout);
    assert!(hvs::runtime::ports::services_of(&instance)
        .unwrap()
        .is_empty());
}

/// Every applied decision's latency stages (capture, hop, estimate, wait, decide) are there,
/// none negative, and add up to its capture -> command time within 1 us; the actuator side
/// reported taking most commands; the summary and the printed table have every stage.
fn assert_stages_add_up(csv: &str, s: &serde_json::Value, stdout: &str) {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let stages = [
        "capture_us",
        "hop_us",
        "estimate_us",
        "wait_us",
        "decide_us",
    ]
    .map(col);
    let (total, actuator, applied) = (
        col("capture_to_command_us"),
        col("command_to_actuator_us"),
        col("applied"),
    );
    let (mut checked, mut actuated) = (0usize, 0usize);
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        if f[applied] == "none" {
            continue;
        }
        let v = |k: usize| f[k].parse::<f64>().unwrap();
        let parts = stages.map(v);
        assert!(parts.iter().all(|p| *p >= 0.0), "a negative stage: {line}");
        let sum: f64 = parts.iter().sum();
        assert!(
            (sum - v(total)).abs() <= 1.0,
            "stages {sum} us vs total {} us: {line}",
            v(total)
        );
        assert!(v(total) > 0.0 && v(total) < 200_000.0, "{line}");
        checked += 1;
        actuated += usize::from(v(actuator).is_finite() && v(actuator) >= 0.0);
    }
    // 30 frames a second for 5 s, most applied (148 of them in a run on this VM).
    assert!(checked >= 100, "{checked} applied decisions");
    assert!(
        actuated * 10 >= checked * 9,
        "actuator reported {actuated} of {checked}"
    );
    for m in ["ibvs", "dlbvs"] {
        let t = &s["latency_stages_us"][m];
        for stage in [
            "capture",
            "hop",
            "estimate",
            "wait",
            "decide",
            "capture_to_command",
            "command_to_actuator",
        ] {
            assert!(
                t[stage]["p99"].as_f64().unwrap() >= t[stage]["p50"].as_f64().unwrap(),
                "{m} {stage}: {t}"
            );
        }
    }
    assert!(
        stdout.contains("latency by stage") && stdout.contains("command_to_actuator"),
        "{stdout}"
    );
}

/// Scenario 3 in real time: actuator noise on every plant cycle, a small knock at 4 s and a hard
/// one at 8 s that takes the block out of view. HVS falls back to DLBVS, returns to IBVS and
/// completes.
#[test]
fn run_recovers_from_impacts_under_actuator_noise() {
    let _serial = serial();
    let instance = format!("test-s3-{}", std::process::id());
    let out = common::tmpdir("rt-s3");
    // The second knock comes at 8 s; recovered within about 1 s.
    completed_run("rt-scenario3.toml", &instance, 10.5, &out);
    let rows =
        hvs::io::telemetry::read(&out.join("telemetry.csv"), &[], Default::default()).unwrap();
    // The applied method over the run, collapsed into segments: IBVS before the hard knock,
    // DLBVS after it, IBVS again at the end.
    let mut segments: Vec<&str> = Vec::new();
    for r in rows.iter().filter(|r| r.applied.is_some()) {
        if segments.last() != Some(&r.applied_name()) {
            segments.push(r.applied_name());
        }
    }
    let jump_mm = rows
        .windows(2)
        .map(|w| {
            let (p, q) = (w[0].q_plant_mm, w[1].q_plant_mm);
            (q[0] - p[0]).abs().max((q[1] - p[1]).abs())
        })
        .fold(0.0f64, f64::max);
    let ibvs_dlbvs_ibvs = segments
        .windows(3)
        .any(|w| w[0] == "ibvs" && w[1] == "dlbvs" && w[2] == "ibvs");
    assert!(ibvs_dlbvs_ibvs, "segments {segments:?}");
    assert_eq!(segments.last(), Some(&"ibvs"));
    // The hard knock is in the plant's pose: one decision to the next moved it by ~6 mm.
    assert!(jump_mm > 4.0, "largest jump between decisions {jump_mm} mm");
    assert!(hvs::runtime::ports::services_of(&instance)
        .unwrap()
        .is_empty());
}

#[test]
fn a_killed_estimator_is_restarted_and_servoing_completes() {
    let _serial = serial();
    let instance = format!("test-kill-{}", std::process::id());
    let out = common::tmpdir("rt-kill");
    let mut run = hvs_run(&instance, 6.0, &out);
    let t0 = Instant::now();
    let words = ["infer", "--instance", instance.as_str(), "dlbvs"];
    let victim = loop {
        if let Some(&pid) = common::pids_with(&words).first() {
            break pid;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no DLBVS estimator started"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: kill(2) on a process this test's run started.
    assert_eq!(unsafe { libc::kill(victim, libc::SIGKILL) }, 0);
    let t1 = Instant::now();
    let restarted = loop {
        if let Some(&pid) = common::pids_with(&words).iter().find(|&&p| p != victim) {
            break pid;
        }
        assert!(
            t1.elapsed() < Duration::from_secs(5),
            "the estimator was not restarted"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_ne!(restarted, victim);
    assert!(run.wait().unwrap().success());
    let s = summary(&out);
    assert!(s["estimator_restarts"].as_u64().unwrap() >= 1, "{s}");
    assert_eq!(s["task_completed"], true, "{s}");
}

#[test]
fn sigint_stops_every_process_within_a_second_and_leaves_no_services() {
    let _serial = serial();
    let instance = format!("test-sigint-{}", std::process::id());
    let out = common::tmpdir("rt-sigint");
    let mut run = hvs_run(&instance, 120.0, &out);
    let t0 = Instant::now();
    let control = ["control", "--instance", instance.as_str()];
    while common::pids_with(&control).is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "control did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_secs(2));
    let children = common::pids_with(&["--instance", instance.as_str()]);
    assert!(children.len() >= 5, "{children:?}");
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(run.id() as i32, libc::SIGINT) }, 0);
    let t1 = Instant::now();
    loop {
        let alive: Vec<i32> = children
            .iter()
            .copied()
            .filter(|p| *p != run.id() as i32 && common::pids_with(&[]).contains(p))
            .collect();
        if alive.is_empty() {
            break;
        }
        assert!(
            t1.elapsed() < Duration::from_secs(1),
            "still running after 1 s: {alive:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(run.wait().unwrap().success());
    assert!(hvs::runtime::ports::services_of(&instance)
        .unwrap()
        .is_empty());
    // And it starts again cleanly.
    let again = common::tmpdir("rt-sigint-again");
    let status = hvs_run(&instance, 3.0, &again).wait().unwrap();
    assert!(status.success());
}

/// Starts `hvs run` of `instance` and waits until its control process is up.
fn run_until_control_is_up(instance: &str, out: &std::path::Path) -> Child {
    run_until_control_is_up_with("rt.toml", instance, out)
}

/// [`run_until_control_is_up`] of rt-config/`config` (or an absolute path).
fn run_until_control_is_up_with(config: &str, instance: &str, out: &std::path::Path) -> Child {
    let run = hvs_run_with(config, instance, 120.0, out);
    let t0 = Instant::now();
    while common::pids_with(&["control", "--instance", instance]).is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "control did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    run
}

#[test]
fn a_sigkilled_run_leaves_no_process_after_a_second() {
    let _serial = serial();
    let instance = format!("test-sigkill-{}", std::process::id());
    let out = common::tmpdir("rt-sigkill");
    let mut run = run_until_control_is_up(&instance, &out);
    let t_up = Instant::now();
    std::thread::sleep(Duration::from_secs(4));
    assert!(common::pids_with(&["--instance", instance.as_str()]).len() >= 5);
    run.kill().unwrap();
    let ran_s = t_up.elapsed().as_secs_f64();
    let _ = run.wait();
    let t0 = Instant::now();
    // Each child gets SIGTERM from the kernel when the supervisor dies (PR_SET_PDEATHSIG).
    loop {
        let alive = common::pids_with(&["--instance", instance.as_str()]);
        if alive.is_empty() {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(1),
            "still running 1 s after SIGKILL: {alive:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // What was recorded up to the last flush (1 s) is on disk: rows from 1 without a gap,
    // the last at most 1 s (plus start-up and the way from control) before the kill.
    let journal = String::from_utf8(common::read(&out.join("telemetry.partial.csv"))).unwrap();
    let rows: Vec<Vec<&str>> = journal
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert!(!rows.is_empty(), "{journal}");
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r[0], (k + 1).to_string(), "no gap");
    }
    let last_t_s: f64 = rows.last().unwrap()[1].parse().unwrap();
    assert!(
        last_t_s > ran_s - 2.5,
        "recorded to {last_t_s} s of {ran_s} s"
    );
}

#[test]
fn a_second_run_of_the_same_instance_is_refused_and_the_first_goes_on() {
    let _serial = serial();
    let instance = format!("test-twice-{}", std::process::id());
    let out = common::tmpdir("rt-twice");
    let mut first = run_until_control_is_up(&instance, &out);
    let second = hvs_run_command("rt.toml", &instance, 5.0, &common::tmpdir("rt-twice-2"))
        .output()
        .unwrap();
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains(&format!("instance `{instance}` is already running"))
            && err.contains(&first.id().to_string()),
        "{err}"
    );
    let controls = common::pids_with(&["control", "--instance", instance.as_str()]);
    assert_eq!(
        controls.len(),
        1,
        "the first run's control alone: {controls:?}"
    );
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(first.id() as i32, libc::SIGINT) }, 0);
    assert!(first.wait().unwrap().success());
}

#[test]
fn an_estimator_in_a_crash_loop_is_restarted_with_backoff_then_the_run_ends() {
    let _serial = serial();
    let instance = format!("test-crashloop-{}", std::process::id());
    let out = common::tmpdir("rt-crashloop");
    let mut run = hvs_run_command("rt.toml", &instance, 60.0, &out)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let infer = [
        "infer",
        "--instance",
        instance.as_str(),
        "--method",
        "dlbvs",
    ];
    // rt.toml's [supervisor] defaults: restarts after 100, 200, 400, 800, 1600 ms, then gives up.
    let (t0, mut kills, mut seen) = (Instant::now(), 0, Vec::new());
    while run.try_wait().unwrap().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(40),
            "the run did not end"
        );
        for pid in common::pids_with(&infer) {
            if !seen.contains(&pid) {
                seen.push(pid);
                // SAFETY: kill(2) of a process of this test's run.
                unsafe { libc::kill(pid, libc::SIGKILL) };
                kills += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let status = run.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut run.stderr.take().unwrap(), &mut err).unwrap();
    assert!(!status.success());
    assert_eq!(kills, 6, "the first start and five restarts: {err}");
    assert!(
        err.contains("infer-dlbvs crashed 6 times in a row"),
        "{err}"
    );
    assert!(
        err.contains("restarting it in 1600 ms"),
        "doubling delays: {err}"
    );
    assert!(
        common::pids_with(&["--instance", instance.as_str()]).is_empty(),
        "the tree is stopped"
    );
}

#[test]
fn a_hung_estimator_is_killed_and_restarted() {
    let _serial = serial();
    let instance = format!("test-hang-{}", std::process::id());
    let out = common::tmpdir("rt-hang");
    // rt.toml's [supervisor] defaults but the start-up grace: watched after 2 s (not 10 s),
    // hung after 1 s of silence.
    let config = common::rt_config_with(
        &common::tmpdir("rt-hang-config"),
        "[supervisor]\nstartup_grace_s = 2.0\n",
    );
    let mut run = run_until_control_is_up_with(config.to_str().unwrap(), &instance, &out);
    std::thread::sleep(Duration::from_secs(3));
    let infer = [
        "infer",
        "--instance",
        instance.as_str(),
        "--method",
        "dlbvs",
    ];
    let hung = common::pids_with(&infer);
    assert_eq!(hung.len(), 1, "{hung:?}");
    // SAFETY: kill(2) of a process of this test's run.
    unsafe { libc::kill(hung[0], libc::SIGSTOP) };
    let t0 = Instant::now();
    loop {
        let now = common::pids_with(&infer);
        if now.len() == 1 && now[0] != hung[0] {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "not replaced: {now:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(run.id() as i32, libc::SIGINT) }, 0);
    assert!(run.wait().unwrap().success());
    let s = summary(&out);
    assert_eq!(s["estimator_restarts"], 1, "{s}");
    assert_eq!(s["estimator_hangs"], 1, "{s}");
}

#[test]
fn telemetry_reconciles_exactly_after_the_recorder_stalls_for_three_seconds() {
    let _serial = serial();
    let instance = format!("test-slow-recorder-{}", std::process::id());
    let out = common::tmpdir("rt-slow-recorder");
    let mut run = run_until_control_is_up(&instance, &out);
    std::thread::sleep(Duration::from_secs(1));
    // The recorder (hvs run itself) stops reading for 3 s: ~90 decisions wait in the telemetry
    // queue (rt.toml telemetry_depth = 1024) and none is lost.
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(run.id() as i32, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: as above.
    unsafe { libc::kill(run.id() as i32, libc::SIGCONT) };
    std::thread::sleep(Duration::from_secs(1));
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(run.id() as i32, libc::SIGINT) }, 0);
    assert!(run.wait().unwrap().success());
    let s = summary(&out);
    assert_eq!(s["telemetry_lost"], 0, "{s}");
    assert_eq!(s["telemetry_reconciled"], true, "{s}");
    assert!(s["decisions"].as_u64().unwrap() > 100, "{s}");
}
