//! Bad configuration files fail with an error naming the file, the field and the value, and
//! nothing runs (no output folder is written).

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use hvs::config::{Config, ConfigError, Scenario};

/// A copy of rt-config/ in a temporary folder, with `file` replaced by `text`.
fn config_with(tag: &str, file: &str, edit: impl Fn(&str) -> String) -> PathBuf {
    let dir = common::tmpdir(tag);
    let src = common::config_dir();
    std::fs::create_dir_all(dir.join("scenarios")).unwrap();
    for name in ["robot.toml", "camera.toml", "scene.toml", "controller.toml"] {
        std::fs::copy(src.join(name), dir.join(name)).unwrap();
    }
    std::fs::copy(
        src.join("scenarios/ibvs-basin.toml"),
        dir.join("scenarios/ibvs-basin.toml"),
    )
    .unwrap();
    let path = dir.join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    let edited = edit(&text);
    assert_ne!(edited, text, "the edit must change {file}");
    std::fs::write(&path, edited).unwrap();
    dir
}

/// Runs `hvs sim` on the scenario in `dir`; asserts failure, no output, and returns stderr.
fn sim_fails(dir: &Path) -> String {
    let out = dir.join("out");
    let res = Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["sim", "--scenario"])
        .arg(dir.join("scenarios/ibvs-basin.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!res.status.success(), "hvs sim must refuse a bad config");
    assert!(!out.exists(), "nothing may run with a bad config");
    String::from_utf8_lossy(&res.stderr).into_owned()
}

fn assert_names(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error message {msg:?} does not name {p:?}");
    }
}

/// The .toml files below `dir`, its subfolders included.
fn toml_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            toml_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "toml") {
            out.push(path);
        }
    }
}

#[test]
fn the_shipped_configuration_loads() {
    Config::load_dir(&common::config_dir()).unwrap();
    let mut files = Vec::new();
    for dir in ["scenarios", "faults"] {
        toml_files(&common::config_dir().join(dir), &mut files);
    }
    assert!(files.len() > 40, "{} files", files.len());
    for path in files {
        if hvs::config::plan_mode(&path).unwrap() == hvs::config::PlanMode::Rt {
            // A real-process plan: its merged runtime config must load too.
            let plan = hvs::config::RtPlanFile::load(&path).unwrap();
            let (table, _) = plan.merged(&path).unwrap();
            let merged = common::tmpdir("shipped-rt-plan").join(format!("{}.toml", plan.name));
            std::fs::write(&merged, toml::to_string(&table).unwrap()).unwrap();
            hvs::runtime::RuntimeSetup::load(&merged)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            continue;
        }
        Scenario::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
}

#[test]
fn unknown_field_is_rejected() {
    let dir = config_with("unknown", "controller.toml", |t| {
        t.replace("gain = 0.3", "gain = 0.3\ngian = 0.5")
    });
    let err = Config::load_dir(&dir).unwrap_err();
    assert!(matches!(err, ConfigError::Parse { .. }));
    let msg = err.to_string();
    assert_names(&msg, &["controller.toml", "ibvs.gian`", "unknown field"]);
    assert_names(&sim_fails(&dir), &["controller.toml", "ibvs.gian"]);
}

#[test]
fn wrong_type_is_rejected() {
    let dir = config_with("type", "robot.toml", |t| {
        t.replace("length_mm = 500.0", "length_mm = \"five hundred\"")
    });
    let msg = Config::load_dir(&dir).unwrap_err().to_string();
    assert_names(&msg, &["robot.toml", "length_mm", "five hundred"]);
    assert_names(
        &sim_fails(&dir),
        &["robot.toml", "length_mm", "five hundred"],
    );
}

#[test]
fn out_of_range_is_rejected() {
    let dir = config_with("range", "camera.toml", |t| {
        t.replace("hfov_deg = 110.0", "hfov_deg = 200.0")
    });
    let err = Config::load_dir(&dir).unwrap_err();
    assert!(matches!(err, ConfigError::Range { .. }));
    let msg = err.to_string();
    assert_names(&msg, &["camera.toml", "hfov_deg", "200", "10 ..= 170"]);
    assert_names(&sim_fails(&dir), &["camera.toml", "hfov_deg", "200"]);
}

#[test]
fn non_finite_and_nested_values_are_rejected() {
    let dir = config_with("nan", "scene.toml", |t| {
        t.replace("ambient = 0.35", "ambient = nan")
    });
    let msg = Config::load_dir(&dir).unwrap_err().to_string();
    assert_names(&msg, &["scene.toml", "light.ambient", "NaN"]);
    let dir = config_with("start", "scenarios/ibvs-basin.toml", |t| {
        t.replace("start_q_mm = [[1.5, -1.0]]", "start_q_mm = [[1.5, -40.0]]")
    });
    let msg = Scenario::load(&dir.join("scenarios/ibvs-basin.toml"))
        .unwrap_err()
        .to_string();
    assert_names(&msg, &["ibvs-basin.toml", "start_q_mm[0][1]", "-40"]);
}

#[test]
fn missing_file_is_rejected() {
    let dir = config_with("missing", "scene.toml", |t| format!("{t}\n"));
    std::fs::remove_file(dir.join("scene.toml")).unwrap();
    let err = Config::load_dir(&dir).unwrap_err();
    assert!(matches!(err, ConfigError::Io { .. }));
    assert_names(&err.to_string(), &["scene.toml", "cannot read"]);
    assert_names(&sim_fails(&dir), &["scene.toml"]);
}

#[test]
fn missing_field_is_rejected() {
    let dir = config_with("missing-field", "controller.toml", |t| {
        t.replace("depth_mm = 145.0", "")
    });
    let msg = Config::load_dir(&dir).unwrap_err().to_string();
    assert_names(&msg, &["controller.toml", "depth_mm", "missing field"]);
}

#[test]
fn an_adaptive_ibvs_gain_must_shrink_the_step_with_the_error() {
    let edit = |gain: &'static str| {
        move |t: &str| {
            t.replace(
                "interaction = \"current\"",
                &format!("interaction = \"current\"\nadaptive_gain = {gain}"),
            )
        }
    };
    // lambda(x) x would fall again past x = 2 / k: a smaller error asking for a larger step.
    let dir = config_with(
        "adaptive-bad",
        "controller.toml",
        edit("{ at_zero = 0.9, at_infinity = 0.05, slope_at_zero_per_mm = 1.0 }"),
    );
    let msg = Config::load_dir(&dir).unwrap_err().to_string();
    assert_names(
        &msg,
        &["controller.toml", "ibvs.adaptive_gain.at_infinity", "0.05"],
    );
    let dir = config_with(
        "adaptive-ok",
        "controller.toml",
        edit("{ at_zero = 0.6, at_infinity = 0.25, slope_at_zero_per_mm = 0.5 }"),
    );
    let cfg = Config::load_dir(&dir).unwrap();
    assert_eq!(cfg.controller.ibvs.adaptive_gain.unwrap().at_zero, 0.6);
}

#[test]
fn a_bumpless_floor_must_lie_within_the_step_limit() {
    for (name, value) in [("bumpless-zero", "0.0"), ("bumpless-big", "2.5")] {
        let dir = config_with(name, "controller.toml", |t| {
            t.replace(
                "bumpless_floor_mm = 0.01 ",
                &format!("bumpless_floor_mm = {value} "),
            )
        });
        let msg = Config::load_dir(&dir).unwrap_err().to_string();
        assert_names(
            &msg,
            &[
                "controller.toml",
                "hybrid.bumpless_floor_mm",
                value.trim_end_matches(".0"),
            ],
        );
    }
}

#[test]
fn runtime_config_names_a_bad_spin_or_impact() {
    let src = common::config_dir();
    let check = |tag: &str, from: &str, to: &str, parts: &[&str]| {
        let dir = common::tmpdir(tag);
        for name in ["robot.toml", "camera.toml", "scene.toml", "controller.toml"] {
            std::fs::copy(src.join(name), dir.join(name)).unwrap();
        }
        let text = std::fs::read_to_string(src.join("rt-scenario3.toml")).unwrap();
        assert!(text.contains(from), "{from}");
        std::fs::write(dir.join("rt.toml"), text.replace(from, to)).unwrap();
        let msg = hvs::runtime::RuntimeSetup::load(&dir.join("rt.toml"))
            .expect_err("refused")
            .to_string();
        assert_names(&msg, parts);
    };
    check(
        "rt-spin",
        "spin_us = 100 ",
        "spin_us = 1000 ",
        &["rt.toml", "control.spin_us", "1000"],
    );
    check(
        "rt-phase",
        "phase_us = 50 ",
        "phase_us = 1000 ",
        &["rt.toml", "control.phase_us", "1000"],
    );
    check(
        "rt-impact",
        "at_s = 8.0",
        "at_s = -1.0",
        &["rt.toml", "plant.impacts[1].at_s", "-1"],
    );
    check(
        "rt-noise",
        "actuator_noise_sigma_mm = 0.03",
        "actuator_noise_sigma_mm = nan",
        &["rt.toml", "plant.actuator_noise_sigma_mm", "NaN"],
    );
    // Cross-field and lower bounds: the deadline against the frame period, the control rate
    // against the camera's, tiny rates, the command age against the control period, a start
    // pose beyond the tendon limits, a bad emulator fault.
    check(
        "rt-deadline",
        "estimate_deadline_ms = 30.0",
        "estimate_deadline_ms = 40.0",
        &[
            "rt.toml",
            "estimate_deadline_ms",
            "40",
            "frame period (33.3 ms",
        ],
    );
    check(
        "rt-slow-control",
        "control_rate_hz = 1000.0",
        "control_rate_hz = 20.0",
        &[
            "rt.toml",
            "control_rate_hz",
            "20",
            "at least camera_fps (30)",
        ],
    );
    check(
        "rt-tiny-fps",
        "camera_fps = 30.0",
        "camera_fps = 0.001",
        &["rt.toml", "camera_fps", "0.001", "1 ..= 1000"],
    );
    check(
        "rt-command-age",
        "command_max_age_ms = 50.0",
        "command_max_age_ms = 1.5",
        &[
            "rt.toml",
            "command_max_age_ms",
            "1.5",
            "two control periods",
        ],
    );
    check(
        "rt-start",
        "start_q_mm = [10.0, -8.0]",
        "start_q_mm = [10.0, -80.0]",
        &["rt.toml", "plant.start_q_mm[1]", "-80"],
    );
}

#[test]
fn a_bad_emulator_fault_is_named_with_its_field() {
    let src = common::config_dir();
    let dir = common::tmpdir("rt-bad-fault");
    for name in ["robot.toml", "camera.toml", "scene.toml", "controller.toml"] {
        std::fs::copy(src.join(name), dir.join(name)).unwrap();
    }
    let text = std::fs::read_to_string(src.join("rt-dynamixel-faults.toml")).unwrap();
    let bad = text.replace("\"crc@3:300+8\"", "\"crc@three:300\"");
    assert_ne!(bad, text);
    std::fs::write(dir.join("rt.toml"), bad).unwrap();
    let msg = hvs::runtime::RuntimeSetup::load(&dir.join("rt.toml"))
        .expect_err("refused")
        .to_string();
    assert_names(
        &msg,
        &[
            "rt.toml",
            "dynamixel.emulator_faults[1]",
            "crc@three:300",
            "bad servo ID",
        ],
    );
}

#[test]
fn a_frame_fault_without_its_size_or_with_a_bad_window_is_refused() {
    let dir = config_with("sc-fault-size", "scenarios/ibvs-basin.toml", |t| {
        t.to_string() + "\n[[frame_faults]]\nkind = \"late\"\nprobability = 0.5\n"
    });
    let msg = sim_fails(&dir);
    assert_names(&msg, &["ibvs-basin.toml", "frame_faults[0].delay_ms", "0"]);
    let dir = config_with("sc-fault-window", "scenarios/ibvs-basin.toml", |t| {
        t.to_string()
            + "\n[[frame_faults]]\nkind = \"drop\"\nfrom_iteration = 9\nto_iteration = 3\n"
    });
    let msg = sim_fails(&dir);
    assert_names(
        &msg,
        &["ibvs-basin.toml", "frame_faults[0].to_iteration", "3"],
    );
}

#[test]
fn a_scenario_deadline_beyond_its_frame_period_is_refused() {
    let dir = config_with("sc-deadline", "scenarios/ibvs-basin.toml", |t| {
        t.replace("period_s = ", "estimate_deadline_ms = 50.0\nperiod_s = ")
    });
    let msg = sim_fails(&dir);
    assert_names(
        &msg,
        &[
            "ibvs-basin.toml",
            "estimate_deadline_ms",
            "50",
            "frame period",
        ],
    );
}

#[test]
fn an_occlusion_beyond_the_image_is_refused_before_anything_runs() {
    // x + w would overflow u32: refused by the check, never reaching the renderer.
    let dir = config_with("sc-occluder", "scenarios/ibvs-basin.toml", |t| {
        format!("{t}\n[[occlusions]]\nfrom_iteration = 1\nto_iteration = 2\nrect_px = [4294967295, 30, 80, 60]\n")
    });
    let msg = sim_fails(&dir);
    assert_names(
        &msg,
        &[
            "ibvs-basin.toml",
            "occlusions[0].rect_px",
            "4294967295",
            "inside the 224x224 image",
        ],
    );
}

/// rt.toml's `[v4l2]` camera settings: parsed into the controls capture sets (each automatic
/// mode off first); a value out of range or an unknown setting is refused naming the field.
#[test]
fn v4l2_camera_settings_parse_and_bad_ones_are_named() {
    let load = |tag: &str, section: &str| {
        let dir = common::tmpdir(tag);
        let path = common::rt_config_with(&dir, section);
        hvs::runtime::RuntimeSetup::load(&path)
    };
    let ok = load(
        "v4l2-ok",
        "[v4l2]\nexposure_100us = 300\ngain = 2\nwhite_balance_k = 4600\n",
    )
    .expect("loads");
    let s = ok.rt.v4l2;
    assert_eq!(
        (s.exposure_100us, s.gain, s.white_balance_k, s.focus),
        (Some(300), Some(2), Some(4600), None)
    );
    let plan = hvs::io::v4l2::controls::plan(&s);
    let fields: Vec<&str> = plan.iter().map(|c| c.field).collect();
    assert_eq!(
        fields,
        [
            "exposure_100us (auto exposure off)",
            "exposure_100us",
            "gain",
            "white_balance_k (auto white balance off)",
            "white_balance_k"
        ]
    );
    let msg = load("v4l2-range", "[v4l2]\nwhite_balance_k = 99000\n")
        .expect_err("refused")
        .to_string();
    assert_names(&msg, &["rt.toml", "v4l2.white_balance_k", "99000"]);
    let msg = load("v4l2-unknown", "[v4l2]\nexposure_ms = 30\n")
        .expect_err("refused")
        .to_string();
    assert_names(&msg, &["rt.toml", "exposure_ms"]);
}

/// A scenario's `[appearance]` (how a real camera's frames differ from the renderer's) is
/// checked by field: a vignetting that leaves less than a tenth of the light is refused.
#[test]
fn a_scenario_appearance_out_of_range_is_refused() {
    let dir = config_with("sc-appearance", "scenarios/ibvs-basin.toml", |t| {
        format!("{t}\n[appearance]\nexposure = 1.5\nvignetting_corner = 0.05\n")
    });
    let msg = sim_fails(&dir);
    assert_names(
        &msg,
        &["ibvs-basin.toml", "appearance.vignetting_corner", "0.05"],
    );
}
