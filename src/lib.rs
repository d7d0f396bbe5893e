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
}
