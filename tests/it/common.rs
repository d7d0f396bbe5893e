//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use hvs::config::Config;
use hvs::core::features::{FeatureDetector, FeatureParams};
use hvs::core::kinematics::{Tdcr, TendonMm};
use hvs::core::lens::LensCamera;
use hvs::core::render::{Light, Renderer};
use nalgebra::Point2;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn config_dir() -> PathBuf {
    repo().join("rt-config")
}

pub fn scenario(name: &str) -> PathBuf {
    config_dir().join("scenarios").join(name)
}

/// The default world: robot, renderer, detector, light.
pub struct World {
    pub robot: Tdcr,
    pub camera: LensCamera,
    pub renderer: Renderer,
    pub detector: FeatureDetector,
    pub light: Light,
    pub rgb: Vec<u8>,
}

impl World {
    pub fn new() -> Self {
        Self::from_config(&Config::load_dir(&config_dir()).expect("rt-config loads"))
    }

    pub fn from_config(cfg: &Config) -> Self {
        let robot = Tdcr::from(&cfg.robot);
        let camera = cfg.camera.lens();
        let renderer = cfg.renderer();
        let detector =
            FeatureDetector::for_camera(FeatureParams::from(&cfg.controller.features), &camera);
        let rgb = vec![0; renderer.frame_len()];
        Self {
            robot,
            camera,
            renderer,
            detector,
            light: Light::from(&cfg.scene.light),
            rgb,
        }
    }

    pub fn render(&mut self, q: &TendonMm) {
        let pose = self.robot.camera_pose(q);
        self.renderer.render(&pose, &self.light, &mut self.rgb);
    }

    /// True projections of the block's top-face corners (None if one is behind the camera).
    pub fn true_corners(&self, q: &TendonMm) -> Option<[Point2<f64>; 4]> {
        let pose = self.robot.camera_pose(q);
        let world = self.renderer.scene().block_corners_mm();
        let mut out = [Point2::origin(); 4];
        for (o, p) in out.iter_mut().zip(world.iter()) {
            *o = self.camera.project(&pose.inverse_transform_point(p))?;
        }
        Some(out)
    }
}

pub fn tmpdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("hvs-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// rt-config/rt.toml with `extra` appended, written into `dir` (its config_dir made absolute).
pub fn rt_config_with(dir: &Path, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(config_dir().join("rt.toml")).unwrap();
    let abs = format!("config_dir = {:?}", config_dir().display().to_string());
    let text = text.replacen("config_dir = \".\"", &abs, 1);
    assert!(text.contains(&abs), "rt.toml's config_dir line moved");
    let path = dir.join("rt.toml");
    std::fs::write(&path, format!("{text}\n{extra}")).unwrap();
    path
}

/// rt-config/scenarios/`file` with its `iterations` cut to `iterations`, written into a folder
/// of `tag` (its config_dir made absolute, its name kept): a short version of the scenario.
pub fn short_scenario(tag: &str, file: &str, iterations: u32) -> PathBuf {
    let text = std::fs::read_to_string(scenario(file)).unwrap();
    let line = text
        .lines()
        .find(|l| l.starts_with("iterations = "))
        .expect("the scenario has an iterations line")
        .to_string();
    let text = text.replacen(&line, &format!("iterations = {iterations}"), 1);
    assert!(!text.contains("config_dir"), "{file} names its config_dir");
    let abs = format!("config_dir = {:?}\n", config_dir().display().to_string());
    let path = tmpdir(tag).join(file);
    std::fs::write(&path, format!("{abs}{text}")).unwrap();
    path
}

pub fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Runs `cmd` to completion and fails the test, with its stderr, unless it succeeded.
pub fn succeed(cmd: &mut std::process::Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{:?} failed ({}): {}",
        cmd.get_program(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Pids of live processes whose command line contains all of `words`.
pub fn pids_with(words: &[&str]) -> Vec<i32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let zombie = std::fs::read_to_string(entry.path().join("stat"))
            .map(|s| s.contains(") Z "))
            .unwrap_or(true);
        if !zombie && words.iter().all(|w| args.iter().any(|a| a == w)) {
            out.push(pid);
        }
    }
    out
}

/// Parses JSON like `serde_json::from_slice`, but refuses an object that holds a key twice
/// (serde_json keeps the last one silently).
pub fn json_without_duplicates(bytes: &[u8]) -> Result<serde_json::Value, String> {
    use serde::de::{Deserializer, MapAccess, SeqAccess, Visitor};
    struct Strict;
    impl<'de> Visitor<'de> for Strict {
        type Value = serde_json::Value;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("JSON")
        }
        fn visit_bool<E>(self, v: bool) -> Result<Self::Value, E> {
            Ok(v.into())
        }
        fn visit_i64<E>(self, v: i64) -> Result<Self::Value, E> {
            Ok(v.into())
        }
        fn visit_u64<E>(self, v: u64) -> Result<Self::Value, E> {
            Ok(v.into())
        }
        fn visit_f64<E>(self, v: f64) -> Result<Self::Value, E> {
            Ok(v.into())
        }
        fn visit_str<E>(self, v: &str) -> Result<Self::Value, E> {
            Ok(v.into())
        }
        fn visit_unit<E>(self) -> Result<Self::Value, E> {
            Ok(serde_json::Value::Null)
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut v = Vec::new();
            while let Some(x) = seq.next_element_seed(StrictSeed)? {
                v.push(x);
            }
            Ok(v.into())
        }
        fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
            let mut out = serde_json::Map::new();
            while let Some(key) = map.next_key::<String>()? {
                if out.contains_key(&key) {
                    return Err(serde::de::Error::custom(format!("duplicate key `{key}`")));
                }
                let value = map.next_value_seed(StrictSeed)?;
                out.insert(key, value);
            }
            Ok(out.into())
        }
    }
    struct StrictSeed;
    impl<'de> serde::de::DeserializeSeed<'de> for StrictSeed {
        type Value = serde_json::Value;
        fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            d.deserialize_any(Strict)
        }
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    de.deserialize_any(Strict).map_err(|e| e.to_string())
}

/// Every state `hvs run`'s and `hvs monitor`'s status line can show.
pub const CONTROLLER_STATES: [&str; 6] = [
    "waiting",
    "servoing",
    "fallback",
    "holding",
    "safe stop",
    "converged",
];
