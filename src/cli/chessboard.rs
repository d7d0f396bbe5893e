//! `hvs render --chessboard COLSxROWS`: seeded calibration views of a chessboard through a
//! calibrated camera, with blur and sensor noise, and the ground truth beside them
//! (`truth.json`: the camera, the board, each view's pose and its inner corners' pixels).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rand::SeedableRng;
use serde_json::json;

use hvs::config::Config;
use hvs::core::lens::{LensCamera, OPENCV_TO_HVS_PX};
use hvs::core::render::chessboard::{self, Chessboard, ViewSpread};

/// The chessboard options of `hvs render`.
#[derive(clap::Args, Debug)]
pub struct BoardArgs {
    /// Render calibration views of a chessboard of COLSxROWS inner corners instead of the
    /// scene (`--out` is then a folder).
    #[arg(long, value_parser = parse_board)]
    pub chessboard: Option<(u32, u32)>,
    /// The board's square (mm).
    #[arg(long, default_value_t = 25.0)]
    pub square_mm: f64,
    /// How many views, and the seed of their poses and noise.
    #[arg(long, default_value_t = 12)]
    pub views: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The camera's calibration file (default: camera.toml's calibrated sensor).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Gaussian blur (sigma, px) and sensor noise (sigma, digital numbers) on every view.
    #[arg(long, default_value_t = 0.0)]
    pub blur_px: f64,
    #[arg(long, default_value_t = 0.0)]
    pub noise_dn: f64,
    /// The board's width as a fraction of the image's, lowest,highest.
    #[arg(long, value_parser = super::parse_pair, default_value = "0.35,0.6")]
    pub board_fraction: (f64, f64),
    /// Largest tilt of the board about its axes, and turn about its normal (degrees).
    #[arg(long, default_value_t = 35.0)]
    pub max_tilt_deg: f64,
    #[arg(long, default_value_t = 20.0)]
    pub max_turn_deg: f64,
}

fn parse_board(s: &str) -> Result<(u32, u32), String> {
    super::parse_by(s, 2..=64, "COLSxROWS, e.g. 9x6", "corner count")
}

/// Renders the views into `out` (created), with `truth.json`.
pub fn run(args: &BoardArgs, board: (u32, u32), cfg: &Config, out: &Path) -> Result<()> {
    let camera = match (&args.calibration, cfg.camera.sensor()) {
        (Some(file), _) => hvs::io::calibration::load(file)?,
        (None, Some(sensor)) => *sensor,
        (None, None) => cfg.camera.lens(),
    };
    check(args)?;
    let board = Chessboard {
        cols: board.0,
        rows: board.1,
        square_mm: args.square_mm,
    };
    let spread = ViewSpread {
        board_fraction: [args.board_fraction.0, args.board_fraction.1],
        max_tilt_deg: args.max_tilt_deg,
        max_turn_deg: args.max_turn_deg,
        margin_fraction: 0.03,
    };
    let Some(poses) = chessboard::view_poses(&board, &camera, &spread, args.views, args.seed)
    else {
        bail!(
            "no pose keeps the whole {}x{} board of {} mm squares in the {}x{} image: a smaller --board-fraction or fewer tilts",
            board.cols, board.rows, board.square_mm, camera.width_px, camera.height_px
        );
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut gray = vec![0u8; camera.pixel_count()];
    let mut scratch = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let bar = indicatif::ProgressBar::new(poses.len() as u64);
    let mut views = Vec::with_capacity(poses.len());
    for (k, pose) in poses.iter().enumerate() {
        chessboard::render(&board, &camera, pose, &mut gray);
        chessboard::gaussian_blur(
            &mut gray,
            camera.width_px as usize,
            args.blur_px,
            &mut scratch,
        );
        hvs::core::render::add_sensor_noise(&mut gray, args.noise_dn, &mut rng);
        let file = format!("view-{k:02}.png");
        hvs::io::png::save_gray_png(&out.join(&file), camera.width_px, camera.height_px, &gray)
            .with_context(|| format!("writing {}", out.join(&file).display()))?;
        views.push(view_truth(&file, &board, &camera, pose));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let truth = json!({
        "pixels": "OpenCV's convention: the top-left pixel's centre at (0, 0)",
        "camera": camera_truth(&camera),
        "board": { "cols": board.cols, "rows": board.rows, "square_mm": board.square_mm },
        "blur_px": args.blur_px,
        "noise_dn": args.noise_dn,
        "seed": args.seed,
        "views": views,
    });
    let path = out.join("truth.json");
    std::fs::write(&path, serde_json::to_string_pretty(&truth)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "wrote {} views of a {}x{} board ({} x {} px) and truth.json to {}",
        poses.len(),
        board.cols,
        board.rows,
        camera.width_px,
        camera.height_px,
        out.display()
    );
    Ok(())
}

fn check(args: &BoardArgs) -> Result<()> {
    let (lo, hi) = args.board_fraction;
    if !(args.square_mm.is_finite() && args.square_mm > 0.0) {
        bail!("--square-mm {} must be positive", args.square_mm);
    }
    if !(0.05..=1.0).contains(&lo) || !(lo..=1.0).contains(&hi) {
        bail!("--board-fraction {lo},{hi}: need 0.05 <= lowest <= highest <= 1");
    }
    if !(0.0..=10.0).contains(&args.blur_px) || !(0.0..=50.0).contains(&args.noise_dn) {
        bail!("--blur-px must be in 0..=10 and --noise-dn in 0..=50");
    }
    if !(1..=500).contains(&args.views) {
        bail!("--views {} must be in 1..=500", args.views);
    }
    Ok(())
}

/// One view's pose (OpenCV's rvec, tvec: board to camera) and its inner corners' pixels.
fn view_truth(
    file: &str,
    board: &Chessboard,
    camera: &LensCamera,
    pose: &nalgebra::Isometry3<f64>,
) -> serde_json::Value {
    let corners: Vec<[f64; 2]> = board
        .corners_mm()
        .iter()
        .filter_map(|p| camera.project(&pose.transform_point(p)))
        .map(|px| [px.x - OPENCV_TO_HVS_PX, px.y - OPENCV_TO_HVS_PX])
        .collect();
    let r = pose.rotation.scaled_axis();
    let t = pose.translation.vector;
    json!({ "file": file, "rvec": [r.x, r.y, r.z], "tvec_mm": [t.x, t.y, t.z], "corners_px": corners })
}

fn camera_truth(camera: &LensCamera) -> serde_json::Value {
    let [fx, fy, cx, cy] = camera.intrinsics.to_opencv();
    let record = hvs::core::lens::CameraRecord::of(camera);
    json!({
        "width_px": camera.width_px, "height_px": camera.height_px,
        "fx": fx, "fy": fy, "cx": cx, "cy": cy,
        "distortion_model": record.distortion, "coefficients": record.coefficients,
    })
}
