//! A V4L2 camera as a frame source (DESIGN.md "Real-time runtime": capture sources).
//!
//! Two parts:
//!
//! - **Conversion** (`convert.rs`; always compiled, pure, tested in CI): [`yuyv_to_rgb_into`] and
//!   [`rgb24_to_rgb_into`] turn one camera frame into the controller's RGB8 image. The source is
//!   centre-cropped to the destination's aspect ratio (the full height of a 4:3 frame for a square
//!   destination) and resampled **bilinearly** with pixel-centre alignment (the output pixel
//!   centre `d + 0.5` maps to `(d + 0.5) crop / n - 0.5` in the crop, edge taps clamped: the
//!   usual half-pixel-centre convention), in integer arithmetic (16.16 fixed-point positions,
//!   8-bit weights), so the result is deterministic. Two taps per axis whatever the scale: a
//!   480 -> 224 reduction samples rather than averages (fine detail can alias). YUYV is read as
//!   BT.601 limited range (Y 16..235, U/V 16..240) whatever the driver reports as its
//!   quantisation; Y, U and V are interpolated first, then converted and clamped once per output
//!   pixel. Each pixel takes the U/V pair of its own two-pixel group (no chroma interpolation
//!   within a pair).
//! - **Device** (`device.rs`; `V4l2Camera`, behind the cargo feature `v4l2`): memory-mapped
//!   streaming capture on the [`v4l`](https://crates.io/crates/v4l) crate (0.14; its default
//!   `v4l2` backend generates the kernel bindings with bindgen at build time, so the build needs
//!   libclang, Debian `libclang1-14`). Everything is set up in `V4l2Camera::open`;
//!   `V4l2Camera::capture_into` allocates nothing on success and converts straight from the
//!   driver's mapped buffer into the caller's frame (e.g. the shared-memory sample that
//!   `ipc::publish_frame` hands its `fill` closure): the conversion is the only pass over the
//!   pixels.
//!
//! What the device part adds to the crate: format negotiation (YUYV if the device lists it,
//! else RGB24, else MJPEG; MJPEG first with rt.toml's `[v4l2] prefer_mjpeg`, decoded by
//! [`MjpegDecoder`]), checks of the negotiated format, a timeout of its own (`poll` on the device
//! before each `CaptureStream::next`, which is called only once a frame is ready: the crate's
//! own timeout leaves its stream requeueing a buffer twice), the timestamp policy and the
//! checks of each frame (V4L2_BUF_FLAG_ERROR, `bytesused`).
//!
//! Known limits of `v4l` 0.14 (the crate panics where one might expect an error; not worked
//! around here):
//!
//! - Teardown: dropping the stream panics if VIDIOC_STREAMOFF fails with anything but ENODEV
//!   (an unplugged camera is fine), dropping its buffers likewise if `munmap` or
//!   VIDIOC_REQBUFS(0) fails, and closing the device `unwrap`s `close`.
//! - Values from the driver are trusted: the negotiated format (`set_format` reads it back with
//!   VIDIOC_G_FMT) `expect`s a field order, colorspace, quantisation and transfer function the
//!   crate knows (e.g. the deprecated V4L2_COLORSPACE_BT878 = 4, or a value newer than the crate,
//!   panics); driver, card, bus and format description strings that are not UTF-8 panic; the
//!   buffer index of VIDIOC_DQBUF indexes the crate's arrays unchecked.
//! - The capabilities are read from `device_caps` only (an old driver that does not set
//!   V4L2_CAP_DEVICE_CAPS looks like no capture device), and a failing VIDIOC_ENUM_FMT reads as
//!   "no formats".
//! - The crate does not retry on EINTR; `V4l2Camera` retries where that is safe (see
//!   `capture_into`).

use std::fmt;
use std::io;
use std::path::PathBuf;

pub mod controls;
mod convert;
#[cfg(feature = "v4l2")]
mod device;
#[cfg(feature = "v4l2")]
pub mod inventory;
mod mjpeg;

pub use convert::{rgb24_to_rgb_into, yuyv_to_rgb_into};
#[cfg(feature = "v4l2")]
pub use device::{CameraFormat, CapturedFrame, ControlSet, V4l2Camera};
pub use mjpeg::{decode_scale, MjpegDecoder, MjpegError};

/// A V4L2 pixel format code (`v4l2_fourcc(a, b, c, d)` = `a | b << 8 | c << 16 | d << 24`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FourCc(pub u32);

impl FourCc {
    pub const YUYV: Self = Self::new(b"YUYV");
    /// V4L2_PIX_FMT_RGB24.
    pub const RGB3: Self = Self::new(b"RGB3");
    /// V4L2_PIX_FMT_MJPEG.
    pub const MJPG: Self = Self::new(b"MJPG");

    pub const fn new(code: &[u8; 4]) -> Self {
        Self(u32::from_le_bytes(*code))
    }

    /// The four characters, `.` for a byte that is not printable ASCII.
    fn write_code(self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for b in self.0.to_le_bytes() {
            let c = if b.is_ascii_graphic() || b == b' ' {
                char::from(b)
            } else {
                '.'
            };
            write!(f, "{c}")?;
        }
        Ok(())
    }
}

impl fmt::Display for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.write_code(f)?;
        write!(f, " ({:#010x})", self.0)
    }
}

/// The pixel formats a device lists (VIDIOC_ENUM_FMT), displayed as `MJPG, H264`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FourCcList(pub Vec<FourCc>);

impl fmt::Display for FourCcList {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return write!(f, "none");
        }
        for (i, code) in self.0.iter().enumerate() {
            if i > 0 {
                write!(f, ", ")?;
            }
            code.write_code(f)?;
        }
        Ok(())
    }
}

/// Errors of the V4L2 source and of the frame conversion. Device errors name the device and the
/// operation; an OS error is kept as the [`source`](std::error::Error::source) (not repeated in
/// the message: print the chain, e.g. with anyhow's `{:#}`).
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    #[error("{device}: cannot open")]
    Open {
        device: PathBuf,
        #[source]
        source: io::Error,
    },
    /// A call into the device failed; `op` names the ioctl(s) or system call.
    #[error("{device}: {op} failed")]
    Io {
        device: PathBuf,
        op: &'static str,
        #[source]
        source: io::Error,
    },
    #[error(
        "{device}: not a video capture device with streaming I/O (device capabilities \
         {caps:#010x}; V4L2_CAP_VIDEO_CAPTURE and V4L2_CAP_STREAMING are needed)"
    )]
    NotCapture { device: PathBuf, caps: u32 },
    /// The device lists neither YUYV nor RGB24.
    #[error("{device}: offers pixel formats {offered}; YUYV, RGB3 or MJPG is needed")]
    NoFormat {
        device: PathBuf,
        offered: FourCcList,
    },
    /// VIDIOC_S_FMT answered with a pixel format other than the one asked for and not usable.
    #[error(
        "{device}: asked for pixel format {wanted}, the driver set {got} \
         (supported: YUYV, RGB3)"
    )]
    Format {
        device: PathBuf,
        wanted: FourCc,
        got: FourCc,
    },
    /// A value the driver returned that this source cannot work with.
    #[error("{device}: the driver returned {field} = {value}, {requirement}")]
    Driver {
        device: PathBuf,
        field: &'static str,
        value: u64,
        requirement: &'static str,
    },
    #[error("{device}: the driver granted fewer than 2 buffers (VIDIOC_REQBUFS)")]
    TooFewBuffers { device: PathBuf },
    #[error("{device}: poll failed")]
    Poll {
        device: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error(
        "{device}: poll reported revents {revents:#06x} without a frame \
         (POLLERR: not streaming or no buffer queued)"
    )]
    PollEvents { device: PathBuf, revents: i16 },
    #[error("{device}: no frame within {ms} ms")]
    Timeout { device: PathBuf, ms: i32 },
    /// Requeueing the previous buffer or dequeueing the ready one failed; the stream is stopped
    /// (later captures give [`V4l2Error::Stopped`]).
    #[error("{device}: VIDIOC_QBUF/VIDIOC_DQBUF of the next frame failed; capture stopped")]
    Dequeue {
        device: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{device}: capture stopped after an earlier error; open the device again")]
    Stopped { device: PathBuf },
    #[error(
        "{device}: frame (sequence {sequence}) holds {got} bytes, {expected} expected \
         (short frame, skipped)"
    )]
    ShortBuffer {
        device: PathBuf,
        sequence: u32,
        expected: usize,
        got: usize,
    },
    #[error(
        "{device}: frame (sequence {sequence}) is flagged V4L2_BUF_FLAG_ERROR \
         (corrupt frame, skipped)"
    )]
    CorruptBuffer { device: PathBuf, sequence: u32 },
    #[error("{device}: MJPEG frame (sequence {sequence}) refused")]
    BadMjpeg {
        device: PathBuf,
        sequence: u32,
        #[source]
        source: Box<MjpegError>,
    },
    #[error(
        "{device}: {count} bad frames in a row (flagged as errors or short): the camera is failing"
    )]
    BadFrames { device: PathBuf, count: usize },
    #[error("{device}: rt.toml's v4l2.{field}: the driver offers no control {id:#010x}")]
    ControlMissing {
        device: PathBuf,
        field: &'static str,
        id: u32,
    },
    #[error("{device}: rt.toml's v4l2.{field} = {value}: the driver's range is {min} ..= {max}")]
    ControlRange {
        device: PathBuf,
        field: &'static str,
        value: i64,
        min: i64,
        max: i64,
    },
    #[error(
        "{device}: rt.toml's v4l2.{field} = {value}: refused by the driver (VIDIOC_S_EXT_CTRLS)"
    )]
    ControlRefused {
        device: PathBuf,
        field: &'static str,
        value: i64,
        #[source]
        source: io::Error,
    },
    /// A caller's buffer of the wrong size.
    #[error("{field}: {got} bytes, expected {expected}")]
    Length {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    /// A caller's argument out of range (zero size, odd YUYV width, buffer count).
    #[error("{field} = {value}: {requirement}")]
    Invalid {
        field: &'static str,
        value: u32,
        requirement: &'static str,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn v4l2_fourcc_codes() {
        assert_eq!(FourCc::YUYV.0, 0x5659_5559);
        assert_eq!(FourCc::YUYV.to_string(), "YUYV (0x56595559)");
        // V4L2_PIX_FMT_RGB24 = v4l2_fourcc('R', 'G', 'B', '3').
        assert_eq!(FourCc::RGB3.0, 0x3342_4752);
        assert_eq!(FourCc(0x0000_0001).to_string(), ".... (0x00000001)");
        let list = FourCcList(vec![FourCc::new(b"MJPG"), FourCc::new(b"H264")]);
        assert_eq!(list.to_string(), "MJPG, H264");
        assert_eq!(FourCcList(Vec::new()).to_string(), "none");
    }

    #[test]
    fn v4l2_error_keeps_its_source_out_of_the_message() {
        let err = V4l2Error::Io {
            device: PathBuf::from("/dev/video7"),
            op: "VIDIOC_STREAMON",
            source: io::Error::from_raw_os_error(libc::EBUSY),
        };
        assert_eq!(err.to_string(), "/dev/video7: VIDIOC_STREAMON failed");
        let source = std::error::Error::source(&err).expect("the OS error is the source");
        assert_eq!(
            source
                .downcast_ref::<io::Error>()
                .and_then(|e| e.raw_os_error()),
            Some(libc::EBUSY)
        );
        let chain = format!("{:#}", anyhow::Error::new(err));
        assert!(
            chain.starts_with("/dev/video7: VIDIOC_STREAMON failed: ") && chain.contains("busy"),
            "{chain}"
        );
    }
}
