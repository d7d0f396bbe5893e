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

#[test]
fn the_driver_runs_a_bus_cycle_against_the_emulator() {
    use hvs::core::dynamixel::xl430 as x;
    use hvs::io::dynamixel::{Bus, ReplyTiming};
    let (child, port) = emulator(&format!("test-servo-driver-{}", std::process::id()));
    let timing = ReplyTiming {
        baud: 57_600,
        return_delay_us: 500,
        margin_us: 20_000,
    };
    let mut bus = Bus::open(std::path::Path::new(&port), timing).unwrap();
    let ids = [1u8, 2, 3, 4];
    for id in ids {
        assert_eq!(bus.ping(id).unwrap().0, x::MODEL_XL430_W250);
        bus.write(id, x::TORQUE_ENABLE, 1).unwrap();
    }
    let err = bus.ping(99).unwrap_err();
    assert!(err.to_string().contains("no reply from servo 99"), "{err}");
    // EEPROM is locked while torque is on: the servo's error, named.
    let err = bus.write(1, x::OPERATING_MODE, 1).unwrap_err();
    assert!(err.to_string().contains("access error"), "{err}");
    let goals = [(1u8, 2100u32), (2, 2000), (3, 1990), (4, 2110)];
    bus.sync_write4(x::GOAL_POSITION, &goals).unwrap();
    std::thread::sleep(std::time::Duration::from_millis(800));
    let replies = bus.sync_read(x::PRESENT_POSITION.address, 4, &ids).unwrap();
    for (r, (_, goal)) in replies.iter().zip(goals) {
        let r = r.as_ref().unwrap();
        assert_eq!(u32::from_le_bytes(r.data[..4].try_into().unwrap()), goal);
    }
    assert_eq!(bus.read(3, x::HARDWARE_ERROR_STATUS).unwrap(), 0);
    stop(child);
}
