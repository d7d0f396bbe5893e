//! `hvs dataset`: generates (or resumes) the DLBVS training set.

use std::path::{Path, PathBuf};

use anyhow::Result;

use super::progress_bar;
use hvs::config::Config;
use hvs::core::kinematics::Tdcr;

/// Generate (or resume) the DLBVS training set: the paper's spiral plus random-target samples,
/// with moving-light shadows and black occlusions (format: see src/sim/dataset.rs).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset configuration.
    #[arg(long, default_value = "rt-config/dataset.toml")]
    pub config: PathBuf,
    /// Directory of robot/camera/scene/controller.toml (default: the config's directory).
    #[arg(long)]
    pub config_dir: Option<PathBuf>,
    /// Output folder; an unfinished dataset there is resumed.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        config,
        config_dir,
        out,
    } = args;
    let (config, out) = (config.as_path(), out.as_path());
    let ds: hvs::config::DatasetConfig = hvs::config::load_validated(config)?;
    let dir = config_dir.unwrap_or_else(|| config.parent().unwrap_or(Path::new(".")).to_path_buf());
    let cfg = Config::load_dir(&dir)?;
    let robot = Tdcr::from(&cfg.robot);
    let camera = cfg.camera.lens();
    let mut renderer = cfg.renderer();
    let plan = hvs::sim::dataset::Plan::new(ds, camera.width_px, camera.height_px);
    let bar = progress_bar(plan.count(), "dataset");
    let rendered = hvs::sim::dataset::generate(
        out,
        &plan,
        &mut renderer,
        &robot,
        &cfg.light(),
        |done, _| bar.set_position(done),
    )?;
    bar.finish_and_clear();
    println!(
        "dataset {}: {} samples ({} rendered now, {} resumed), {} targets, {}x{} RGB",
        out.display(),
        plan.count(),
        rendered,
        plan.count() - rendered,
        plan.targets_mm.len(),
        camera.width_px,
        camera.height_px
    );
    Ok(())
}
