//! Record and replay of real-time runs: a recorded 15 s `hvs run` (real processes) replays to a
//! byte-identical command and decision log, also with a fault plan active; a what-if replay with
//! another IBVS gain reports the differences; a damaged record is refused with the file and line.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

/// One real-time run at a time (two would share the 2 CPUs and each other's timing).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn hvs() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hvs"))
}

/// A recorded `hvs run` of `config` for `duration_s`: its output folder and record folder.
fn recorded_run(tag: &str, config: &Path, duration_s: f64) -> (PathBuf, PathBuf) {
    let out = common::tmpdir(tag);
    let record = out.join("record");
    let instance = format!("test-{tag}-{}", std::process::id());
    common::succeed(
        hvs()
            .args(["run", "--instance", &instance])
            .args(["--duration-s", &duration_s.to_string()])
            .arg("--config")
            .arg(config)
            .arg("--out")
            .arg(&out)
            .arg("--record")
            .arg(&record),
    );
    (out, record)
}

/// `hvs replay` of `record` succeeds, says identical, and its outputs are the recorded bytes;
/// returns the decisions in the record.
fn assert_replays_identically(out: &Path, record: &Path) -> usize {
    let replay = common::succeed(hvs().arg("replay").arg(record));
    let text = String::from_utf8_lossy(&replay.stdout);
    assert!(text.contains("control-1: identical ("), "{text}");
    let recorded = common::read(&record.join("control-1/outputs.log"));
    let replayed = common::read(&record.join("replay/control-1/outputs.log"));
    assert!(recorded == replayed, "outputs differ from the record");
    let log = String::from_utf8(recorded).unwrap();
    let cycles = log.lines().filter(|l| l.starts_with("c ")).count();
    let decisions = log.lines().filter(|l| l.starts_with("d ")).count();
    // Every cycle of the control process, and every decision the recorder received.
    let s = common::json_without_duplicates(&common::read(&out.join("summary.json"))).unwrap();
    assert_eq!(
        cycles as u64,
        s["control_timing"]["cycles"].as_u64().unwrap(),
        "{s}"
    );
    assert_eq!(decisions as u64, s["decisions"].as_u64().unwrap(), "{s}");
    decisions
}

#[test]
fn a_recorded_run_replays_byte_identically_and_a_what_if_reports_its_differences() {
    let _serial = serial();
    // A short version of the 15 s run `hvs run --record` is measured with: 5 s at 30 fps.
    let (out, record) = recorded_run("rec-s2", &common::config_dir().join("rt.toml"), 5.0);
    let decisions = assert_replays_identically(&out, &record);
    assert!(decisions >= 120, "{decisions} decisions in 5 s");

    // What-if: twice the IBVS gain.
    let text = std::fs::read_to_string(common::config_dir().join("controller.toml")).unwrap();
    let gain = text.replacen("gain = 0.35", "gain = 0.7", 1);
    assert_ne!(gain, text, "controller.toml's IBVS gain line moved");
    let ctl = out.join("controller-gain.toml");
    std::fs::write(
        &ctl,
        gain.replace(
            "../models/",
            &format!("{}/models/", common::repo().display()),
        ),
    )
    .unwrap();
    let what_if = common::succeed(hvs().arg("replay").arg(&record).arg("--config").arg(&ctl));
    let stdout = String::from_utf8_lossy(&what_if.stdout);
    assert!(stdout.contains("What-if replay"), "{stdout}");
    let rows: serde_json::Value =
        serde_json::from_slice(&common::read(&record.join("replay/whatif.json"))).unwrap();
    let c = &rows[0][1];
    assert_eq!(c["decisions"][0].as_u64().unwrap() as usize, decisions);
    assert!(c["differing_decisions"].as_u64().unwrap() > 0, "{c}");
    assert!(
        c["max_command_difference_mm"].as_f64().unwrap() > 0.0,
        "{c}"
    );
    assert!(record.join("replay/whatif.md").is_file());
}

#[test]
fn a_run_with_a_fault_plan_replays_byte_identically() {
    let _serial = serial();
    let dir = common::tmpdir("rec-faults-cfg");
    let config = common::rt_config_with(
        &dir,
        "[[frame_faults]]\nkind = \"drop\"\nprobability = 0.3\n\n\
         [[frame_faults]]\nkind = \"non_finite\"\nprobability = 0.1\n",
    );
    let (out, record) = recorded_run("rec-faults", &config, 5.0);
    assert_replays_identically(&out, &record);
    // The faults were there: holds or fallbacks among the recorded decisions.
    let log = String::from_utf8(common::read(&record.join("control-1/outputs.log"))).unwrap();
    let not_preferred = log
        .lines()
        .filter(|l| l.starts_with("d ") && l.split(' ').nth(4) != Some("0"))
        .count();
    // A third of 120 or more frames dropped, a tenth of the rest non-finite.
    assert!(not_preferred > 10, "{not_preferred} fallbacks / holds");

    // A damaged record is refused, naming the file and the line.
    let inputs = record.join("control-1/inputs.log");
    let mut text = std::fs::read_to_string(&inputs).unwrap();
    let at = text.match_indices('\n').nth(9).unwrap().0 + 1;
    text.insert_str(at, "C twelve\n");
    std::fs::write(&inputs, text).unwrap();
    let bad = hvs().arg("replay").arg(&record).output().unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("inputs.log, line 11") && err.contains("\"twelve\""),
        "{err}"
    );
}
