//! `hvs camera calibrate`: OpenCV's chessboard detection and calibration, run through
//! `tools/hvs_tools/calibrate.py` (opencv-python-headless, pinned in tools/requirements.txt: a
//! wheel, no build), then the file it wrote read back through hvs's own calibration reader.
//! With `--v4l2 DEV` the views are grabbed live first (`camera_grab`).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The folder of chessboard views (PNG, JPEG, ...; one camera, one resolution). With
    /// --v4l2, where the grabbed views are written (a new or empty folder).
    #[arg(long)]
    pub images: PathBuf,
    /// Grab the views live from this V4L2 camera first, one per prompt on the terminal.
    #[arg(long, requires = "size")]
    pub v4l2: Option<PathBuf>,
    /// With --v4l2: how many views to prompt for (q at a prompt stops early).
    #[arg(long, default_value_t = 15)]
    pub views: usize,
    /// With --v4l2: the size the camera streams and is calibrated at, WIDTHxHEIGHT (camera.toml's
    /// sensor_px), e.g. 2048x1536.
    #[arg(long, value_parser = super::camera_grab::parse_size_px)]
    pub size: Option<(u32, u32)>,
    /// Inner corners COLSxROWS.
    #[arg(long)]
    pub board: String,
    /// The board's square (mm).
    #[arg(long)]
    pub square_mm: f64,
    /// plumb_bob (Brown-Conrady k1, k2, p1, p2, k3) or equidistant (Kannala-Brandt k1..k4).
    #[arg(long, default_value = "plumb_bob")]
    pub model: String,
    /// ROS camera_info YAML to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Every detected corner coloured by its reprojection error (default: OUT with
    /// `-coverage.png`).
    #[arg(long)]
    pub coverage: Option<PathBuf>,
    /// Views whose RMS reprojection error is above this are dropped (px).
    #[arg(long, default_value_t = 1.0)]
    pub max_view_rms: f64,
    /// Fewest views with a board found.
    #[arg(long, default_value_t = 6)]
    pub min_views: u32,
    /// The figures as JSON too.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Python interpreter with tools/requirements.txt installed.
    #[arg(long, default_value = "python3")]
    pub python: String,
}

pub fn run(a: &Args) -> Result<()> {
    if let Some(device) = &a.v4l2 {
        grab_live(device, a)?;
    }
    let coverage = a
        .coverage
        .clone()
        .unwrap_or_else(|| coverage_beside(&a.out));
    let tools = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools");
    let absolute = |p: &Path| std::path::absolute(p).with_context(|| format!("{}", p.display()));
    let mut cmd = Command::new(&a.python);
    cmd.current_dir(&tools)
        .args(["-m", "hvs_tools.calibrate", "--images"])
        .arg(absolute(&a.images)?)
        .args(["--board", &a.board, "--model", &a.model])
        .args(["--square-mm", &a.square_mm.to_string()])
        .args(["--max-view-rms", &a.max_view_rms.to_string()])
        .args(["--min-views", &a.min_views.to_string()])
        .arg("--out")
        .arg(absolute(&a.out)?)
        .arg("--coverage")
        .arg(absolute(&coverage)?);
    if let Some(json) = &a.json {
        cmd.arg("--json").arg(absolute(json)?);
    }
    let status = cmd.status().with_context(|| {
        format!(
            "running {} -m hvs_tools.calibrate (in {})",
            a.python,
            tools.display()
        )
    })?;
    if !status.success() {
        bail!("the calibration failed ({status}); nothing was written");
    }
    // What camera.toml will read: hvs's reader must take the file as written.
    let lens = hvs::io::calibration::load(&a.out)?;
    println!(
        "camera.toml: calibration = \"{}\", sensor_px = [{}, {}]",
        a.out.display(),
        lens.width_px,
        lens.height_px
    );
    Ok(())
}

/// Grabs `--views` views from `device` into `--images`, prompting on stderr.
#[cfg(feature = "v4l2")]
fn grab_live(device: &Path, a: &Args) -> Result<()> {
    let size_px = a.size.context("--v4l2 needs --size WIDTHxHEIGHT")?;
    let mut source = super::camera_grab::V4l2Views::open(device, size_px)?;
    let taken = super::camera_grab::grab_views(
        &mut source,
        a.views,
        &a.images,
        &mut std::io::stdin().lock(),
        &mut std::io::stderr(),
    )?;
    if taken == 0 {
        bail!(
            "no view was taken from {}; nothing to calibrate",
            device.display()
        );
    }
    Ok(())
}

#[cfg(not(feature = "v4l2"))]
fn grab_live(device: &Path, _: &Args) -> Result<()> {
    bail!(
        "{}: this hvs was built without the `v4l2` feature",
        device.display()
    )
}

/// `cam.yaml` -> `cam-coverage.png` beside it.
fn coverage_beside(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .map_or("calibration".into(), |s| s.to_string_lossy().into_owned());
    out.with_file_name(format!("{stem}-coverage.png"))
}
