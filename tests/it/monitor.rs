//! `hvs monitor` against real processes: attached from another process to a running `hvs run`
//! it shows the run's state each second and ends when the run does; with nothing to attach to
//! it says so.

use crate::common;

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn hvs() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hvs"))
}

#[test]
fn a_monitor_follows_a_run_live_and_ends_with_it() {
    let instance = format!("test-monitor-{}", std::process::id());
    let out = common::tmpdir("rt-monitor");
    let config = common::config_dir().join("rt.toml");
    // Started first: it waits for the run's services, then attaches.
    let mut monitor = hvs()
        .args(["monitor", "--instance", &instance, "--wait-s", "30"])
        .arg("--config")
        .arg(&config)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = std::io::BufReader::new(monitor.stdout.take().unwrap());
    let (tx, lines) = std::sync::mpsc::channel::<(Instant, String)>();
    std::thread::spawn(move || {
        for line in stdout.lines().map_while(Result::ok) {
            let _ = tx.send((Instant::now(), line));
        }
    });
    std::thread::sleep(Duration::from_millis(300));
    let run = hvs()
        .args(["run", "--instance", &instance, "--duration-s", "8"])
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    let run_ended = Instant::now();
    assert!(run.success());
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = monitor.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the monitor outlived the run"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status}");
    let seen: Vec<(Instant, String)> = lines.try_iter().collect();
    let text: Vec<&str> = seen.iter().map(|(_, l)| l.as_str()).collect();
    let all = text.join("\n");
    assert!(
        text.first().is_some_and(|l| l.contains("attached")),
        "{all}"
    );
    // Live: a status line a second while the run went on, each with a state.
    let status_lines: Vec<&(Instant, String)> =
        seen.iter().filter(|(_, l)| l.starts_with("t ")).collect();
    assert!((6..=9).contains(&status_lines.len()), "{all}");
    assert!(
        status_lines.iter().filter(|(t, _)| *t < run_ended).count() >= 6,
        "the lines came while the run went on: {all}"
    );
    let states = common::CONTROLLER_STATES;
    assert!(
        status_lines
            .iter()
            .all(|(_, l)| states.iter().any(|s| l.contains(s)) && l.contains("overruns")),
        "{all}"
    );
    assert!(
        status_lines.last().unwrap().1.contains("converged"),
        "{all}"
    );
    // It saw the run's decisions from when it attached, none lost.
    let s = common::json_without_duplicates(&common::read(&out.join("summary.json"))).unwrap();
    let decisions = s["decisions"].as_u64().unwrap();
    let last = text.last().unwrap();
    let seen_n: u64 = last
        .strip_prefix("monitor: the run ended (")
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{all}"));
    assert!(last.ends_with(", 0 lost)"), "{all}");
    assert!(
        seen_n + 40 >= decisions && seen_n <= decisions,
        "{seen_n} of {decisions}"
    );
    assert_eq!(s["telemetry_lost"], 0);
    assert_eq!(s["task_completed"], true, "{s}");
}

#[test]
fn a_monitor_with_no_run_to_attach_to_says_so() {
    let instance = format!("test-monitor-none-{}", std::process::id());
    let out = hvs()
        .args(["monitor", "--instance", &instance, "--wait-s", "0.3"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("no run of instance `{instance}` to monitor")),
        "{err}"
    );
}
