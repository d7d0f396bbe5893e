//! [`V4l2Camera`]: a V4L2 capture device streaming through memory-mapped buffers, on the `v4l`
//! crate (see the parent module's documentation for what is ours and the crate's known limits).

use std::fmt;
use std::io;
use std::os::fd::RawFd;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};

use v4l::buffer::{Flags, Metadata, Type};
use v4l::capability::Flags as CapFlags;
use v4l::format::FieldOrder;
use v4l::io::mmap::Stream;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

use super::controls::PlannedControl;
use super::{MjpegDecoder, MjpegError};
use crate::config::V4l2Settings;

use super::convert::{check_dst, convert, nonzero, Packing, SrcLayout, MAX_SIDE};
use super::{FourCc, FourCcList, V4l2Error};

/// Buffers in the ring: one is with the caller between two captures, so at least two.
const BUFFERS: std::ops::RangeInclusive<u32> = 2..=32;

/// One captured frame's metadata.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CapturedFrame {
    /// The driver's frame counter (gaps mean dropped frames).
    pub sequence: u32,
    /// CLOCK_MONOTONIC time of the frame in ns: the driver's buffer timestamp when it is
    /// flagged V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC (for UVC cameras, the start or end of the
    /// exposure / transfer as the driver defines it); otherwise, and for a missing or
    /// malformed timestamp, CLOCK_MONOTONIC read right after the frame was dequeued, which is
    /// later than the exposure by at least the transfer time.
    pub t_capture_ns: u64,
    /// Whether `t_capture_ns` is the driver's timestamp (else the dequeue time).
    pub driver_timestamp: bool,
}

/// The format the driver settled on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraFormat {
    pub width: u32,
    pub height: u32,
    /// YUYV, RGB3 or MJPG.
    pub fourcc: FourCc,
    pub bytes_per_line: u32,
}

/// How a frame's bytes become the image: raw pixels (YUYV, RGB24) converted, or MJPEG decoded
/// (its decoder made at the first frame for the image's size, again if that changes).
enum Pixels {
    Raw(SrcLayout),
    Mjpeg(Option<MjpegDecoder>),
}

impl Pixels {
    /// The fewest bytes a frame can have.
    fn min_len(&self) -> usize {
        match self {
            Self::Raw(layout) => layout.min_len(),
            Self::Mjpeg(_) => 1,
        }
    }
}

/// Decodes one MJPEG frame of a `src` stream into `dst` (`dst_size`), making the decoder if
/// there is none for these sizes yet.
fn decode_mjpeg(
    decoder: &mut Option<MjpegDecoder>,
    src: (u32, u32),
    jpeg: &[u8],
    dst: &mut [u8],
    dst_size: (u32, u32),
) -> Result<(), MjpegError> {
    let d = match decoder {
        Some(d) if d.sizes() == (src, dst_size) => d,
        _ => decoder.insert(MjpegDecoder::new(src, dst_size, false)?),
    };
    d.decode_into(jpeg, dst)
}

/// A V4L2 capture device streaming through memory-mapped buffers.
///
/// Dropping it stops streaming (VIDIOC_STREAMOFF), unmaps and frees the buffers and closes the
/// device, in that order (the crate's `Stream` does all three; see the module documentation for
/// its panics).
pub struct V4l2Camera {
    device: PathBuf,
    format: CameraFormat,
    pixels: Pixels,
    /// Buffers in rotation.
    buffers: u32,
    /// The device's descriptor (owned by `stream`), for `poll`.
    fd: RawFd,
    /// Set when the stream's state is unknown after a failed `next`.
    stopped: bool,
    stream: Stream<'static>,
    controls_set: Vec<ControlSet>,
}

/// A control set at open: rt.toml's field, the id, the value asked for and the one read back
/// (None: the driver does not read it back).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ControlSet {
    pub field: &'static str,
    pub id: u32,
    pub asked: i64,
    pub read_back: Option<i64>,
}

/// Sets `plan` on `dev`, each checked against the range the driver gives, and reads each back.
fn set_controls(
    dev: &Device,
    path: &Path,
    plan: &[PlannedControl],
) -> Result<Vec<ControlSet>, V4l2Error> {
    if plan.is_empty() {
        return Ok(Vec::new());
    }
    let offered = dev.query_controls().map_err(|source| V4l2Error::Io {
        device: path.to_path_buf(),
        op: "VIDIOC_QUERY_EXT_CTRL",
        source,
    })?;
    let mut out = Vec::with_capacity(plan.len());
    for c in plan {
        let Some(d) = offered.iter().find(|d| d.id == c.id) else {
            return Err(V4l2Error::ControlMissing {
                device: path.to_path_buf(),
                field: c.field,
                id: c.id,
            });
        };
        if !(d.minimum..=d.maximum).contains(&c.value) {
            return Err(V4l2Error::ControlRange {
                device: path.to_path_buf(),
                field: c.field,
                value: c.value,
                min: d.minimum,
                max: d.maximum,
            });
        }
        let control = v4l::control::Control {
            id: c.id,
            value: v4l::control::Value::Integer(c.value),
        };
        dev.set_control(control)
            .map_err(|source| V4l2Error::ControlRefused {
                device: path.to_path_buf(),
                field: c.field,
                value: c.value,
                source,
            })?;
        let read_back = match dev.control(c.id).map(|r| r.value) {
            Ok(v4l::control::Value::Integer(v)) => Some(v),
            Ok(v4l::control::Value::Boolean(b)) => Some(i64::from(b)),
            _ => None,
        };
        out.push(ControlSet {
            field: c.field,
            id: c.id,
            asked: c.value,
            read_back,
        });
    }
    Ok(out)
}

impl fmt::Debug for V4l2Camera {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("V4l2Camera")
            .field("device", &self.device)
            .field("format", &self.format)
            .field("buffers", &self.buffers)
            .field("stopped", &self.stopped)
            .finish_non_exhaustive()
    }
}

impl V4l2Camera {
    /// Opens `path`, checks it is a streaming video capture device, picks YUYV (else RGB24, else MJPEG)
    /// among the formats it lists and asks for it at `want_w x want_h`, progressive (the driver
    /// may answer with another size, accepted), maps `buffers` driver buffers (2..=32; one of
    /// them is always with the caller, so the driver fills into `buffers - 1`), queues them and
    /// starts streaming. The driver's colour quantisation is not consulted: YUYV is read as
    /// BT.601 limited range. The frame rate is the driver's default.
    pub fn open(path: &Path, want_w: u32, want_h: u32, buffers: u32) -> Result<Self, V4l2Error> {
        Self::open_with(path, (want_w, want_h), buffers, &V4l2Settings::default())
    }

    /// [`V4l2Camera::open`], with rt.toml's `[v4l2]` settings set before streaming starts
    /// (each automatic mode off before its manual value) and read back: see
    /// [`V4l2Camera::controls_set`]. A control the driver does not offer, a value outside its
    /// range, or one it refuses is an error naming the field.
    pub fn open_with(
        path: &Path,
        (want_w, want_h): (u32, u32),
        buffers: u32,
        settings: &V4l2Settings,
    ) -> Result<Self, V4l2Error> {
        nonzero("want_w", want_w)?;
        nonzero("want_h", want_h)?;
        if !BUFFERS.contains(&buffers) {
            return Err(V4l2Error::Invalid {
                field: "buffers",
                value: buffers,
                requirement: "must be in 2..=32",
            });
        }
        let dev = open_device(path)?;
        let io_err = |op: &'static str| {
            move |source| V4l2Error::Io {
                device: path.to_path_buf(),
                op,
                source,
            }
        };
        let caps = dev.query_caps().map_err(io_err("VIDIOC_QUERYCAP"))?;
        let needed = CapFlags::VIDEO_CAPTURE | CapFlags::STREAMING;
        if !caps.capabilities.contains(needed) {
            return Err(V4l2Error::NotCapture {
                device: path.to_path_buf(),
                caps: caps.capabilities.bits(),
            });
        }
        let (pixels, format) = negotiate(&dev, path, (want_w, want_h), settings.prefer_mjpeg)?;
        let controls_set = set_controls(&dev, path, &super::controls::plan(settings))?;
        let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, buffers)
            .map_err(io_err("VIDIOC_REQBUFS/VIDIOC_QUERYBUF/mmap"))?;
        let buffers = prequeue(&mut stream, path, buffers)?;
        stream.start().map_err(io_err("VIDIOC_STREAMON"))?;
        let fd = stream.handle().fd();
        Ok(Self {
            device: path.to_path_buf(),
            format,
            pixels,
            buffers,
            fd,
            stopped: false,
            stream,
            controls_set,
        })
    }

    /// The controls set at open, each with the value the driver reads back.
    pub fn controls_set(&self) -> &[ControlSet] {
        &self.controls_set
    }

    /// What the camera streams and had set, as a run records it.
    pub fn record(&self) -> super::controls::CameraRecord {
        let code: String = (self.format.fourcc.0.to_le_bytes().iter())
            .map(|b| char::from(*b))
            .collect();
        super::controls::CameraRecord {
            device: self.device.display().to_string(),
            fourcc: code,
            width_px: self.format.width,
            height_px: self.format.height,
            controls: (self.controls_set.iter())
                .map(|c| super::controls::ControlRecord {
                    field: c.field.to_string(),
                    id: c.id,
                    asked: c.asked,
                    read_back: c.read_back,
                })
                .collect(),
        }
    }

    /// The device path.
    pub fn device(&self) -> &Path {
        &self.device
    }

    /// The format the driver delivers.
    pub fn format(&self) -> CameraFormat {
        self.format
    }

    /// Number of driver buffers in the ring.
    pub fn buffer_count(&self) -> usize {
        self.buffers as usize
    }

    /// Waits up to `timeout_ms` (negative: no limit; 0: do not wait) for the next frame and
    /// converts it into `dst_rgb` (`dst_w x dst_h` RGB8, centre-cropped and bilinearly resampled
    /// as [`super::yuyv_to_rgb_into`]). The frame's buffer goes back to the driver at the next
    /// call. Allocates nothing on success.
    ///
    /// Errors that leave the stream intact (the next call can succeed): the destination's size
    /// (checked before a frame is taken), [`V4l2Error::Timeout`], [`V4l2Error::Poll`] /
    /// [`V4l2Error::PollEvents`], and a bad frame ([`V4l2Error::CorruptBuffer`],
    /// [`V4l2Error::ShortBuffer`]: skipped, `dst_rgb` untouched). A failing requeue/dequeue is a
    /// [`V4l2Error::Dequeue`] and stops the capture ([`V4l2Error::Stopped`] afterwards): the
    /// crate's stream cannot tell which of the two failed, so its state is unknown.
    pub fn capture_into(
        &mut self,
        dst_rgb: &mut [u8],
        dst_w: u32,
        dst_h: u32,
        timeout_ms: i32,
    ) -> Result<CapturedFrame, V4l2Error> {
        check_dst(dst_rgb.len(), dst_w, dst_h)?;
        if self.stopped {
            return Err(V4l2Error::Stopped {
                device: self.device.clone(),
            });
        }
        wait_readable(self.fd, &self.device, timeout_ms)?;
        // A frame is ready, so `next` does not wait: it requeues the previous buffer
        // (VIDIOC_QBUF), polls (returns at once) and dequeues (VIDIOC_DQBUF). On EINTR it is
        // called again: if the requeue was interrupted, it did not happen and the retry does it;
        // if the dequeue was, the retry's requeue fails (that buffer is queued already) and
        // capture stops as for any other error, after which the stream's state is unknown.
        let (buf, meta) = loop {
            match self.stream.next() {
                Ok(frame) => break frame,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(source) => {
                    self.stopped = true;
                    return Err(V4l2Error::Dequeue {
                        device: self.device.clone(),
                        source,
                    });
                }
            }
        };
        let t_dequeue_ns = monotonic_ns();
        let src = frame_bytes(&self.device, buf, meta, self.pixels.min_len())?;
        match &mut self.pixels {
            Pixels::Raw(layout) => convert(src, *layout, dst_rgb, dst_w, dst_h)?,
            Pixels::Mjpeg(decoder) => {
                let size = (self.format.width, self.format.height);
                decode_mjpeg(decoder, size, src, dst_rgb, (dst_w, dst_h)).map_err(|source| {
                    V4l2Error::BadMjpeg {
                        device: self.device.clone(),
                        sequence: meta.sequence,
                        source: Box::new(source),
                    }
                })?;
            }
        }
        let driver_ns = buffer_time_ns(meta);
        Ok(CapturedFrame {
            sequence: meta.sequence,
            t_capture_ns: driver_ns.unwrap_or(t_dequeue_ns),
            driver_timestamp: driver_ns.is_some(),
        })
    }
}

/// Opens the device node (the crate opens O_RDWR | O_NONBLOCK) and marks it close-on-exec.
fn open_device(path: &Path) -> Result<Device, V4l2Error> {
    let open_err = |source| V4l2Error::Open {
        device: path.to_path_buf(),
        source,
    };
    // The crate `unwrap`s the conversion to a C string: refuse a NUL byte here instead.
    if path.as_os_str().as_bytes().contains(&0) {
        return Err(open_err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "the path contains a NUL byte",
        )));
    }
    let dev = loop {
        match Device::with_path(path) {
            Ok(dev) => break dev,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(open_err(e)),
        }
    };
    set_cloexec(dev.handle().fd()).map_err(|source| V4l2Error::Io {
        device: path.to_path_buf(),
        op: "fcntl(F_SETFD, FD_CLOEXEC)",
        source,
    })?;
    Ok(dev)
}

fn set_cloexec(fd: RawFd) -> io::Result<()> {
    // SAFETY: F_GETFD/F_SETFD on a descriptor the caller owns; plain integer arguments.
    let flags = unsafe { libc::fcntl(fd, libc::F_GETFD) };
    // SAFETY: as above.
    if flags < 0 || unsafe { libc::fcntl(fd, libc::F_SETFD, flags | libc::FD_CLOEXEC) } < 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

/// YUYV if listed, else RGB24, else MJPEG; MJPEG first when `prefer_mjpeg`.
fn choose_fourcc(offered: &[FourCc], prefer_mjpeg: bool) -> Option<FourCc> {
    let order = match prefer_mjpeg {
        true => [FourCc::MJPG, FourCc::YUYV, FourCc::RGB3],
        false => [FourCc::YUYV, FourCc::RGB3, FourCc::MJPG],
    };
    order.into_iter().find(|code| offered.contains(code))
}

/// Picks the pixel format, sets it (VIDIOC_S_FMT, read back with VIDIOC_G_FMT) and checks the
/// driver's answer.
fn negotiate(
    dev: &Device,
    path: &Path,
    (want_w, want_h): (u32, u32),
    prefer_mjpeg: bool,
) -> Result<(Pixels, CameraFormat), V4l2Error> {
    let io_err = |op| {
        move |source| V4l2Error::Io {
            device: path.to_path_buf(),
            op,
            source,
        }
    };
    let offered: Vec<FourCc> = dev
        .enum_formats()
        .map_err(io_err("VIDIOC_ENUM_FMT"))?
        .iter()
        .map(|desc| FourCc(u32::from(desc.fourcc)))
        .collect();
    let Some(wanted) = choose_fourcc(&offered, prefer_mjpeg) else {
        return Err(V4l2Error::NoFormat {
            device: path.to_path_buf(),
            offered: FourCcList(offered),
        });
    };
    let mut request = Format::new(want_w, want_h, FourCC::from(wanted.0));
    request.field_order = FieldOrder::Progressive;
    let got = dev
        .set_format(&request)
        .map_err(io_err("VIDIOC_S_FMT/VIDIOC_G_FMT"))?;
    if wanted == FourCc::MJPG && FourCc(u32::from(got.fourcc)) == FourCc::MJPG {
        return Ok((Pixels::Mjpeg(None), mjpeg_format(path, &got)?));
    }
    let (layout, format) = layout_of(path, &got, wanted)?;
    Ok((Pixels::Raw(layout), format))
}

/// Checks a negotiated MJPEG format: sides in 1..=32768.
fn mjpeg_format(path: &Path, fmt: &Format) -> Result<CameraFormat, V4l2Error> {
    for (field, value) in [("width", fmt.width), ("height", fmt.height)] {
        if !(1..=MAX_SIDE).contains(&value) {
            return Err(V4l2Error::Driver {
                device: path.to_path_buf(),
                field,
                value: value.into(),
                requirement: "must be in 1..=32768",
            });
        }
    }
    Ok(CameraFormat {
        width: fmt.width,
        height: fmt.height,
        fourcc: FourCc::MJPG,
        bytes_per_line: 0,
    })
}

/// Checks the negotiated format: YUYV or RGB24, sides in 1..=32768 (even width for YUYV), whole
/// frames (progressive or both fields interleaved line by line), `bytesperline` at least one
/// row (0 means packed).
fn layout_of(
    path: &Path,
    fmt: &Format,
    wanted: FourCc,
) -> Result<(SrcLayout, CameraFormat), V4l2Error> {
    let got = FourCc(u32::from(fmt.fourcc));
    let packing = match got {
        FourCc::YUYV => Packing::Yuyv,
        FourCc::RGB3 => Packing::Rgb24,
        _ => {
            return Err(V4l2Error::Format {
                device: path.to_path_buf(),
                wanted,
                got,
            })
        }
    };
    let driver_err = |field, value: u32, requirement| V4l2Error::Driver {
        device: path.to_path_buf(),
        field,
        value: value.into(),
        requirement,
    };
    for (field, value) in [("width", fmt.width), ("height", fmt.height)] {
        if !(1..=MAX_SIDE).contains(&value) {
            return Err(driver_err(field, value, "must be in 1..=32768"));
        }
    }
    if packing == Packing::Yuyv && !fmt.width.is_multiple_of(2) {
        return Err(driver_err("width", fmt.width, "must be even for YUYV"));
    }
    if !matches!(
        fmt.field_order,
        FieldOrder::Any
            | FieldOrder::Progressive
            | FieldOrder::Interlaced
            | FieldOrder::InterlacedTB
            | FieldOrder::InterlacedBT
    ) {
        return Err(driver_err(
            "field",
            fmt.field_order as u32,
            "must be a whole frame (V4L2_FIELD_NONE or _INTERLACED*)",
        ));
    }
    let row_bytes = fmt.width as usize * packing.bytes_per_px();
    let stride = match fmt.stride as usize {
        0 => row_bytes,
        s if s < row_bytes => {
            return Err(driver_err(
                "bytesperline",
                fmt.stride,
                "must be at least width x bytes per pixel",
            ))
        }
        s => s,
    };
    let layout = SrcLayout {
        packing,
        width: fmt.width,
        height: fmt.height,
        stride,
    };
    let format = CameraFormat {
        width: fmt.width,
        height: fmt.height,
        fourcc: got,
        bytes_per_line: stride as u32,
    };
    Ok((layout, format))
}

/// Queues buffers `1..buffers` before streaming starts; returns the number in rotation.
///
/// Buffer 0 is left out on purpose: the crate's stream (0.14) starts out with buffer 0 as "the
/// previous frame" and, once `start` marked it active, requeues that one in the first `next`;
/// from then on exactly one buffer is with the caller. (Its own first `next` would queue all
/// buffers and start streaming, so the stream could not be polled before it.) Streaming thus
/// starts with buffers to fill and `poll` works from the first capture on. Should a later
/// version of the crate start elsewhere, the first `next` requeues a queued buffer and fails
/// with EINVAL ([`V4l2Error::Dequeue`]): loudly, not silently. A VIDIOC_QBUF failing with
/// EINVAL for buffer `i >= 2` means the driver granted only `i` buffers (it may grant fewer
/// than asked, e.g. short of memory); more than asked stay unused.
fn prequeue(stream: &mut Stream<'static>, path: &Path, buffers: u32) -> Result<u32, V4l2Error> {
    for index in 1..buffers {
        match CaptureStream::queue(stream, index as usize) {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {
                if index < 2 {
                    return Err(V4l2Error::TooFewBuffers {
                        device: path.to_path_buf(),
                    });
                }
                return Ok(index);
            }
            Err(source) => {
                return Err(V4l2Error::Io {
                    device: path.to_path_buf(),
                    op: "VIDIOC_QBUF",
                    source,
                })
            }
        }
    }
    Ok(buffers)
}

/// `poll` for POLLIN, retried on EINTR with the remaining time. `timeout_ms` < 0 waits without
/// limit.
fn wait_readable(fd: RawFd, path: &Path, timeout_ms: i32) -> Result<(), V4l2Error> {
    let deadline_ns = u64::try_from(timeout_ms)
        .ok()
        .map(|ms| monotonic_ns().saturating_add(ms * 1_000_000));
    loop {
        let wait_ms = match deadline_ns {
            None => -1,
            Some(deadline) => {
                let left_ns = deadline.saturating_sub(monotonic_ns());
                i32::try_from(left_ns.div_ceil(1_000_000)).unwrap_or(i32::MAX)
            }
        };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let rc = unsafe { libc::poll(&mut pfd, 1, wait_ms) };
        if rc < 0 {
            let err = io::Error::last_os_error();
            if err.kind() == io::ErrorKind::Interrupted {
                continue;
            }
            return Err(V4l2Error::Poll {
                device: path.to_path_buf(),
                source: err,
            });
        }
        if rc == 0 {
            return Err(V4l2Error::Timeout {
                device: path.to_path_buf(),
                ms: timeout_ms,
            });
        }
        if pfd.revents & libc::POLLIN == 0 {
            return Err(V4l2Error::PollEvents {
                device: path.to_path_buf(),
                revents: pfd.revents,
            });
        }
        return Ok(());
    }
}

/// The bytes of a dequeued frame (`buf` is the whole mapped buffer), if the driver did not flag
/// it as corrupt and it holds at least `expected` bytes (a whole raw frame; MJPEG: any).
fn frame_bytes<'a>(
    path: &Path,
    buf: &'a [u8],
    meta: &Metadata,
    expected: usize,
) -> Result<&'a [u8], V4l2Error> {
    if meta.flags.contains(Flags::ERROR) {
        return Err(V4l2Error::CorruptBuffer {
            device: path.to_path_buf(),
            sequence: meta.sequence,
        });
    }
    let used = (meta.bytesused as usize).min(buf.len());
    if used < expected {
        return Err(V4l2Error::ShortBuffer {
            device: path.to_path_buf(),
            sequence: meta.sequence,
            expected,
            got: used,
        });
    }
    Ok(&buf[..used])
}

/// The buffer's timestamp in CLOCK_MONOTONIC ns, if the driver flags it monotonic and it is a
/// valid, non-zero time.
fn buffer_time_ns(meta: &Metadata) -> Option<u64> {
    if meta.flags & Flags::TIMESTAMP_MASK != Flags::TIMESTAMP_MONOTONIC {
        return None;
    }
    let s = u64::try_from(meta.timestamp.sec).ok()?;
    let us = u64::try_from(meta.timestamp.usec).ok()?;
    if us >= 1_000_000 {
        return None;
    }
    let ns = s.checked_mul(1_000_000_000)?.checked_add(us * 1000)?;
    (ns != 0).then_some(ns)
}

/// CLOCK_MONOTONIC in ns.
fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests;
