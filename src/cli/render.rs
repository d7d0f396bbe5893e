//! `hvs render`: the tip camera's view at a tendon configuration, as PNG; or calibration views
//! of a chessboard (`--chessboard`, [`super::chessboard`]).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use super::{parse_pair, parse_triple};
use hvs::config::Config;
use hvs::core::kinematics::{Tdcr, TendonMm};

/// Render the tip camera's view at a tendon configuration to a PNG.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Tendon displacements q1,q2 in mm (the scene's view; not with --chessboard).
    #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
    pub q: Option<(f64, f64)>,
    /// Configuration directory (robot/camera/scene/controller.toml).
    #[arg(long, default_value = "rt-config")]
    pub config_dir: PathBuf,
    /// Another camera.toml instead of the directory's (e.g. rt-config/lenses/camera-wide-110.toml).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Light position x,y,z in mm (base frame); default from scene.toml.
    #[arg(long, value_parser = parse_triple, allow_hyphen_values = true)]
    pub light: Option<(f64, f64, f64)>,
    /// Point-light intensity (0 = off); default from scene.toml.
    #[arg(long)]
    pub light_intensity: Option<f64>,
    /// Ambient level; default from scene.toml.
    #[arg(long)]
    pub ambient: Option<f64>,
    /// The PNG (default view.png), or with --chessboard the folder (default calibration-views).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub board: super::chessboard::BoardArgs,
}

pub fn run(args: Args) -> Result<()> {
    let Args {
        q,
        config_dir,
        camera,
        light: light_pos,
        light_intensity: intensity,
        ambient,
        out,
        board,
    } = args;
    let mut cfg = Config::load_dir(&config_dir)?;
    if let Some(file) = &camera {
        cfg.camera = hvs::config::CameraConfig::load(file)?;
    }
    if let Some(size) = board.chessboard {
        if q.is_some() {
            bail!("--q renders the scene, --chessboard a board: give one");
        }
        let out = out.unwrap_or_else(|| PathBuf::from("calibration-views"));
        return super::chessboard::run(&board, size, &cfg, &out);
    }
    let Some(q) = q else {
        bail!("--q Q1,Q2 (the tendon displacements to render at) or --chessboard COLSxROWS");
    };
    let out = out.unwrap_or_else(|| PathBuf::from("view.png"));
    let out = out.as_path();
    let robot = Tdcr::from(&cfg.robot);
    let q = TendonMm::new(q.0, q.1);
    if !robot.within_limits(&q) {
        bail!(
            "--q {q:?} mm is outside the tendon limits of +-{} mm (robot.toml tendon_limit_mm)",
            robot.tendon_limit_mm
        );
    }
    let mut light = cfg.light();
    if let Some((x, y, z)) = light_pos {
        light.position_mm = nalgebra::Vector3::new(x, y, z);
    }
    if let Some(i) = intensity {
        if !(0.0..=4.0).contains(&i) {
            bail!("--light-intensity {i} is out of range (allowed 0 ..= 4)");
        }
        light.intensity = i;
    }
    if let Some(a) = ambient {
        if !(0.0..=2.0).contains(&a) {
            bail!("--ambient {a} is out of range (allowed 0 ..= 2)");
        }
        light.ambient = a;
    }
    let camera = cfg.camera.lens();
    let mut renderer = cfg.renderer();
    let mut rgb = vec![0; renderer.frame_len()];
    renderer.render(&robot.camera_pose(&q), &light, &mut rgb);
    hvs::io::png::save_png(out, &camera, &rgb)
        .with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} ({}x{})",
        out.display(),
        camera.width_px,
        camera.height_px
    );
    Ok(())
}
