//! The pure frame conversion: YUYV or RGB24 -> centre crop + bilinear resample into a
//! caller's RGB8 buffer (see the parent module's documentation).

use super::V4l2Error;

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
}
