//! A V4L2 camera as a frame source (DESIGN.md "Real-time runtime": capture sources).
//!
//! Two parts:
//!
//! - **Conversion** (always compiled, pure, tested in CI): [`yuyv_to_rgb_into`] and
//!   [`rgb24_to_rgb_into`] turn one camera frame into the controller's RGB8 image. The source is
//!   centre-cropped to the destination's aspect ratio (the full height of a 4:3 frame for a square
//!   destination) and resampled **bilinearly** with pixel-centre alignment (the output pixel
//!   centre `d + 0.5` maps to `(d + 0.5) crop / n - 0.5` in the crop, edge taps clamped: the
//!   usual half-pixel-centre convention), in integer arithmetic (16.16 fixed-point positions,
//!   8-bit weights), so the result is deterministic. Two taps per axis whatever the scale: a
//!   480 -> 224 reduction samples rather than averages (fine detail can alias). YUYV is read as BT.601 limited range
//!   (Y 16..235, U/V 16..240) whatever the driver reports as its quantisation; Y, U and V are
//!   interpolated first, then converted and clamped once per output pixel. Each pixel takes the
//!   U/V pair of its own two-pixel group (no chroma interpolation within a pair).
//! - **Device** (`V4l2Camera`, behind the cargo feature `v4l2`): a memory-mapped streaming
//!   capture through `open`/`ioctl`/`mmap`/`poll` from `libc`. Everything is set up in
//!   `V4l2Camera::open`; `V4l2Camera::capture_into` allocates nothing and converts straight
//!   from the driver's buffer into the caller's frame (e.g. the shared-memory sample that
//!   `ipc::publish_frame` hands its `fill` closure).
//!
//! The kernel ABI ([`sys`]: structures, constants, ioctl request numbers) is transcribed from
//! `include/uapi/linux/videodev2.h` and `include/uapi/asm-generic/ioctl.h`; the layouts are
//! checked at compile time on x86_64.

use std::io;
use std::path::PathBuf;

/// A V4L2 pixel format code (`v4l2_fourcc(a, b, c, d)` = `a | b << 8 | c << 16 | d << 24`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FourCc(pub u32);

impl FourCc {
    pub const fn new(code: &[u8; 4]) -> Self {
        Self(u32::from_le_bytes(*code))
    }
}

impl std::fmt::Display for FourCc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for b in self.0.to_le_bytes() {
            let c = if b.is_ascii_graphic() || b == b' ' {
                char::from(b)
            } else {
                '.'
            };
            write!(f, "{c}")?;
        }
        write!(f, " ({:#010x})", self.0)
    }
}

/// Errors of the V4L2 source and of the frame conversion. Device errors name the device; ioctl
/// errors also name the request and carry the errno.
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    #[error("{device}: cannot open: {source}")]
    Open {
        device: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{device}: ioctl {request} failed: {source}")]
    Ioctl {
        device: PathBuf,
        request: &'static str,
        #[source]
        source: io::Error,
    },
    #[error(
        "{device}: not a video capture device with streaming I/O (capabilities {caps:#010x}; \
         V4L2_CAP_VIDEO_CAPTURE and V4L2_CAP_STREAMING are needed)"
    )]
    NotCapture { device: PathBuf, caps: u32 },
    #[error(
        "{device}: asked for pixel format {wanted}, the driver offers {got} \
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
    #[error("{device}: mmap of buffer {index} ({len} bytes) failed: {source}")]
    Mmap {
        device: PathBuf,
        index: u32,
        len: usize,
        #[source]
        source: io::Error,
    },
    #[error("{device}: poll failed: {source}")]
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
    #[error(
        "{device}: buffer {index} (sequence {sequence}) holds {got} bytes, {expected} expected \
         (short frame, requeued)"
    )]
    ShortBuffer {
        device: PathBuf,
        index: u32,
        sequence: u32,
        expected: usize,
        got: usize,
    },
    #[error(
        "{device}: buffer {index} (sequence {sequence}) is flagged V4L2_BUF_FLAG_ERROR \
         (corrupt frame, requeued)"
    )]
    CorruptBuffer {
        device: PathBuf,
        index: u32,
        sequence: u32,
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

mod convert;

#[cfg(feature = "v4l2")]
use convert::{check_dst, convert, nonzero, Packing, SrcLayout, MAX_SIDE};
pub use convert::{rgb24_to_rgb_into, yuyv_to_rgb_into};

// ---------------------------------------------------------------------------------------------
// Kernel ABI
// ---------------------------------------------------------------------------------------------

/// The parts of the V4L2 user-space ABI this source uses, transcribed from
/// `include/uapi/linux/videodev2.h` (structures, flags, `VIDIOC_*` numbers) and
/// `include/uapi/asm-generic/ioctl.h` (the `_IOC` encoding). Field names follow the header
/// (`type` is `type_`, `priv` is `priv_`). The `_IOC` encoding here is the generic one (x86,
/// ARM, RISC-V, ...); the device part refuses to build for architectures with another one.
pub mod sys {
    #[cfg(target_arch = "x86_64")]
    use std::mem::offset_of;

    /// `v4l2_fourcc()`.
    const fn fourcc(code: &[u8; 4]) -> u32 {
        u32::from_le_bytes(*code)
    }

    // asm-generic/ioctl.h: nr 8 bits, type 8 bits, size 14 bits, direction 2 bits.
    pub const IOC_NONE: u32 = 0;
    pub const IOC_WRITE: u32 = 1;
    pub const IOC_READ: u32 = 2;

    /// `_IOC(dir, type, nr, size)`.
    pub const fn ioc(dir: u32, ty: u8, nr: u8, size: usize) -> u32 {
        assert!(size < (1 << 14), "ioctl argument too large for _IOC");
        (dir << 30) | ((size as u32) << 16) | ((ty as u32) << 8) | nr as u32
    }

    /// `_IOR(type, nr, T)`: the kernel writes a `T`.
    pub const fn ior<T>(ty: u8, nr: u8) -> u32 {
        ioc(IOC_READ, ty, nr, size_of::<T>())
    }

    /// `_IOW(type, nr, T)`: the kernel reads a `T`.
    pub const fn iow<T>(ty: u8, nr: u8) -> u32 {
        ioc(IOC_WRITE, ty, nr, size_of::<T>())
    }

    /// `_IOWR(type, nr, T)`: both.
    pub const fn iowr<T>(ty: u8, nr: u8) -> u32 {
        ioc(IOC_READ | IOC_WRITE, ty, nr, size_of::<T>())
    }

    pub const VIDIOC_QUERYCAP: u32 = ior::<V4l2Capability>(b'V', 0);
    pub const VIDIOC_S_FMT: u32 = iowr::<V4l2Format>(b'V', 5);
    pub const VIDIOC_REQBUFS: u32 = iowr::<V4l2RequestBuffers>(b'V', 8);
    pub const VIDIOC_QUERYBUF: u32 = iowr::<V4l2Buffer>(b'V', 9);
    pub const VIDIOC_QBUF: u32 = iowr::<V4l2Buffer>(b'V', 15);
    pub const VIDIOC_DQBUF: u32 = iowr::<V4l2Buffer>(b'V', 17);
    pub const VIDIOC_STREAMON: u32 = iow::<libc::c_int>(b'V', 18);
    pub const VIDIOC_STREAMOFF: u32 = iow::<libc::c_int>(b'V', 19);

    // struct v4l2_capability.capabilities / device_caps
    pub const V4L2_CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
    pub const V4L2_CAP_STREAMING: u32 = 0x0400_0000;
    pub const V4L2_CAP_DEVICE_CAPS: u32 = 0x8000_0000;

    // enum v4l2_buf_type, enum v4l2_memory
    pub const V4L2_BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
    pub const V4L2_MEMORY_MMAP: u32 = 1;

    // enum v4l2_field
    pub const V4L2_FIELD_ANY: u32 = 0;
    pub const V4L2_FIELD_NONE: u32 = 1;
    pub const V4L2_FIELD_INTERLACED: u32 = 4;
    pub const V4L2_FIELD_INTERLACED_TB: u32 = 8;
    pub const V4L2_FIELD_INTERLACED_BT: u32 = 9;

    pub const V4L2_PIX_FMT_YUYV: u32 = fourcc(b"YUYV");
    pub const V4L2_PIX_FMT_RGB24: u32 = fourcc(b"RGB3");

    // struct v4l2_buffer.flags
    pub const V4L2_BUF_FLAG_ERROR: u32 = 0x0000_0040;
    pub const V4L2_BUF_FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
    pub const V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;

    /// `VIDEO_MAX_FRAME`: most buffers a queue holds.
    pub const VIDEO_MAX_FRAME: u32 = 32;

    /// `struct v4l2_capability`.
    #[repr(C)]
    #[derive(Debug, Clone, Copy)]
    pub struct V4l2Capability {
        pub driver: [u8; 16],
        pub card: [u8; 32],
        pub bus_info: [u8; 32],
        pub version: u32,
        pub capabilities: u32,
        pub device_caps: u32,
        pub reserved: [u32; 3],
    }

    /// `struct v4l2_pix_format` (the single-planar format).
    #[repr(C)]
    #[derive(Debug, Clone, Copy)]
    pub struct V4l2PixFormat {
        pub width: u32,
        pub height: u32,
        pub pixelformat: u32,
        pub field: u32,
        pub bytesperline: u32,
        pub sizeimage: u32,
        pub colorspace: u32,
        pub priv_: u32,
        pub flags: u32,
        /// `union { __u32 ycbcr_enc; __u32 hsv_enc; }`.
        pub ycbcr_enc: u32,
        pub quantization: u32,
        pub xfer_func: u32,
    }

    /// The `fmt` union of `struct v4l2_format`: 200 bytes, pointer-aligned (it also holds
    /// `struct v4l2_window`, which has pointers), so `fmt` starts at offset 8 on 64-bit targets.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub union V4l2FormatFmt {
        pub pix: V4l2PixFormat,
        pub raw_data: [u8; 200],
        _align: [usize; 200 / size_of::<usize>()],
    }

    /// `struct v4l2_format`.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct V4l2Format {
        pub type_: u32,
        pub fmt: V4l2FormatFmt,
    }

    /// `struct v4l2_requestbuffers`.
    #[repr(C)]
    #[derive(Debug, Clone, Copy)]
    pub struct V4l2RequestBuffers {
        pub count: u32,
        pub type_: u32,
        pub memory: u32,
        pub capabilities: u32,
        pub flags: u8,
        pub reserved: [u8; 3],
    }

    /// `struct v4l2_timecode`.
    #[repr(C)]
    #[derive(Debug, Clone, Copy)]
    pub struct V4l2Timecode {
        pub type_: u32,
        pub flags: u32,
        pub frames: u8,
        pub seconds: u8,
        pub minutes: u8,
        pub hours: u8,
        pub userbits: [u8; 4],
    }

    /// The `m` union of `struct v4l2_buffer`.
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub union V4l2BufferM {
        /// V4L2_MEMORY_MMAP: the offset to pass to mmap.
        pub offset: u32,
        pub userptr: libc::c_ulong,
        pub planes: *mut libc::c_void,
        pub fd: i32,
    }

    /// `struct v4l2_buffer` (user-space layout: `struct timeval` timestamp).
    #[repr(C)]
    #[derive(Clone, Copy)]
    pub struct V4l2Buffer {
        pub index: u32,
        pub type_: u32,
        pub bytesused: u32,
        pub flags: u32,
        pub field: u32,
        pub timestamp: libc::timeval,
        pub timecode: V4l2Timecode,
        pub sequence: u32,
        pub memory: u32,
        pub m: V4l2BufferM,
        pub length: u32,
        pub reserved2: u32,
        /// `union { __s32 request_fd; __u32 reserved; }`.
        pub request_fd: i32,
    }

    macro_rules! zeroed {
        ($($t:ty),*) => {$(
            impl $t {
                /// All fields zero (a valid value: integers, arrays, unions of those, a null
                /// pointer).
                pub fn zeroed() -> Self {
                    // SAFETY: every field is an integer, an integer array, a raw pointer or a
                    // union of those, for all of which the all-zero bit pattern is valid.
                    unsafe { std::mem::zeroed() }
                }
            }
        )*};
    }
    zeroed!(V4l2Capability, V4l2Format, V4l2RequestBuffers, V4l2Buffer);

    // Layouts of x86_64 Linux (LP64, 8-byte struct timeval fields).
    #[cfg(target_arch = "x86_64")]
    const _: () = {
        assert!(size_of::<V4l2Capability>() == 104);
        assert!(offset_of!(V4l2Capability, capabilities) == 84);
        assert!(offset_of!(V4l2Capability, device_caps) == 88);
        assert!(size_of::<V4l2PixFormat>() == 48);
        assert!(size_of::<V4l2Format>() == 208);
        assert!(offset_of!(V4l2Format, fmt) == 8);
        assert!(size_of::<V4l2RequestBuffers>() == 20);
        assert!(size_of::<V4l2Timecode>() == 16);
        assert!(size_of::<V4l2Buffer>() == 88);
        assert!(offset_of!(V4l2Buffer, timestamp) == 24);
        assert!(offset_of!(V4l2Buffer, timecode) == 40);
        assert!(offset_of!(V4l2Buffer, sequence) == 56);
        assert!(offset_of!(V4l2Buffer, memory) == 60);
        assert!(offset_of!(V4l2Buffer, m) == 64);
        assert!(offset_of!(V4l2Buffer, length) == 72);
        assert!(offset_of!(V4l2Buffer, request_fd) == 80);
        // The request numbers as the C headers give them on x86_64.
        assert!(VIDIOC_QUERYCAP == 0x8068_5600);
        assert!(VIDIOC_S_FMT == 0xc0d0_5605);
        assert!(VIDIOC_REQBUFS == 0xc014_5608);
        assert!(VIDIOC_QUERYBUF == 0xc058_5609);
        assert!(VIDIOC_QBUF == 0xc058_560f);
        assert!(VIDIOC_DQBUF == 0xc058_5611);
        assert!(VIDIOC_STREAMON == 0x4004_5612);
        assert!(VIDIOC_STREAMOFF == 0x4004_5613);
    };
}

// ---------------------------------------------------------------------------------------------
// Device
// ---------------------------------------------------------------------------------------------

#[cfg(all(
    feature = "v4l2",
    any(
        target_arch = "powerpc",
        target_arch = "powerpc64",
        target_arch = "mips",
        target_arch = "mips64",
        target_arch = "sparc",
        target_arch = "sparc64"
    )
))]
compile_error!("the v4l2 feature uses the generic _IOC encoding, which this architecture does not");

#[cfg(feature = "v4l2")]
pub use device::{CameraFormat, CapturedFrame, V4l2Camera};

#[cfg(feature = "v4l2")]
mod device {
    use std::ffi::CString;
    use std::io;
    use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
    use std::os::unix::ffi::OsStrExt;
    use std::path::{Path, PathBuf};
    use std::ptr::NonNull;

    use super::sys::*;
    use super::{check_dst, convert, nonzero, FourCc, Packing, SrcLayout, V4l2Error};
    use crate::runtime::rt::monotonic_ns;

    /// One captured frame's metadata.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct CapturedFrame {
        /// The driver's frame counter (gaps mean dropped frames).
        pub sequence: u32,
        /// CLOCK_MONOTONIC time of the frame in ns: the driver's buffer timestamp when it is
        /// flagged V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC (for UVC cameras, the start or end of the
        /// exposure / transfer as the driver defines it); otherwise, and for a missing or
        /// malformed timestamp, CLOCK_MONOTONIC read right after VIDIOC_DQBUF, which is later
        /// than the exposure by at least the transfer time.
        pub t_capture_ns: u64,
    }

    /// The format the driver settled on.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct CameraFormat {
        pub width: u32,
        pub height: u32,
        /// YUYV or RGB3.
        pub fourcc: FourCc,
        pub bytes_per_line: u32,
    }

    /// One mmap'ed driver buffer, unmapped on drop.
    #[derive(Debug)]
    struct Mapping {
        ptr: NonNull<u8>,
        len: usize,
    }

    // SAFETY: the mapping is owned by exactly one `Mapping` and only read through `&self` of the
    // camera that owns it; moving it to another thread moves that ownership.
    unsafe impl Send for Mapping {}

    impl Drop for Mapping {
        fn drop(&mut self) {
            // SAFETY: `ptr`/`len` are exactly what mmap returned, unmapped only here.
            unsafe { libc::munmap(self.ptr.as_ptr().cast(), self.len) };
        }
    }

    /// A V4L2 capture device streaming through memory-mapped buffers.
    ///
    /// Dropping it stops streaming (VIDIOC_STREAMOFF), unmaps the buffers and closes the device,
    /// in that order.
    #[derive(Debug)]
    pub struct V4l2Camera {
        device: PathBuf,
        format: CameraFormat,
        layout: SrcLayout,
        // Field order is drop order: unmap before close.
        maps: Vec<Mapping>,
        fd: OwnedFd,
    }

    /// An ioctl, retried on EINTR.
    fn ioctl<T>(fd: RawFd, request: u32, arg: &mut T) -> io::Result<()> {
        loop {
            // SAFETY: `arg` is a valid, exclusively borrowed `T` of the size encoded in
            // `request` (the request constants are built from the same types).
            let rc = unsafe { libc::ioctl(fd, request as libc::Ioctl, arg as *mut T) };
            if rc != -1 {
                return Ok(());
            }
            let err = io::Error::last_os_error();
            if err.kind() != io::ErrorKind::Interrupted {
                return Err(err);
            }
        }
    }

    fn open_fd(path: &Path) -> Result<OwnedFd, V4l2Error> {
        let open_err = |source| V4l2Error::Open {
            device: path.to_path_buf(),
            source,
        };
        let c_path = CString::new(path.as_os_str().as_bytes()).map_err(|_| {
            open_err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "path contains a NUL byte",
            ))
        })?;
        loop {
            // SAFETY: `c_path` is a valid NUL-terminated string.
            let fd = unsafe {
                libc::open(
                    c_path.as_ptr(),
                    libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
                )
            };
            if fd >= 0 {
                // SAFETY: `fd` was just opened and is owned by nobody else.
                return Ok(unsafe { OwnedFd::from_raw_fd(fd) });
            }
            let err = io::Error::last_os_error();
            if err.kind() != io::ErrorKind::Interrupted {
                return Err(open_err(err));
            }
        }
    }

    impl V4l2Camera {
        /// Opens `path` (O_RDWR | O_NONBLOCK | O_CLOEXEC), checks it is a streaming video capture
        /// device, asks for YUYV at `want_w x want_h` (the driver may answer with another size,
        /// accepted, or RGB24, accepted; anything else is a [`V4l2Error::Format`]), maps
        /// `buffers` driver buffers (1..=32; the driver may grant more or fewer), queues them
        /// all and starts streaming. The driver's colour quantisation is not consulted: YUYV
        /// is read as BT.601 limited range.
        pub fn open(
            path: &Path,
            want_w: u32,
            want_h: u32,
            buffers: u32,
        ) -> Result<Self, V4l2Error> {
            nonzero("want_w", want_w)?;
            nonzero("want_h", want_h)?;
            if !(1..=VIDEO_MAX_FRAME).contains(&buffers) {
                return Err(V4l2Error::Invalid {
                    field: "buffers",
                    value: buffers,
                    requirement: "must be in 1..=32",
                });
            }
            let device = path.to_path_buf();
            let fd = open_fd(path)?;
            let raw = fd.as_raw_fd();
            let ioctl_err = |request: &'static str| {
                let device = device.clone();
                move |source| V4l2Error::Ioctl {
                    device,
                    request,
                    source,
                }
            };
            let driver_err = |field, value: u64, requirement| V4l2Error::Driver {
                device: device.clone(),
                field,
                value,
                requirement,
            };

            let mut cap = V4l2Capability::zeroed();
            ioctl(raw, VIDIOC_QUERYCAP, &mut cap).map_err(ioctl_err("VIDIOC_QUERYCAP"))?;
            let caps = if cap.capabilities & V4L2_CAP_DEVICE_CAPS != 0 {
                cap.device_caps
            } else {
                cap.capabilities
            };
            let needed = V4L2_CAP_VIDEO_CAPTURE | V4L2_CAP_STREAMING;
            if caps & needed != needed {
                return Err(V4l2Error::NotCapture { device, caps });
            }

            let mut fmt = V4l2Format::zeroed();
            fmt.type_ = V4L2_BUF_TYPE_VIDEO_CAPTURE;
            // SAFETY: reading the zeroed union as its `pix` member (all fields are u32, any
            // bit pattern is valid).
            let mut pix = unsafe { fmt.fmt.pix };
            pix.width = want_w;
            pix.height = want_h;
            pix.pixelformat = V4L2_PIX_FMT_YUYV;
            pix.field = V4L2_FIELD_NONE;
            fmt.fmt.pix = pix;
            ioctl(raw, VIDIOC_S_FMT, &mut fmt).map_err(ioctl_err("VIDIOC_S_FMT"))?;
            // SAFETY: as above; for the capture type the driver filled `pix`.
            let pix = unsafe { fmt.fmt.pix };
            let packing = match pix.pixelformat {
                V4L2_PIX_FMT_YUYV => Packing::Yuyv,
                V4L2_PIX_FMT_RGB24 => Packing::Rgb24,
                other => {
                    return Err(V4l2Error::Format {
                        device,
                        wanted: FourCc(V4L2_PIX_FMT_YUYV),
                        got: FourCc(other),
                    })
                }
            };
            if !(1..=super::MAX_SIDE).contains(&pix.width) {
                return Err(driver_err(
                    "width",
                    pix.width.into(),
                    "must be in 1..=32768",
                ));
            }
            if !(1..=super::MAX_SIDE).contains(&pix.height) {
                return Err(driver_err(
                    "height",
                    pix.height.into(),
                    "must be in 1..=32768",
                ));
            }
            if packing == Packing::Yuyv && !pix.width.is_multiple_of(2) {
                return Err(driver_err(
                    "width",
                    pix.width.into(),
                    "must be even for YUYV",
                ));
            }
            // Whole frames only: progressive or both fields interleaved line by line.
            if !matches!(
                pix.field,
                V4L2_FIELD_ANY
                    | V4L2_FIELD_NONE
                    | V4L2_FIELD_INTERLACED
                    | V4L2_FIELD_INTERLACED_TB
                    | V4L2_FIELD_INTERLACED_BT
            ) {
                return Err(driver_err(
                    "field",
                    pix.field.into(),
                    "must be a whole frame (V4L2_FIELD_NONE or _INTERLACED*)",
                ));
            }
            let row_bytes = pix.width as usize * packing.bytes_per_px();
            let stride = match pix.bytesperline as usize {
                0 => row_bytes,
                s if s < row_bytes => {
                    return Err(driver_err(
                        "bytesperline",
                        pix.bytesperline.into(),
                        "must be at least width x bytes per pixel",
                    ))
                }
                s => s,
            };
            let layout = SrcLayout {
                packing,
                width: pix.width,
                height: pix.height,
                stride,
            };
            let format = CameraFormat {
                width: pix.width,
                height: pix.height,
                fourcc: FourCc(pix.pixelformat),
                bytes_per_line: stride as u32,
            };

            let mut req = V4l2RequestBuffers::zeroed();
            req.count = buffers;
            req.type_ = V4L2_BUF_TYPE_VIDEO_CAPTURE;
            req.memory = V4L2_MEMORY_MMAP;
            ioctl(raw, VIDIOC_REQBUFS, &mut req).map_err(ioctl_err("VIDIOC_REQBUFS"))?;
            if !(1..=VIDEO_MAX_FRAME).contains(&req.count) {
                return Err(driver_err(
                    "count",
                    req.count.into(),
                    "must be in 1..=32 (VIDIOC_REQBUFS)",
                ));
            }

            let mut maps = Vec::with_capacity(req.count as usize);
            for index in 0..req.count {
                let mut buf = capture_buffer(index);
                ioctl(raw, VIDIOC_QUERYBUF, &mut buf).map_err(ioctl_err("VIDIOC_QUERYBUF"))?;
                let len = buf.length as usize;
                if len < layout.min_len() {
                    return Err(driver_err(
                        "length",
                        buf.length.into(),
                        "is smaller than one frame (VIDIOC_QUERYBUF)",
                    ));
                }
                // SAFETY: for V4L2_MEMORY_MMAP the driver sets `m.offset`.
                let offset = unsafe { buf.m.offset };
                // SAFETY: a fresh shared mapping of the driver's buffer at the offset it gave;
                // no existing memory is affected.
                let ptr = unsafe {
                    libc::mmap(
                        std::ptr::null_mut(),
                        len,
                        libc::PROT_READ | libc::PROT_WRITE,
                        libc::MAP_SHARED,
                        raw,
                        offset as libc::off_t,
                    )
                };
                let ptr = match NonNull::new(ptr.cast::<u8>()) {
                    Some(p) if ptr != libc::MAP_FAILED => p,
                    _ => {
                        return Err(V4l2Error::Mmap {
                            device,
                            index,
                            len,
                            source: io::Error::last_os_error(),
                        })
                    }
                };
                maps.push(Mapping { ptr, len });
            }

            for index in 0..req.count {
                let mut buf = capture_buffer(index);
                ioctl(raw, VIDIOC_QBUF, &mut buf).map_err(ioctl_err("VIDIOC_QBUF"))?;
            }
            let mut ty = V4L2_BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
            ioctl(raw, VIDIOC_STREAMON, &mut ty).map_err(ioctl_err("VIDIOC_STREAMON"))?;

            Ok(Self {
                device,
                format,
                layout,
                maps,
                fd,
            })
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
            self.maps.len()
        }

        /// Waits up to `timeout_ms` (negative: no limit; 0: do not wait) for the next frame,
        /// converts it into `dst_rgb` (`dst_w x dst_h` RGB8, centre-cropped and bilinearly
        /// resampled as [`super::yuyv_to_rgb_into`]) and gives the buffer back to the driver.
        /// Allocates nothing on success. A frame flagged V4L2_BUF_FLAG_ERROR or shorter than
        /// the format is an error ([`V4l2Error::CorruptBuffer`], [`V4l2Error::ShortBuffer`]);
        /// its buffer is requeued all the same and the next call can succeed. On such an error
        /// `dst_rgb` is left untouched; the destination is checked before a frame is taken.
        pub fn capture_into(
            &mut self,
            dst_rgb: &mut [u8],
            dst_w: u32,
            dst_h: u32,
            timeout_ms: i32,
        ) -> Result<CapturedFrame, V4l2Error> {
            check_dst(dst_rgb.len(), dst_w, dst_h)?;
            let (buf, t_dequeue_ns) = self.dequeue(timeout_ms)?;
            let index = buf.index;
            let Some(map) = self.maps.get(index as usize) else {
                // Not one of ours: nothing to requeue.
                return Err(V4l2Error::Driver {
                    device: self.device.clone(),
                    field: "index",
                    value: index.into(),
                    requirement: "is not a buffer of this queue (VIDIOC_DQBUF)",
                });
            };
            let result = self.convert_buffer(map, &buf, dst_rgb, dst_w, dst_h, t_dequeue_ns);
            let mut requeue = capture_buffer(index);
            ioctl(self.fd.as_raw_fd(), VIDIOC_QBUF, &mut requeue).map_err(|source| {
                V4l2Error::Ioctl {
                    device: self.device.clone(),
                    request: "VIDIOC_QBUF",
                    source,
                }
            })?;
            result
        }

        /// poll() then VIDIOC_DQBUF, both retried on EINTR (with the remaining time) and the
        /// dequeue on EAGAIN (woken without a filled buffer). Returns the buffer and
        /// CLOCK_MONOTONIC at dequeue.
        fn dequeue(&self, timeout_ms: i32) -> Result<(V4l2Buffer, u64), V4l2Error> {
            let fd = self.fd.as_raw_fd();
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
                        device: self.device.clone(),
                        source: err,
                    });
                }
                if rc == 0 {
                    return Err(V4l2Error::Timeout {
                        device: self.device.clone(),
                        ms: timeout_ms,
                    });
                }
                if pfd.revents & libc::POLLIN == 0 {
                    return Err(V4l2Error::PollEvents {
                        device: self.device.clone(),
                        revents: pfd.revents,
                    });
                }
                let mut buf = capture_buffer(0);
                match ioctl(fd, VIDIOC_DQBUF, &mut buf) {
                    Ok(()) => return Ok((buf, monotonic_ns())),
                    Err(e) if e.raw_os_error() == Some(libc::EAGAIN) => continue,
                    Err(source) => {
                        return Err(V4l2Error::Ioctl {
                            device: self.device.clone(),
                            request: "VIDIOC_DQBUF",
                            source,
                        })
                    }
                }
            }
        }

        /// Checks a dequeued buffer (`map` is its mapping) and converts it into `dst`.
        fn convert_buffer(
            &self,
            map: &Mapping,
            buf: &V4l2Buffer,
            dst: &mut [u8],
            dst_w: u32,
            dst_h: u32,
            t_dequeue_ns: u64,
        ) -> Result<CapturedFrame, V4l2Error> {
            if buf.flags & V4L2_BUF_FLAG_ERROR != 0 {
                return Err(V4l2Error::CorruptBuffer {
                    device: self.device.clone(),
                    index: buf.index,
                    sequence: buf.sequence,
                });
            }
            let used = (buf.bytesused as usize).min(map.len);
            let expected = self.layout.min_len();
            if used < expected {
                return Err(V4l2Error::ShortBuffer {
                    device: self.device.clone(),
                    index: buf.index,
                    sequence: buf.sequence,
                    expected,
                    got: buf.bytesused as usize,
                });
            }
            // SAFETY: the buffer is dequeued, so the driver does not write it until it is
            // queued again (after this borrow ends); `used <= map.len`, the mapped length.
            let src = unsafe { std::slice::from_raw_parts(map.ptr.as_ptr(), used) };
            convert(src, self.layout, dst, dst_w, dst_h)?;
            Ok(CapturedFrame {
                sequence: buf.sequence,
                t_capture_ns: buffer_time_ns(buf).unwrap_or(t_dequeue_ns),
            })
        }
    }

    impl Drop for V4l2Camera {
        fn drop(&mut self) {
            let mut ty = V4L2_BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
            if let Err(e) = ioctl(self.fd.as_raw_fd(), VIDIOC_STREAMOFF, &mut ty) {
                tracing::warn!("{}: VIDIOC_STREAMOFF failed: {e}", self.device.display());
            }
            // Then `maps` (munmap) and `fd` (close) drop, in field order.
        }
    }

    /// A capture/MMAP buffer descriptor for `index`, everything else zero.
    fn capture_buffer(index: u32) -> V4l2Buffer {
        let mut buf = V4l2Buffer::zeroed();
        buf.index = index;
        buf.type_ = V4L2_BUF_TYPE_VIDEO_CAPTURE;
        buf.memory = V4L2_MEMORY_MMAP;
        buf
    }

    /// The buffer's timestamp in CLOCK_MONOTONIC ns, if the driver flags it monotonic and it is
    /// a valid, non-zero time.
    fn buffer_time_ns(buf: &V4l2Buffer) -> Option<u64> {
        if buf.flags & V4L2_BUF_FLAG_TIMESTAMP_MASK != V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC {
            return None;
        }
        let s = u64::try_from(buf.timestamp.tv_sec).ok()?;
        let us = u64::try_from(buf.timestamp.tv_usec).ok()?;
        if us >= 1_000_000 {
            return None;
        }
        let ns = s.checked_mul(1_000_000_000)?.checked_add(us * 1000)?;
        (ns != 0).then_some(ns)
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn v4l2_timestamp_monotonic_or_fallback() {
            let mut buf = capture_buffer(0);
            buf.timestamp.tv_sec = 12;
            buf.timestamp.tv_usec = 345_678;
            assert_eq!(
                buffer_time_ns(&buf),
                None,
                "unflagged timestamp is not used"
            );
            buf.flags = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC;
            assert_eq!(buffer_time_ns(&buf), Some(12_345_678_000));
            buf.timestamp.tv_usec = 1_000_000;
            assert_eq!(buffer_time_ns(&buf), None);
            buf.timestamp.tv_sec = -1;
            buf.timestamp.tv_usec = 0;
            assert_eq!(buffer_time_ns(&buf), None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn v4l2_fourcc_codes() {
        assert_eq!(sys::V4L2_PIX_FMT_YUYV, 0x5659_5559);
        assert_eq!(
            FourCc(sys::V4L2_PIX_FMT_YUYV).to_string(),
            "YUYV (0x56595559)"
        );
        assert_eq!(FourCc::new(b"RGB3").0, sys::V4L2_PIX_FMT_RGB24);
        assert_eq!(FourCc(0x0000_0001).to_string(), ".... (0x00000001)");
    }

    #[test]
    fn v4l2_ioc_encoding() {
        // _IOWR('V', 5, 208 bytes): dir 3, size 208, type 'V', nr 5.
        let n = sys::ioc(sys::IOC_READ | sys::IOC_WRITE, b'V', 5, 208);
        assert_eq!(n >> 30, 3);
        assert_eq!((n >> 16) & 0x3fff, 208);
        assert_eq!((n >> 8) & 0xff, u32::from(b'V'));
        assert_eq!(n & 0xff, 5);
        assert_eq!(sys::VIDIOC_STREAMON >> 30, sys::IOC_WRITE);
        assert_eq!(sys::VIDIOC_QUERYCAP >> 30, sys::IOC_READ);
    }

    #[cfg(feature = "v4l2")]
    #[test]
    fn v4l2_open_missing_device_names_the_path() {
        let path = std::path::Path::new("/dev/video-hvs-none");
        let err = V4l2Camera::open(path, 640, 480, 4).unwrap_err();
        match &err {
            V4l2Error::Open { device, source } => {
                assert_eq!(device, path);
                assert_eq!(source.kind(), io::ErrorKind::NotFound);
            }
            other => panic!("expected an Open error, got {other:?}"),
        }
        assert!(err.to_string().contains("/dev/video-hvs-none"), "{err}");
    }

    #[cfg(feature = "v4l2")]
    #[test]
    fn v4l2_open_dev_null_fails_querycap() {
        let path = std::path::Path::new("/dev/null");
        let err = V4l2Camera::open(path, 640, 480, 4).unwrap_err();
        match &err {
            V4l2Error::Ioctl {
                device,
                request,
                source,
            } => {
                assert_eq!(device, path);
                assert_eq!(*request, "VIDIOC_QUERYCAP");
                assert_eq!(source.raw_os_error(), Some(libc::ENOTTY));
            }
            other => panic!("expected an Ioctl error, got {other:?}"),
        }
        assert!(
            err.to_string().contains("/dev/null: ioctl VIDIOC_QUERYCAP"),
            "{err}"
        );
    }

    #[cfg(feature = "v4l2")]
    #[test]
    fn v4l2_open_rejects_bad_arguments_before_opening() {
        let path = std::path::Path::new("/dev/video-hvs-none");
        let err = V4l2Camera::open(path, 640, 480, 0).unwrap_err();
        assert!(matches!(
            err,
            V4l2Error::Invalid {
                field: "buffers",
                value: 0,
                ..
            }
        ));
        let err = V4l2Camera::open(path, 0, 480, 4).unwrap_err();
        assert!(matches!(
            err,
            V4l2Error::Invalid {
                field: "want_w",
                ..
            }
        ));
    }
}
