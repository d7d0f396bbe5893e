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
    /// The V4L2 cameras of this machine: driver, card, bus, and each pixel format with its
    /// frame sizes and rates (says so, and succeeds, when there is none).
    List,
    /// A V4L2 camera's controls (exposure, gain, white balance, focus, ...): id, type, range,
    /// step, default and current value.
    Controls(Device),
    /// One frame of a V4L2 camera at --size, as a PNG.
    Snapshot(Snapshot),
}

#[derive(clap::Args, Debug)]
pub struct Device {
    /// The device node, e.g. /dev/video0.
    #[arg(long)]
    pub v4l2: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct Snapshot {
    #[command(flatten)]
    pub device: Device,
    /// The size to stream at (refused if the driver streams another).
    #[arg(long, value_parser = super::camera_grab::parse_size_px)]
    pub size: (u32, u32),
    #[arg(long)]
    pub out: PathBuf,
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
        Command::List => return list(),
        Command::Controls(d) => return controls(&d.v4l2),
        Command::Snapshot(s) => return snapshot(s),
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

/// `hvs camera list`.
#[cfg(feature = "v4l2")]
fn list() -> Result<()> {
    use hvs::io::v4l2::inventory;
    let nodes = inventory::video_nodes();
    if nodes.is_empty() {
        println!("no V4L2 camera on this machine (no /dev/video* node)");
        return Ok(());
    }
    for node in nodes {
        match inventory::describe(&node) {
            Ok(d) => {
                let what = if d.captures {
                    ""
                } else {
                    " (no video capture)"
                };
                println!(
                    "{}: {} ({}, {}){what}",
                    d.path.display(),
                    d.card,
                    d.driver,
                    d.bus
                );
                for f in &d.formats {
                    println!("  {} {}", f.fourcc, f.description);
                    for (size, rates) in &f.sizes {
                        println!("    {size}  {}", rates.join(" "));
                    }
                }
            }
            // A node that is not a camera, or one in use, does not end the listing.
            Err(e) => println!("{}: {:#}", node.display(), anyhow::Error::new(e)),
        }
    }
    Ok(())
}

/// `hvs camera controls --v4l2 DEV`.
#[cfg(feature = "v4l2")]
fn controls(device: &std::path::Path) -> Result<()> {
    let listed = hvs::io::v4l2::inventory::controls(device)?;
    if listed.is_empty() {
        println!("{}: no controls", device.display());
    }
    for c in listed {
        let value = c.value.map_or("-".to_string(), |v| v.to_string());
        println!(
            "{:<36} id {:#010x} {:<10} {}..={} step {} default {} value {value}",
            c.name, c.id, c.kind, c.minimum, c.maximum, c.step, c.default
        );
    }
    Ok(())
}

/// `hvs camera snapshot --v4l2 DEV --size WxH --out FILE`.
#[cfg(feature = "v4l2")]
fn snapshot(s: &Snapshot) -> Result<()> {
    use super::camera_grab::{V4l2Views, ViewSource};
    let mut camera = V4l2Views::open(&s.device.v4l2, s.size)?;
    let (w, h) = s.size;
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    camera.grab(&mut rgb)?;
    hvs::io::png::save_rgb_png(&s.out, w, h, &rgb)
        .with_context(|| format!("writing {}", s.out.display()))?;
    println!(
        "{}: {w}x{h} frame written to {}",
        s.device.v4l2.display(),
        s.out.display()
    );
    Ok(())
}

#[cfg(not(feature = "v4l2"))]
fn list() -> Result<()> {
    bail!("hvs was built without the cargo feature v4l2 (V4L2 cameras)")
}

#[cfg(not(feature = "v4l2"))]
fn controls(_: &std::path::Path) -> Result<()> {
    list()
}

#[cfg(not(feature = "v4l2"))]
fn snapshot(_: &Snapshot) -> Result<()> {
    list()
}
