//! What V4L2 cameras this machine has and what each offers (`hvs camera list`, `hvs camera
//! controls`): device nodes, their driver and card, pixel formats with frame sizes and rates,
//! and their controls with ranges and current values. Read-only: nothing is set or streamed.

use std::path::{Path, PathBuf};

use v4l::video::Capture;
use v4l::Device;

use super::{FourCc, V4l2Error};

/// The `/dev/video*` nodes, sorted (none on a machine without a camera).
pub fn video_nodes() -> Vec<PathBuf> {
    let mut nodes: Vec<PathBuf> = std::fs::read_dir("/dev")
        .into_iter()
        .flatten()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with("video"))
        .map(|e| e.path())
        .collect();
    nodes.sort();
    nodes
}

/// One pixel format of a device: its code, the driver's name for it, and each frame size with
/// its frame intervals (as the driver lists them: `WxH` or a range, `1/30` or a range).
#[derive(Debug, Clone, PartialEq)]
pub struct FormatListing {
    pub fourcc: FourCc,
    pub description: String,
    pub sizes: Vec<(String, Vec<String>)>,
}

/// A device node: its driver, card and bus, whether it captures video, and its formats.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceListing {
    pub path: PathBuf,
    pub driver: String,
    pub card: String,
    pub bus: String,
    pub captures: bool,
    pub formats: Vec<FormatListing>,
}

fn io_err<'a>(path: &'a Path, op: &'static str) -> impl Fn(std::io::Error) -> V4l2Error + 'a {
    move |source| V4l2Error::Io {
        device: path.to_path_buf(),
        op,
        source,
    }
}

fn open(path: &Path) -> Result<Device, V4l2Error> {
    Device::with_path(path).map_err(|source| V4l2Error::Open {
        device: path.to_path_buf(),
        source,
    })
}

/// What `path` is and streams.
pub fn describe(path: &Path) -> Result<DeviceListing, V4l2Error> {
    let dev = open(path)?;
    let caps = dev.query_caps().map_err(io_err(path, "VIDIOC_QUERYCAP"))?;
    let captures = caps
        .capabilities
        .contains(v4l::capability::Flags::VIDEO_CAPTURE);
    let mut formats = Vec::new();
    if captures {
        for desc in dev
            .enum_formats()
            .map_err(io_err(path, "VIDIOC_ENUM_FMT"))?
        {
            let sizes = dev
                .enum_framesizes(desc.fourcc)
                .map_err(io_err(path, "VIDIOC_ENUM_FRAMESIZES"))?;
            let mut listed = Vec::new();
            for size in sizes {
                let rates = match &size.size {
                    v4l::framesize::FrameSizeEnum::Discrete(d) => dev
                        .enum_frameintervals(desc.fourcc, d.width, d.height)
                        .map_err(io_err(path, "VIDIOC_ENUM_FRAMEINTERVALS"))?
                        .iter()
                        .map(|i| i.interval.to_string())
                        .collect(),
                    v4l::framesize::FrameSizeEnum::Stepwise(_) => Vec::new(),
                };
                listed.push((size.size.to_string(), rates));
            }
            formats.push(FormatListing {
                fourcc: FourCc(u32::from(desc.fourcc)),
                description: desc.description,
                sizes: listed,
            });
        }
    }
    Ok(DeviceListing {
        path: path.to_path_buf(),
        driver: caps.driver,
        card: caps.card,
        bus: caps.bus,
        captures,
        formats,
    })
}

/// One control of a device: its name and id, range, step, default and current value (None for
/// a button, a class heading or a value the driver would not read back).
#[derive(Debug, Clone, PartialEq)]
pub struct ControlListing {
    pub id: u32,
    pub name: String,
    pub kind: String,
    pub minimum: i64,
    pub maximum: i64,
    pub step: u64,
    pub default: i64,
    pub value: Option<i64>,
}

/// The controls of `path`.
pub fn controls(path: &Path) -> Result<Vec<ControlListing>, V4l2Error> {
    let dev = open(path)?;
    let described = dev
        .query_controls()
        .map_err(io_err(path, "VIDIOC_QUERY_EXT_CTRL"))?;
    Ok(described
        .into_iter()
        .map(|d| {
            let value = match dev.control(d.id).map(|c| c.value) {
                Ok(v4l::control::Value::Integer(v)) => Some(v),
                Ok(v4l::control::Value::Boolean(b)) => Some(i64::from(b)),
                _ => None,
            };
            ControlListing {
                id: d.id,
                name: d.name,
                kind: d.typ.to_string(),
                minimum: d.minimum,
                maximum: d.maximum,
                step: d.step,
                default: d.default,
                value,
            }
        })
        .collect())
}
