//! `hvs camera`: a calibrated camera's geometry from its calibration file (ROS `camera_info` or
//! OpenCV YAML): `project` camera-frame points to pixels, `unproject` pixels to normalised ray
//! coordinates; `calibrate` one from chessboard views. Pixels in OpenCV's and ROS's convention (the top-left pixel's centre at (0, 0)),
//! as the file gives them, so the output compares with OpenCV's directly.

use std::io::{BufRead, Write};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use nalgebra::{Point2, Point3};

use hvs::core::lens::{LensCamera, OPENCV_TO_HVS_PX};
use hvs::io::calibration;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Points `x y z` (camera frame, one per line on stdin) to pixels `u v` on stdout (`none`
    /// behind the camera).
    Project(Geometry),
    /// Pixels `u v` (one per line on stdin) to undistorted normalised coordinates `x/z y/z` on
    /// stdout (`none` where the lens model cannot be inverted).
    Unproject(Geometry),
    /// Calibrate a camera from chessboard views (OpenCV through tools/hvs_tools/calibrate.py):
    /// RMS per view and overall, views above --max-view-rms dropped and named, the parameters'
    /// standard deviations, a coverage PNG, and ROS camera_info YAML camera.toml can name.
    Calibrate(Box<super::camera_calibrate::Args>),
}

#[derive(clap::Args, Debug)]
pub struct Geometry {
    /// The calibration file (ROS camera_info YAML or OpenCV FileStorage YAML).
    #[arg(long)]
    pub calibration: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let (geometry, project) = match &args.command {
        Command::Project(g) => (g, true),
        Command::Unproject(g) => (g, false),
        Command::Calibrate(a) => return super::camera_calibrate::run(a),
    };
    let cam = calibration::load(&geometry.calibration)?;
    let stdin = std::io::stdin().lock();
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for (n, line) in stdin.lines().enumerate() {
        let line = line.context("reading stdin")?;
        if line.trim().is_empty() {
            continue;
        }
        let v = numbers(&line).with_context(|| format!("stdin line {}: `{line}`", n + 1))?;
        let answer = if project {
            project_line(&cam, &v)
        } else {
            unproject_line(&cam, &v)
        }
        .with_context(|| format!("stdin line {}: `{line}`", n + 1))?;
        writeln!(out, "{answer}")?;
    }
    Ok(())
}

fn numbers(line: &str) -> Result<Vec<f64>> {
    line.split_whitespace()
        .map(|t| {
            t.parse::<f64>()
                .with_context(|| format!("`{t}` is not a number"))
        })
        .collect()
}

fn project_line(cam: &LensCamera, v: &[f64]) -> Result<String> {
    let &[x, y, z] = v else {
        bail!("expected x y z, got {} numbers", v.len());
    };
    Ok(match cam.project(&Point3::new(x, y, z)) {
        Some(p) => format!("{:?} {:?}", p.x - OPENCV_TO_HVS_PX, p.y - OPENCV_TO_HVS_PX),
        None => "none".to_string(),
    })
}

fn unproject_line(cam: &LensCamera, v: &[f64]) -> Result<String> {
    let &[u, v] = v else {
        bail!("expected u v, got {} numbers", v.len());
    };
    Ok(
        match cam.unproject(&Point2::new(u + OPENCV_TO_HVS_PX, v + OPENCV_TO_HVS_PX)) {
            Some(n) => format!("{:?} {:?}", n.x, n.y),
            None => "none".to_string(),
        },
    )
}
