//! The emulated servo bus over a real pseudo-terminal, with the official ROBOTIS SDK as its peer
//! (`tools/hvs_tools/dxl_peer.py`): ping (model 1060) on IDs 1-4, torque enable, write and read
//! Goal Position, GroupSyncWrite then GroupSyncRead, Hardware Error Status, a bad-CRC packet not
//! executed while the next one still answers, and an absent ID that stays silent.

use crate::common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

/// The tests run one at a time: each runs an emulator pacing a 1 Mbaud line and a driver
/// against it, and on two cores several at once starve each other into lost replies.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// A child process killed when the test ends, however it ends.
struct Guard(Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `hvs plant --serial` of `config` on a new pty; its path from the first line it prints.
fn emulator_of(config: &str, instance: &str) -> (Guard, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["plant", "--serial", "--instance", instance, "--config"])
        .arg(common::config_dir().join(config))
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
    (Guard(Some(child)), path)
}

/// The emulator of rt.toml's bus (57600 baud).
fn emulator(instance: &str) -> (Guard, String) {
    emulator_of("rt.toml", instance)
}

/// Sends `signal` to the guarded child and checks that it exits cleanly.
fn end_with(mut guard: Guard, signal: i32) {
    let mut child = guard.0.take().unwrap();
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, signal) };
    let status = child.wait().unwrap();
    assert!(
        status.success(),
        "exits cleanly on signal {signal}: {status}"
    );
}

fn stop(guard: Guard) {
    end_with(guard, libc::SIGTERM);
}

/// A subscriber of `instance`'s servo-state (with its node).
fn servo_state(
    instance: &str,
) -> (
    hvs::runtime::ports::Instance,
    hvs::runtime::ports::Sub<hvs::runtime::ports::ServoStateMsg>,
) {
    use hvs::runtime::ports;
    let (node, _) = ports::Instance::join(instance, 1).unwrap();
    let sub = node.subscriber(ports::topic::SERVO_STATE).unwrap();
    (node, sub)
}

/// The servos at rt.toml's start, (10, -8) mm, to within a tick (0.015 mm).
fn assert_at_start(s: &hvs::runtime::ports::ServoStateMsg) {
    assert!(
        (s.q_mm[0] - 10.0).abs() < 0.02 && (s.q_mm[1] + 8.0).abs() < 0.02,
        "{s:?}"
    );
}

#[test]
fn the_official_sdk_talks_to_the_emulated_servos() {
    let _one = one_at_a_time();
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
    let _one = one_at_a_time();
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

/// `hvs actuate` of rt-dynamixel.toml on the emulator's pty.
fn actuate(instance: &str, port: &str) -> Guard {
    Guard(Some(
        Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args([
                "actuate",
                "--instance",
                instance,
                "--port",
                port,
                "--config",
            ])
            .arg(common::config_dir().join("rt-dynamixel.toml"))
            .spawn()
            .unwrap(),
    ))
}

#[test]
fn the_bridge_publishes_servo_state_and_leaves_the_servos_holding_on_sigint() {
    let _one = one_at_a_time();
    use hvs::core::dynamixel::xl430 as x;
    use hvs::io::dynamixel::{Bus, ReplyTiming};
    let instance = format!("test-servo-bridge-{}", std::process::id());
    let (emu, port) = emulator_of("rt-dynamixel.toml", &instance);
    let bridge = actuate(&instance, &port);
    let (_node, sub) = servo_state(&instance);
    let t0 = std::time::Instant::now();
    let mut last = None;
    while t0.elapsed() < std::time::Duration::from_secs(10) {
        if let Some(s) = sub.receive().unwrap() {
            let s = *s.payload();
            if s.cycle > 50 {
                last = Some(s);
                break;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let s = last.expect("servo-state published");
    assert_at_start(&s);
    // Healthy: not holding, no fault outstanding, no servo error. Not "no bus fault ever": one VM
    // stall beyond the 5 ms reply margin times out the replies of all four servos of a SYNC READ
    // (seen once in fresh-clone-check: bus_faults 4, recovered); exact fault counting is tested
    // with injected faults below.
    assert_eq!(
        (s.holding, s.consecutive_faults, s.hardware_error),
        (0, 0, [0; 4]),
        "{s:?}"
    );
    // SIGINT: the bridge exits; the servos keep their torque on and hold the last goal, and
    // their own Bus Watchdog notices the silent bus.
    end_with(bridge, libc::SIGINT);
    std::thread::sleep(std::time::Duration::from_millis(300));
    let timing = ReplyTiming {
        baud: 1_000_000,
        return_delay_us: 0,
        margin_us: 20_000,
    };
    let mut bus = Bus::open(std::path::Path::new(&port), timing).unwrap();
    for id in [1u8, 2, 3, 4] {
        assert_eq!(bus.read(id, x::TORQUE_ENABLE).unwrap(), 1, "servo {id}");
        assert_eq!(
            bus.read(id, x::BUS_WATCHDOG).unwrap(),
            0xFF,
            "servo {id}: watchdog fired"
        );
    }
    stop(emu);
}

/// `hvs actuate` of `config` on `port`, writing its bus timing to `timing_out`.
fn actuate_of(config: &str, instance: &str, port: &str, timing_out: &std::path::Path) -> Guard {
    Guard(Some(
        Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args(["actuate", "--instance", instance, "--port", port])
            .arg("--timing-out")
            .arg(timing_out)
            .arg("--config")
            .arg(common::config_dir().join(config))
            .spawn()
            .unwrap(),
    ))
}

#[test]
fn injected_bus_faults_are_detected_counted_held_and_recovered_from() {
    let _one = one_at_a_time();
    use hvs::runtime::ports::ServoStateMsg;
    // rt-dynamixel-faults.toml: servo 2 silent, servo 3 corrupt, servo 1 late, 4 cycles each
    // (SYNC READ and retry); an overload of servo 4 (rebooted after 200 ms); then the bus cut
    // for longer than the servos' watchdog. Each one holds, then recovers.
    let config = "rt-dynamixel-faults.toml";
    let instance = format!("test-servo-faults-{}", std::process::id());
    let (emu, port) = emulator_of(config, &instance);
    let timing = std::env::temp_dir().join(format!("{instance}-bus-timing.json"));
    let bridge = actuate_of(config, &instance, &port, &timing);
    let (_node, sub) = servo_state(&instance);
    let (mut held, mut overload, mut last) = (false, false, None::<ServoStateMsg>);
    let t0 = std::time::Instant::now();
    while t0.elapsed() < std::time::Duration::from_secs(30) {
        while let Some(s) = sub.receive().unwrap() {
            let s = *s.payload();
            held |= s.holding != 0;
            overload |= s.hardware_error[3] & 0x20 != 0 && s.holding != 0;
            // Never a wrong position: nothing is commanded, the servos stay at the start.
            assert_at_start(&s);
            last = Some(s);
        }
        if last.is_some_and(|s| s.cycle > 1_500) {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let s = last.expect("servo-state published");
    assert!(s.cycle > 1_500, "{s:?}");
    assert!(held, "4 cycles without servo 2 hold the last command");
    assert!(
        overload,
        "servo 4's overload is seen (alert bit, register 70) and held"
    );
    // 3 x 8 lost replies + a cut of 100 packets (~33 cycles x 4 servos).
    assert!(s.bus_faults >= 120, "{s:?}");
    assert!(s.retries >= 12, "{s:?}");
    // Servo 4 rebooted and re-armed; the four watchdogs that fired in the cut re-armed.
    assert!(s.recoveries >= 5, "{s:?}");
    assert_eq!(
        (s.holding, s.consecutive_faults, s.hardware_error),
        (0, 0, [0; 4]),
        "recovered: {s:?}"
    );
    end_with(bridge, libc::SIGINT);
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&timing).unwrap()).unwrap();
    let _ = std::fs::remove_file(&timing);
    // drop, crc, delay, hwerror, disconnect: five separate holds.
    assert!(run["holds"].as_u64().unwrap() >= 5, "{run}");
    assert!(run["holding_cycles"].as_u64().unwrap() >= 5 * 2, "{run}");
    assert_eq!(run["bus_faults"].as_u64(), Some(s.bus_faults), "{run}");
    assert!(run["cycle_us"]["p50"].as_f64().unwrap() > 0.0, "{run}");
    stop(emu);
}

#[test]
fn hvs_servo_scans_reads_writes_moves_and_reboots_the_emulated_servos() {
    let _one = one_at_a_time();
    let instance = format!("test-servo-cli-{}", std::process::id());
    let (emu, port) = emulator_of("rt-dynamixel.toml", &instance);
    let servo = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args(["servo", "--port", &port, "--baud", "1000000"])
            .args(["--margin-us", "5000"])
            .args(args)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let (ok, text) = servo(&["scan", "--first", "0", "--last", "12"]);
    assert!(ok, "{text}");
    let rows: Vec<&str> = text.lines().filter(|l| l.contains("XL430-W250")).collect();
    assert_eq!(rows.len(), 4, "IDs 1-4 and no other: {text}");
    assert!(
        rows[1].trim_start().starts_with("2 ") && rows[1].contains("position"),
        "{text}"
    );
    assert!(text.contains("4 servo(s)"), "{text}");
    let (ok, text) = servo(&["move", "2", "1600"]);
    assert!(ok && text.contains("servo 2: at 1600"), "{text}");
    let (ok, text) = servo(&["read", "2", "present_position"]);
    assert!(ok && text.contains("Present Position = 1600"), "{text}");
    // EEPROM is write-locked while torque is on: the servo's refusal, and why.
    let (ok, text) = servo(&["write", "2", "max_position_limit", "3000"]);
    assert!(!ok && text.contains("EEPROM"), "{text}");
    let (ok, text) = servo(&["move", "2", "5000"]);
    assert!(
        !ok && text.contains("outside its position limits"),
        "{text}"
    );
    let (ok, text) = servo(&["reboot", "2"]);
    assert!(ok, "{text}");
    let (ok, text) = servo(&["read", "2", "torque_enable"]);
    assert!(ok && text.contains("Torque Enable = 0"), "{text}");
    let (ok, text) = servo(&["ping", "7"]);
    assert!(!ok && text.contains("no reply from servo 7"), "{text}");
    stop(emu);
}

#[test]
fn the_servo_bench_measures_a_bus_cycle_no_faster_than_its_wire_time() {
    let _one = one_at_a_time();
    let out = common::tmpdir("bench-servo");
    let status = Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["bench", "servo", "--cycles", "40", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let v: serde_json::Value =
        serde_json::from_slice(&common::read(&out.join("bench-servo.json"))).unwrap();
    let rates = v.as_array().unwrap();
    assert_eq!(rates.len(), 2, "57600 and 1000000 baud: {v}");
    for r in rates {
        // 4 x (SYNC WRITE entry + status packet) + the two requests: 112 bytes.
        assert_eq!(r["wire_bytes"], 112, "{r}");
        let ratio = r["p50_over_bound"].as_f64().unwrap();
        // The emulator paces the line like a real half-duplex bus: never faster than the wire.
        assert!((1.0..20.0).contains(&ratio), "{r}");
        assert!(r["failed_cycles"].as_u64().unwrap() < 40, "{r}");
    }
}

#[test]
fn the_bridge_holds_a_stale_command_and_follows_again_when_commands_are_fresh() {
    use hvs::runtime::ports::{CommandMsg, CommandWriter};
    use std::time::{Duration, Instant};
    let _one = one_at_a_time();
    let instance = format!("test-servo-stale-{}", std::process::id());
    let (emu, port) = emulator_of("rt-dynamixel.toml", &instance);
    let _bridge = actuate(&instance, &port);
    let (node, sub) = servo_state(&instance);
    let command = |cycle, q1| CommandMsg {
        cycle,
        t_ns: hvs::runtime::rt::monotonic_ns(),
        q_mm: [q1, -8.0],
    };
    let mut writer = CommandWriter::create(&node, command(0, 10.0)).unwrap();
    // Drives the board for `for_s` at q1 (fresh stamps every 2 ms, or none when `silent`) and
    // returns every servo-state seen and the longest pause between two of its writes (ms).
    let mut cycle = 0;
    let mut drive = |writer: &mut CommandWriter, q1: f64, for_s: f64, silent: bool| {
        let (t0, mut seen) = (Instant::now(), Vec::new());
        let (mut last_write, mut longest_pause_ms) = (Instant::now(), 0.0f64);
        while t0.elapsed() < Duration::from_secs_f64(for_s) {
            if !silent {
                cycle += 1;
                writer.write(command(cycle, q1));
                longest_pause_ms = longest_pause_ms.max(last_write.elapsed().as_secs_f64() * 1e3);
                last_write = Instant::now();
            }
            while let Some(s) = sub.receive().unwrap() {
                seen.push(*s.payload());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        (seen, longest_pause_ms)
    };
    // While commands are fresh the watchdog never fires, unless this process itself was kept
    // off the CPU for most of the limit (a loaded VM); a hold then comes only from the bus
    // (replies lost to the emulator's scheduling), never from the command.
    let (seen, longest_pause_ms) = drive(&mut writer, 10.5, 1.5, false);
    let s = *seen.last().expect("servo-state");
    assert!((s.q_mm[0] - 10.5).abs() < 0.02, "follows: {s:?}");
    let rt_file = common::config_dir().join("rt-dynamixel.toml");
    let command_max_age_ms = hvs::runtime::RuntimeSetup::load(&rt_file)
        .unwrap()
        .rt
        .command_max_age_ms;
    for s in &seen {
        assert!(
            s.command_stale == 0 || longest_pause_ms > 0.8 * command_max_age_ms,
            "flagged stale while written every {longest_pause_ms:.1} ms at most: {s:?}"
        );
        let bus_hold = s.consecutive_faults > 0 || s.hardware_error != [0; 4];
        assert!(
            s.holding == 0 || s.command_stale != 0 || bus_hold,
            "held without a stale command or a bus fault: {s:?}"
        );
    }
    // control "dies": no fresh command for 0.4 s (rt.toml: command_max_age_ms = 50).
    let (seen, _) = drive(&mut writer, 10.5, 0.4, true);
    let s = *seen.last().unwrap();
    assert_eq!(
        (s.command_stale, s.holding),
        (1, 1),
        "held and flagged: {s:?}"
    );
    assert!(
        (s.q_mm[0] - 10.5).abs() < 0.02,
        "holds the last goal: {s:?}"
    );
    // Fresh commands again: the bridge opens the board again and follows.
    let (seen, _) = drive(&mut writer, 11.0, 1.5, false);
    let s = *seen.last().unwrap();
    assert_eq!((s.command_stale, s.holding), (0, 0), "{s:?}");
    assert!((s.q_mm[0] - 11.0).abs() < 0.02, "follows again: {s:?}");
    stop(emu);
}
