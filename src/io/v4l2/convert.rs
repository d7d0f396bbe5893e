//! The pure frame conversion: YUYV or RGB24 -> centre crop + bilinear resample into a
//! caller's RGB8 buffer (see the parent module's documentation).

use super::V4l2Error;
use crate::core::lens::centre_crop;

/// How the source pixels are packed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Packing {
    /// `Y0 U Y1 V` per two pixels (V4L2_PIX_FMT_YUYV).
    Yuyv,
    /// `R G B` per pixel (V4L2_PIX_FMT_RGB24).
    Rgb24,
}

impl Packing {
    pub(super) const fn bytes_per_px(self) -> usize {
        match self {
            Packing::Yuyv => 2,
            Packing::Rgb24 => 3,
        }
    }
}

/// A validated source layout: non-zero size, even width for YUYV, `stride >= width * bpp`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct SrcLayout {
    pub(super) packing: Packing,
    pub(super) width: u32,
    pub(super) height: u32,
    /// Bytes from one row to the next.
    pub(super) stride: usize,
}

impl SrcLayout {
    /// Bytes of one row's pixels.
    pub(super) fn row_bytes(&self) -> usize {
        self.width as usize * self.packing.bytes_per_px()
    }

    /// Smallest buffer that holds the image (the last row needs no padding).
    pub(super) fn min_len(&self) -> usize {
        self.stride * (self.height as usize - 1) + self.row_bytes()
    }
}

pub(super) fn nonzero(field: &'static str, value: u32) -> Result<(), V4l2Error> {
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
pub(super) const MAX_SIDE: u32 = 1 << 15;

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
pub(super) fn check_dst(dst_len: usize, dst_w: u32, dst_h: u32) -> Result<(), V4l2Error> {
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
pub(super) fn convert(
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

#[cfg(test)]
mod tests;
