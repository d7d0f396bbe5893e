//! Tests of the conversion.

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
