//! hvs: hybrid visual servoing of tendon-driven continuum robots.
//!
//! Layers: `core` uses none of the others, `config` only `core`; `io`, `sim` and `runtime` are
//! the shell around them.
//! - [`core`]: pure and deterministic, time passed in: kinematics, camera, render, features,
//!   SAD, IBVS, DLBVS, estimators, Algorithm 1 and the freshness arbiter (`hybrid`), the control
//!   task (`control`), the plant's disturbances, metrics.
//! - [`config`]: `rt-config/` TOML files with field-level errors, converted into core parameters.
//! - [`io`]: files and devices: reports, recordings, PNG, DLBVS model files, the V4L2 camera.
//! - [`sim`]: the lockstep simulator (the core's control task under a simulated clock) and what
//!   is built on it: basin, calibration, dataset, sweep.
//! - [`runtime`]: the real-time processes over iceoryx2 shared memory and their supervisor.
//!
//! The `hvs` binary (`src/main.rs`, `src/cli/`) parses the command line and holds the
//! benchmarks.

pub mod config;
pub mod core;
pub mod io;
pub mod runtime;
pub mod sim;

#[cfg(test)]
pub(crate) mod testutil {
    use std::path::{Path, PathBuf};

    /// The repository's `rt-config/` directory.
    pub fn config_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config")
    }

    pub fn config() -> crate::config::Config {
        crate::config::Config::load_dir(&config_dir()).expect("rt-config/ loads")
    }

    // Core-typed fixtures of the repository's configuration, for the core's unit tests.

    pub fn robot() -> crate::core::kinematics::Tdcr {
        crate::core::kinematics::Tdcr::from(&config().robot)
    }

    pub fn camera() -> crate::core::lens::LensCamera {
        config().camera.lens()
    }

    pub fn scene() -> crate::core::render::Scene {
        let cfg = config();
        crate::core::render::Scene::new(&(&cfg.scene).into(), cfg.robot.length_mm)
    }

    pub fn renderer() -> crate::core::render::Renderer {
        config().renderer()
    }

    pub fn light() -> crate::core::render::Light {
        config().light()
    }
}
