//! hvs: hybrid visual servoing of tendon-driven continuum robots.
//!
//! The core (kinematics, camera, render, features, sad, ibvs, dlbvs, hybrid, plant, metrics) is pure and
//! deterministic; time is passed in. The shell (config files, the lockstep runner, reports, the
//! CLI) calls it.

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

    pub fn camera() -> crate::core::camera::PinholeCamera {
        crate::core::camera::PinholeCamera::from(&config().camera)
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
