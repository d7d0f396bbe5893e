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

// ---------------------------------------------------------------------------------------------
// Conversion
// ---------------------------------------------------------------------------------------------

/// How the source pixels are packed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Packing {
    /// `Y0 U Y1 V` per two pixels (V4L2_PIX_FMT_YUYV).
    Yuyv,
    /// `R G B` per pixel (V4L2_PIX_FMT_RGB24).
    Rgb24,
}

impl Packing {
    const fn bytes_per_px(self) -> usize {
        match self {
            Packing::Yuyv => 2,
            Packing::Rgb24 => 3,
        }
    }
}

/// A validated source layout: non-zero size, even width for YUYV, `stride >= width * bpp`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct SrcLayout {
    packing: Packing,
    width: u32,
    height: u32,
    /// Bytes from one row to the next.
    stride: usize,
}

impl SrcLayout {
    /// Bytes of one row's pixels.
    fn row_bytes(&self) -> usize {
        self.width as usize * self.packing.bytes_per_px()
    }

    /// Smallest buffer that holds the image (the last row needs no padding).
    fn min_len(&self) -> usize {
        self.stride * (self.height as usize - 1) + self.row_bytes()
    }
}

fn nonzero(field: &'static str, value: u32) -> Result<(), V4l2Error> {
    if value == 0 {
        return Err(V4l2Error::Invalid {
            field,
            value,
            requirement: "must be at least 1",
        });
    }
    Ok(())
}

/// Largest image side accepted (V4L2 drivers stay far below; keeps every product in range).
const MAX_SIDE: u32 = 1 << 15;

fn side(field: &'static str, value: u32) -> Result<(), V4l2Error> {
    nonzero(field, value)?;
    if value > MAX_SIDE {
        return Err(V4l2Error::Invalid {
            field,
            value,
            requirement: "must be at most 32768",
        });
    }
    Ok(())
}

/// A packed (unpadded) source of `width x height`, checked.
fn packed_layout(packing: Packing, width: u32, height: u32) -> Result<SrcLayout, V4l2Error> {
    side("src_w", width)?;
    side("src_h", height)?;
    if packing == Packing::Yuyv && !width.is_multiple_of(2) {
        return Err(V4l2Error::Invalid {
            field: "src_w",
            value: width,
            requirement: "must be even for YUYV (two pixels share one U/V pair)",
        });
    }
    let layout = SrcLayout {
        packing,
        width,
        height,
        stride: width as usize * packing.bytes_per_px(),
    };
    Ok(layout)
}

/// Checks the RGB8 destination: non-zero sides and `dst_w * dst_h * 3` bytes.
fn check_dst(dst_len: usize, dst_w: u32, dst_h: u32) -> Result<(), V4l2Error> {
    side("dst_w", dst_w)?;
    side("dst_h", dst_h)?;
    let expected = dst_w as usize * dst_h as usize * 3;
    if dst_len != expected {
        return Err(V4l2Error::Length {
            field: "dst",
            expected,
            got: dst_len,
        });
    }
    Ok(())
}

/// Converts packed YUYV 4:2:2 (`src_w * src_h * 2` bytes, `src_w` even; BT.601 limited range)
/// into packed RGB8 `dst` (`dst_w * dst_h * 3` bytes): centre crop to the destination's aspect
/// ratio, bilinear resampling (see the module documentation), clamped to 0..=255.
pub fn yuyv_to_rgb_into(
    src: &[u8],
    src_w: u32,
    src_h: u32,
    dst: &mut [u8],
    dst_w: u32,
    dst_h: u32,
) -> Result<(), V4l2Error> {
    let layout = packed_layout(Packing::Yuyv, src_w, src_h)?;
    convert_exact(src, layout, dst, dst_w, dst_h)
}

/// Converts packed RGB24 (`src_w * src_h * 3` bytes) into packed RGB8 `dst` with the same crop
/// and bilinear resampling as [`yuyv_to_rgb_into`] (an exact copy when the sizes are equal).
pub fn rgb24_to_rgb_into(
    src: &[u8],
    src_w: u32,
    src_h: u32,
    dst: &mut [u8],
    dst_w: u32,
    dst_h: u32,
) -> Result<(), V4l2Error> {
    let layout = packed_layout(Packing::Rgb24, src_w, src_h)?;
    convert_exact(src, layout, dst, dst_w, dst_h)
}

fn convert_exact(
    src: &[u8],
    layout: SrcLayout,
    dst: &mut [u8],
    dst_w: u32,
    dst_h: u32,
) -> Result<(), V4l2Error> {
    let expected = layout.stride * layout.height as usize;
    if src.len() != expected {
        return Err(V4l2Error::Length {
            field: "src",
            expected,
            got: src.len(),
        });
    }
    convert(src, layout, dst, dst_w, dst_h)
}

/// Converts a source with a validated layout (`src` at least [`SrcLayout::min_len`] bytes,
/// checked again here) into `dst`.
fn convert(
    src: &[u8],
    layout: SrcLayout,
    dst: &mut [u8],
    dst_w: u32,
    dst_h: u32,
) -> Result<(), V4l2Error> {
    check_dst(dst.len(), dst_w, dst_h)?;
    if src.len() < layout.min_len() {
        return Err(V4l2Error::Length {
            field: "src",
            expected: layout.min_len(),
            got: src.len(),
        });
    }
    let (x_off, y_off, crop_w, crop_h) = centre_crop(layout.width, layout.height, dst_w, dst_h);
    let ax = Axis::new(x_off, crop_w, dst_w);
    let ay = Axis::new(y_off, crop_h, dst_h);
    let row_bytes = layout.row_bytes();
    for (dy, dst_row) in dst.chunks_exact_mut(dst_w as usize * 3).enumerate() {
        let (y0, y1, wy) = ay.tap(dy as u32);
        let r0 = &src[y0 * layout.stride..][..row_bytes];
        let r1 = &src[y1 * layout.stride..][..row_bytes];
        match layout.packing {
            Packing::Yuyv => yuyv_row(r0, r1, wy, &ax, dst_row),
            Packing::Rgb24 => rgb_row(r0, r1, wy, &ax, dst_row),
        }
    }
    Ok(())
}

/// The centred crop of `src_w x src_h` with the aspect ratio of `dst_w x dst_h`:
/// `(x_off, y_off, crop_w, crop_h)`. The cropped side is rounded to the nearest pixel.
fn centre_crop(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> (u32, u32, u32, u32) {
    let (sw, sh, dw, dh) = (
        u64::from(src_w),
        u64::from(src_h),
        u64::from(dst_w),
        u64::from(dst_h),
    );
    if sw * dh > dw * sh {
        // Source wider than the destination: keep the full height, crop the width.
        let cw = ((sh * dw + dh / 2) / dh).clamp(1, sw);
        (((sw - cw) / 2) as u32, 0, cw as u32, src_h)
    } else {
        let ch = ((sw * dh + dw / 2) / dw).clamp(1, sh);
        (0, ((sh - ch) / 2) as u32, src_w, ch as u32)
    }
}

/// Bilinear taps along one axis: output index -> (first source index, second, weight of the
/// second in 1/256).
#[derive(Debug, Clone, Copy)]
struct Axis {
    /// Source position of output 0 in the crop, 16.16 fixed point.
    start: i64,
    /// Source pixels per output pixel, 16.16.
    step: i64,
    /// Crop offset in the source.
    off: usize,
    /// Last index in the crop.
    last: i64,
}

impl Axis {
    fn new(off: u32, crop: u32, out: u32) -> Self {
        let step = (i64::from(crop) << 16) / i64::from(out);
        Self {
            start: step / 2 - (1 << 15),
            step,
            off: off as usize,
            last: i64::from(crop) - 1,
        }
    }

    #[inline]
    fn tap(&self, d: u32) -> (usize, usize, i32) {
        let pos = (self.start + i64::from(d) * self.step).clamp(0, self.last << 16);
        let i0 = pos >> 16;
        let i1 = (i0 + 1).min(self.last);
        let w = ((pos >> 8) & 0xff) as i32;
        (self.off + i0 as usize, self.off + i1 as usize, w)
    }
}

/// Bilinear blend of four samples with 8-bit weights; the result is in 1/65536 units.
#[inline]
fn blend(a: i32, b: i32, c: i32, d: i32, wx: i32, wy: i32) -> i32 {
    let top = a * (256 - wx) + b * wx;
    let bottom = c * (256 - wx) + d * wx;
    top * (256 - wy) + bottom * wy
}

/// Y, U, V of pixel `x` of a YUYV row (the U/V pair of its two-pixel group).
#[inline]
fn yuyv_at(row: &[u8], x: usize) -> [i32; 3] {
    let pair = (x & !1) * 2;
    [
        i32::from(row[2 * x]),
        i32::from(row[pair + 1]),
        i32::from(row[pair + 3]),
    ]
}

fn yuyv_row(r0: &[u8], r1: &[u8], wy: i32, ax: &Axis, dst_row: &mut [u8]) {
    for (dx, px) in dst_row.chunks_exact_mut(3).enumerate() {
        let (x0, x1, wx) = ax.tap(dx as u32);
        let (a, b, c, d) = (
            yuyv_at(r0, x0),
            yuyv_at(r0, x1),
            yuyv_at(r1, x0),
            yuyv_at(r1, x1),
        );
        // 1/65536 units down to 1/16 (rounded).
        let ch = |i: usize| (blend(a[i], b[i], c[i], d[i], wx, wy) + (1 << 11)) >> 12;
        px.copy_from_slice(&yuv16_to_rgb(ch(0), ch(1), ch(2)));
    }
}

fn rgb_row(r0: &[u8], r1: &[u8], wy: i32, ax: &Axis, dst_row: &mut [u8]) {
    for (dx, px) in dst_row.chunks_exact_mut(3).enumerate() {
        let (x0, x1, wx) = ax.tap(dx as u32);
        for (i, out) in px.iter_mut().enumerate() {
            let s = |row: &[u8], x: usize| i32::from(row[3 * x + i]);
            let v = blend(s(r0, x0), s(r0, x1), s(r1, x0), s(r1, x1), wx, wy);
            *out = ((v + (1 << 15)) >> 16) as u8;
        }
    }
}

/// BT.601 limited range YUV -> RGB8, inputs in 1/16 units (nominal Y 16..235, U/V 16..240
/// times 16).
///
/// With Kr = 0.299, Kb = 0.114, Kg = 1 - Kr - Kb:
/// `R = 255/219 (Y-16) + 255/112 (1-Kr) (V-128)`,
/// `G = 255/219 (Y-16) - 255/112 (1-Kb) Kb/Kg (U-128) - 255/112 (1-Kr) Kr/Kg (V-128)`,
/// `B = 255/219 (Y-16) + 255/112 (1-Kb) (U-128)`,
/// i.e. 1.164383, 1.596027, 0.391762, 0.812968, 2.017232, here scaled by 2^14 and rounded.
#[inline]
fn yuv16_to_rgb(y: i32, u: i32, v: i32) -> [u8; 3] {
    const CY: i32 = 19077;
    const CRV: i32 = 26149;
    const CGU: i32 = 6419;
    const CGV: i32 = 13320;
    const CBU: i32 = 33050;
    // 2^14 coefficient scale times 2^4 input scale; add half for rounding.
    const SHIFT: u32 = 18;
    const HALF: i32 = 1 << (SHIFT - 1);
    let c = CY * (y - 16 * 16);
    let d = u - 128 * 16;
    let e = v - 128 * 16;
    let clamp = |v: i32| ((v + HALF) >> SHIFT).clamp(0, 255) as u8;
    [
        clamp(c + CRV * e),
        clamp(c - CGU * d - CGV * e),
        clamp(c + CBU * d),
    ]
}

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

    const RED: [u8; 3] = [81, 90, 240];
    const GREEN: [u8; 3] = [145, 54, 34];
    const BLUE: [u8; 3] = [41, 240, 110];

    /// A YUYV image; `f(x, y)` gives Y, U, V (U/V taken from the even pixel of each pair).
    fn yuyv_image(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
        let mut out = Vec::with_capacity((w * h * 2) as usize);
        for y in 0..h {
            for x in (0..w).step_by(2) {
                let [y0, u, v] = f(x, y);
                let [y1, _, _] = f(x + 1, y);
                out.extend_from_slice(&[y0, u, y1, v]);
            }
        }
        out
    }

    fn rgb_image(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
        (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .flat_map(|(x, y)| f(x, y))
            .collect()
    }

    fn px(img: &[u8], w: u32, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * w + x) * 3) as usize;
        [img[i], img[i + 1], img[i + 2]]
    }

    /// One YUV triple through the public converter (a 2x1 image of it, same size out).
    fn convert_one(yuv: [u8; 3]) -> [u8; 3] {
        let src = yuyv_image(2, 1, |_, _| yuv);
        let mut dst = [0u8; 6];
        yuyv_to_rgb_into(&src, 2, 1, &mut dst, 2, 1).unwrap();
        assert_eq!(dst[..3], dst[3..]);
        [dst[0], dst[1], dst[2]]
    }

    fn float_bt601(yuv: [u8; 3]) -> [f64; 3] {
        let c = 255.0 / 219.0 * (f64::from(yuv[0]) - 16.0);
        let d = f64::from(yuv[1]) - 128.0;
        let e = f64::from(yuv[2]) - 128.0;
        let (kr, kb) = (0.299, 0.114);
        let kg = 1.0 - kr - kb;
        let s = 255.0 / 112.0;
        [
            c + s * (1.0 - kr) * e,
            c - s * (1.0 - kb) * kb / kg * d - s * (1.0 - kr) * kr / kg * e,
            c + s * (1.0 - kb) * d,
        ]
        .map(|v| v.round().clamp(0.0, 255.0))
    }

    fn close(a: [u8; 3], b: [u8; 3], tol: u8) -> bool {
        a.iter().zip(&b).all(|(x, y)| x.abs_diff(*y) <= tol)
    }

    #[test]
    fn v4l2_yuv_black_white_primaries() {
        assert_eq!(convert_one([16, 128, 128]), [0, 0, 0]);
        assert_eq!(convert_one([235, 128, 128]), [255, 255, 255]);
        // Below black and above white clamp.
        assert_eq!(convert_one([0, 128, 128]), [0, 0, 0]);
        assert_eq!(convert_one([255, 128, 128]), [255, 255, 255]);
        // BT.601 100 % colour bars (limited range).
        assert!(
            close(convert_one(RED), [255, 0, 0], 2),
            "{:?}",
            convert_one(RED)
        );
        assert!(close(convert_one(GREEN), [0, 255, 0], 2));
        assert!(close(convert_one(BLUE), [0, 0, 255], 2));
        // A 75 % yellow bar: Y 162, U 44, V 142 -> (191, 191, 0).
        assert!(close(convert_one([162, 44, 142]), [191, 191, 0], 2));
        // An unsaturated colour against the float formula.
        let yuv = [100, 150, 80];
        let f = float_bt601(yuv).map(|v| v as u8);
        assert!(
            close(convert_one(yuv), f, 1),
            "{:?} vs {f:?}",
            convert_one(yuv)
        );
    }

    #[test]
    fn v4l2_yuv_matches_float_bt601_everywhere() {
        let mut worst = 0u8;
        for y in (0..=255u16).step_by(3) {
            for u in (0..=255u16).step_by(5) {
                for v in (0..=255u16).step_by(5) {
                    let yuv = [y as u8, u as u8, v as u8];
                    let got = yuv16_to_rgb(
                        i32::from(yuv[0]) * 16,
                        i32::from(yuv[1]) * 16,
                        i32::from(yuv[2]) * 16,
                    );
                    let want = float_bt601(yuv);
                    for (g, w) in got.iter().zip(want) {
                        worst = worst.max(g.abs_diff(w as u8));
                    }
                }
            }
        }
        assert!(
            worst <= 1,
            "largest difference to the float formula: {worst}"
        );
    }

    #[test]
    fn v4l2_same_size_is_identity() {
        let f = |x: u32, y: u32| [(x * 7) as u8, (y * 13) as u8, ((x + y) * 3) as u8];
        let src = rgb_image(32, 24, f);
        let mut dst = vec![0u8; src.len()];
        rgb24_to_rgb_into(&src, 32, 24, &mut dst, 32, 24).unwrap();
        assert_eq!(dst, src);
        // YUYV at the same size converts pixel by pixel.
        let src = yuyv_image(32, 24, |x, y| {
            [(16 + x * 6) as u8, (x / 2 * 15) as u8, (y * 10) as u8]
        });
        let mut dst = vec![0u8; 32 * 24 * 3];
        yuyv_to_rgb_into(&src, 32, 24, &mut dst, 32, 24).unwrap();
        for (y, x) in [(0, 0), (5, 7), (23, 31), (12, 16)] {
            let yuv = [(16 + x * 6) as u8, (x / 2 * 15) as u8, (y * 10) as u8];
            assert_eq!(px(&dst, 32, x, y), yuv16_to_rgb_u8(yuv), "pixel ({x}, {y})");
        }
    }

    fn yuv16_to_rgb_u8(yuv: [u8; 3]) -> [u8; 3] {
        let [y, u, v] = yuv.map(|c| i32::from(c) * 16);
        yuv16_to_rgb(y, u, v)
    }

    #[test]
    fn v4l2_640x480_halves_map_into_224x224() {
        // Left half red, right half blue; the outer 80 columns (cropped away for a square
        // destination) green.
        let f = |x: u32, _y: u32| match x {
            0..80 | 560.. => GREEN,
            0..320 => RED,
            _ => BLUE,
        };
        let src = yuyv_image(640, 480, f);
        let mut dst = vec![0u8; 224 * 224 * 3];
        yuyv_to_rgb_into(&src, 640, 480, &mut dst, 224, 224).unwrap();
        let (red, blue) = (yuv16_to_rgb_u8(RED), yuv16_to_rgb_u8(BLUE));
        for y in [0, 1, 100, 222, 223] {
            for x in 0..224 {
                let want = if x < 112 { red } else { blue };
                assert_eq!(px(&dst, 224, x, y), want, "pixel ({x}, {y})");
            }
        }

        // The same through RGB24.
        let rgb = |x: u32, y: u32| yuv16_to_rgb_u8(f(x, y));
        let src = rgb_image(640, 480, rgb);
        rgb24_to_rgb_into(&src, 640, 480, &mut dst, 224, 224).unwrap();
        for y in [0, 111, 223] {
            for x in 0..224 {
                let want = if x < 112 { red } else { blue };
                assert_eq!(px(&dst, 224, x, y), want, "rgb pixel ({x}, {y})");
            }
        }
    }

    #[test]
    fn v4l2_crop_geometry() {
        assert_eq!(centre_crop(640, 480, 224, 224), (80, 0, 480, 480));
        assert_eq!(centre_crop(480, 640, 224, 224), (0, 80, 480, 480));
        assert_eq!(centre_crop(640, 480, 320, 120), (0, 120, 640, 240));
        assert_eq!(centre_crop(224, 224, 224, 224), (0, 0, 224, 224));
        assert_eq!(centre_crop(1, 1000, 1000, 1), (0, 499, 1, 1));

        // Portrait source: rows outside the central square are cropped, top/bottom halves kept.
        let f = |_x: u32, y: u32| match y {
            0..80 | 560.. => [0, 255, 0],
            0..320 => [200, 0, 0],
            _ => [0, 0, 200],
        };
        let src = rgb_image(480, 640, f);
        let mut dst = vec![0u8; 224 * 224 * 3];
        rgb24_to_rgb_into(&src, 480, 640, &mut dst, 224, 224).unwrap();
        for y in 0..224 {
            let want = if y < 112 { [200, 0, 0] } else { [0, 0, 200] };
            assert_eq!(px(&dst, 224, 50, y), want, "row {y}");
        }

        // A wide destination crops rows of a 4:3 source.
        let f = |_x: u32, y: u32| {
            if (120..360).contains(&y) {
                [9, 9, 9]
            } else {
                [250, 0, 0]
            }
        };
        let src = rgb_image(640, 480, f);
        let mut dst = vec![0u8; 320 * 120 * 3];
        rgb24_to_rgb_into(&src, 640, 480, &mut dst, 320, 120).unwrap();
        assert!(dst.chunks_exact(3).all(|p| p == [9, 9, 9]));
    }

    #[test]
    fn v4l2_bilinear_blends_and_upscales() {
        // A horizontal ramp halved stays a ramp: output x samples source 2x + 0.5.
        let src = rgb_image(8, 2, |x, _| [(x * 20) as u8, 0, 0]);
        let mut dst = vec![0u8; 4 * 3];
        // 8x2 has the 4:1 aspect of 4x1: no crop; both rows blend equally.
        rgb24_to_rgb_into(&src, 8, 2, &mut dst, 4, 1).unwrap();
        let reds: Vec<u8> = dst.chunks_exact(3).map(|p| p[0]).collect();
        assert_eq!(reds, vec![10, 50, 90, 130]);

        // Upscaling a tiny constant image keeps it constant and does not read out of bounds.
        let src = yuyv_image(2, 2, |_, _| [120, 100, 160]);
        let mut dst = vec![0u8; 224 * 224 * 3];
        yuyv_to_rgb_into(&src, 2, 2, &mut dst, 224, 224).unwrap();
        let want = yuv16_to_rgb_u8([120, 100, 160]);
        assert!(dst.chunks_exact(3).all(|p| p == want));
    }

    #[test]
    fn v4l2_padded_rows_are_skipped() {
        let layout = SrcLayout {
            packing: Packing::Rgb24,
            width: 4,
            height: 2,
            stride: 16,
        };
        let mut src = vec![0xee_u8; 16 + 12];
        src[..12].copy_from_slice(&[1; 12]);
        src[16..].copy_from_slice(&[2; 12]);
        let mut dst = vec![0u8; 4 * 2 * 3];
        convert(&src, layout, &mut dst, 4, 2).unwrap();
        assert_eq!(dst[..12], [1; 12]);
        assert_eq!(dst[12..], [2; 12]);
        // One byte short of the last row.
        let err = convert(&src[..27], layout, &mut dst, 4, 2).unwrap_err();
        assert!(matches!(
            err,
            V4l2Error::Length {
                field: "src",
                expected: 28,
                got: 27
            }
        ));
    }

    #[test]
    fn v4l2_wrong_lengths_are_errors() {
        let src = vec![0u8; 640 * 480 * 2];
        let mut dst = vec![0u8; 224 * 224 * 3];
        let err = yuyv_to_rgb_into(&src[1..], 640, 480, &mut dst, 224, 224).unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::Length {
                    field: "src",
                    expected: 614_400,
                    got: 614_399
                }
            ),
            "{err:?}"
        );
        assert_eq!(err.to_string(), "src: 614399 bytes, expected 614400");
        let err = yuyv_to_rgb_into(&src, 640, 480, &mut dst[3..], 224, 224).unwrap_err();
        assert!(
            matches!(err, V4l2Error::Length { field: "dst", .. }),
            "{err:?}"
        );
        // A YUYV-sized buffer passed as RGB24.
        let err = rgb24_to_rgb_into(&src, 640, 480, &mut dst, 224, 224).unwrap_err();
        assert!(matches!(
            err,
            V4l2Error::Length {
                field: "src",
                expected: 921_600,
                ..
            }
        ));
        // Zero sizes.
        let err = rgb24_to_rgb_into(&[], 0, 480, &mut dst, 224, 224).unwrap_err();
        assert!(matches!(
            err,
            V4l2Error::Invalid {
                field: "src_w",
                value: 0,
                ..
            }
        ));
        let rgb = vec![0u8; 640 * 480 * 3];
        let err = rgb24_to_rgb_into(&rgb, 640, 480, &mut [], 0, 224).unwrap_err();
        assert!(matches!(
            err,
            V4l2Error::Invalid {
                field: "dst_w",
                value: 0,
                ..
            }
        ));
    }

    #[test]
    fn v4l2_odd_width_is_an_error_not_a_panic() {
        let src = vec![0u8; 641 * 480 * 2];
        let mut dst = vec![0u8; 224 * 224 * 3];
        let err = yuyv_to_rgb_into(&src, 641, 480, &mut dst, 224, 224).unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::Invalid {
                    field: "src_w",
                    value: 641,
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(err.to_string().starts_with("src_w = 641: must be even"));
        // RGB24 has no pairs: an odd width is fine, and odd destinations too.
        let src = rgb_image(641, 479, |x, y| [x as u8, y as u8, 0]);
        let mut dst = vec![0u8; 223 * 111 * 3];
        rgb24_to_rgb_into(&src, 641, 479, &mut dst, 223, 111).unwrap();
    }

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
