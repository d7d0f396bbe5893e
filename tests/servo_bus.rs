//! The emulated servo bus over a real pseudo-terminal, with the official ROBOTIS SDK as its peer
//! (`tools/hvs_tools/dxl_peer.py`): ping (model 1060) on IDs 1-4, torque enable, write and read
//! Goal Position, GroupSyncWrite then GroupSyncRead, Hardware Error Status, a bad-CRC packet not
//! executed while the next one still answers, and an absent ID that stays silent.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

/// `hvs plant --serial` on a new pty; its path from the first line it prints.
fn emulator(instance: &str) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["plant", "--serial", "--instance", instance, "--config"])
        .arg(common::config_dir().join("rt.toml"))
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let path = line
        .trim()
        .strip_prefix("serial bus: ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    (child, path)
}

fn stop(mut child: Child) {
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = child.wait().unwrap();
    assert!(
        status.success(),
        "the emulator exits cleanly on SIGTERM: {status}"
    );
}

#[test]
fn the_official_sdk_talks_to_the_emulated_servos() {
    let (child, port) = emulator(&format!("test-servo-sdk-{}", std::process::id()));
    assert!(port.starts_with("/dev/pts/"), "{port}");
    let out = Command::new("python3")
        .args(["-m", "hvs_tools.dxl_peer", "--port", &port])
        .current_dir(common::repo().join("tools"))
        .output()
        .unwrap();
    stop(child);
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{report}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(report.trim()).unwrap();
    for check in [
        "ping",
        "absent id is silent",
        "torque enable",
        "write and read goal position",
        "group sync write",
        "group sync read",
        "hardware error status",
        "bad crc not executed",
    ] {
        assert_eq!(v[check]["ok"], true, "{check}: {}", v[check]);
    }
}
