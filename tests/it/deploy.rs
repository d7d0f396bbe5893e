//! The deployment files of `rt-config/deploy/`: the systemd unit verifies, the udev rules
//! parse, and what docs/deploy.md and the unit name exists.

use crate::common;

use std::process::Command;

fn deploy(name: &str) -> String {
    String::from_utf8(common::read(
        &common::config_dir().join("deploy").join(name),
    ))
    .unwrap()
}

fn have(tool: &str) -> bool {
    Command::new(tool).arg("--version").output().is_ok()
}

/// The unit as installed (docs/deploy.md: hvs in /opt/hvs) with /opt/hvs replaced by this
/// build, through `systemd-analyze verify`.
#[test]
fn the_systemd_unit_verifies() {
    let unit = deploy("hvs.service");
    for key in [
        "LimitRTPRIO=99",
        "LimitMEMLOCK=infinity",
        "AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK",
        "CPUAffinity=0",
        "KillMode=mixed",
    ] {
        assert!(unit.lines().any(|l| l == key), "{key} missing");
    }
    if !have("systemd-analyze") {
        eprintln!("skipped: systemd-analyze is not installed (the unit's keys were checked)");
        return;
    }
    let exe = env!("CARGO_BIN_EXE_hvs");
    let repo = common::repo();
    let installed = unit
        .replace("/opt/hvs/hvs", exe)
        .replace("/opt/hvs", &repo.display().to_string());
    let dir = common::tmpdir("deploy-unit");
    let path = dir.join("hvs.service");
    std::fs::write(&path, installed).unwrap();
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "systemd-analyze verify: {err}");
    assert!(
        !err.contains("hvs.service:"),
        "warnings about the unit: {err}"
    );
}

/// Each rule is comma-separated `KEY[{attr}] op "value"` pairs with udev's operators; with
/// udevadm installed, `udevadm verify` too.
#[test]
fn the_udev_rules_parse() {
    let rules = deploy("99-hvs.rules");
    let ops = ["==", "!=", "+=", "-=", ":=", "="];
    let mut n = 0;
    for (i, line) in rules.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        n += 1;
        for pair in line.split(", ") {
            let op = ops
                .iter()
                .find_map(|op| pair.find(op).map(|at| (at, *op)))
                .unwrap_or_else(|| panic!("line {}: no operator in {pair:?}", i + 1));
            let (key, value) = (&pair[..op.0], &pair[op.0 + op.1.len()..]);
            assert!(
                key.chars()
                    .all(|c| c.is_ascii_uppercase() || "{}_abcdefghijklmnopqrstuvwxyz".contains(c)),
                "line {}: key {key:?}",
                i + 1
            );
            assert!(
                value.len() >= 2 && value.starts_with('"') && value.ends_with('"'),
                "line {}: value {value:?} not quoted",
                i + 1
            );
        }
    }
    assert_eq!(n, 4, "the four rules");
    assert!(rules.contains("ATTR{latency_timer}=\"1\""));
    if !have("udevadm") {
        eprintln!("skipped udevadm verify: udevadm is not installed");
        return;
    }
    let dir = common::tmpdir("deploy-udev");
    let path = dir.join("99-hvs.rules");
    std::fs::write(&path, &rules).unwrap();
    let out = Command::new("udevadm")
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "udevadm verify: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_deployment_guide_names_files_that_exist() {
    let guide = String::from_utf8(common::read(&common::repo().join("docs/deploy.md"))).unwrap();
    for file in ["hvs.service", "99-hvs.rules", "kernel-cmdline.md"] {
        assert!(
            guide.contains(file),
            "docs/deploy.md does not mention {file}"
        );
        assert!(common::config_dir().join("deploy").join(file).is_file());
    }
    for plan in guide
        .split_whitespace()
        .filter(|w| w.contains("rt-config/faults/"))
    {
        let path = plan.trim_matches(|c: char| c == '`' || c == '(' || c == ')' || c == '.');
        let path = path.trim_end_matches(".toml").to_string() + ".toml";
        assert!(
            common::repo().join(&path).is_file(),
            "{path} in docs/deploy.md"
        );
    }
}
