//! hvs: hybrid visual servoing of tendon-driven continuum robots.
//!
//! The core (kinematics, camera, render, features, sad, ibvs, dlbvs, hybrid, plant, metrics) is pure and
//! deterministic; time is passed in. The shell (config files, the lockstep runner, reports, the
//! CLI) calls it.

pub mod basin;
pub mod calibrate;
pub mod camera;
pub mod config;
pub mod control;
pub mod cyclictest;
pub mod dataset;
pub mod dlbvs;
pub mod estimators;
pub mod features;
pub mod hybrid;
pub mod ibvs;
pub mod ipc;
pub mod kinematics;
pub mod metrics;
pub mod num;
pub mod plant;
pub mod render;
pub mod replay;
pub mod report;
pub mod rt;
pub mod runtime;
pub mod sad;
pub mod sim;
pub mod v4l2;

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
