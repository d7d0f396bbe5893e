//! MJPEG frames (what USB cameras send at full resolution and frame rate) into the controller's
//! RGB8 image: the JPEG is decoded at the smallest of JPEG's DCT-domain scales (1, 1/2, 1/4,
//! 1/8 of full size, `jpeg-decoder`'s IDCT scaling, as libjpeg-turbo's `scale_num/denom`) that
//! still gives the crop at least the destination's pixels, then centre-cropped and resampled as
//! the other formats are ([`rgb24_to_rgb_into`]). A 2048 x 1536 frame for a 224 x 224 image
//! decodes at 1/4 (512 x 384): a sixteenth of the full decode's pixels. Anything the decoder
//! refuses (truncated data, a bad marker, an unsupported process or pixel format) is an error
//! naming what it was, and a panic inside the decoder is caught and refused the same way: a
//! bad frame is skipped and counted, never the end of the capture process. What it cannot
//! catch: bits flipped inside the entropy-coded data mostly decode to a garbled frame of the
//! right size (JPEG carries no checksum); only a check on the estimate can catch those.
//!
//! Not yet used by the V4L2 device (it negotiates YUYV or RGB24): the conversion and its
//! figures (`hvs bench capture`) come first.

use std::panic::{catch_unwind, AssertUnwindSafe};

use super::{rgb24_to_rgb_into, V4l2Error};

/// Why an MJPEG frame was refused.
#[derive(Debug, thiserror::Error)]
pub enum MjpegError {
    #[error("MJPEG frame ({bytes} bytes) does not decode")]
    Decode {
        bytes: usize,
        #[source]
        source: jpeg_decoder::Error,
    },
    #[error("MJPEG frame ({bytes} bytes): the decoder panicked on it (refused)")]
    DecoderPanicked { bytes: usize },
    #[error("MJPEG frame is {got_w} x {got_h} px, the camera streams {want_w} x {want_h}")]
    Size {
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error("MJPEG frame has pixel format {format:?}: only 8-bit RGB (YCbCr) is read")]
    PixelFormat { format: jpeg_decoder::PixelFormat },
    #[error(transparent)]
    Convert(#[from] V4l2Error),
}

/// The DCT-domain scale a frame of `src` pixels is decoded at for a `dst` image: the largest
/// reduction `1/n` (n = 1, 2, 4, 8) whose centre crop to the destination's aspect ratio still
/// has at least the destination's pixels on both axes.
pub fn decode_scale(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> u32 {
    // The crop of the full frame, as the resample takes it.
    let (crop_w, crop_h) =
        if u64::from(src_w) * u64::from(dst_h) > u64::from(src_h) * u64::from(dst_w) {
            (
                (u64::from(src_h) * u64::from(dst_w) / u64::from(dst_h)) as u32,
                src_h,
            )
        } else {
            (
                src_w,
                (u64::from(src_w) * u64::from(dst_h) / u64::from(dst_w)) as u32,
            )
        };
    [8, 4, 2]
        .into_iter()
        .find(|n| crop_w / n >= dst_w && crop_h / n >= dst_h)
        .unwrap_or(1)
}

/// Decodes one MJPEG frame of a camera streaming `src_w x src_h` into `dst` (`dst_w x dst_h`
/// RGB8) at [`decode_scale`]; `full_size` decodes at full size instead (the baseline of
/// `hvs bench capture`). Returns the size it decoded at.
pub fn mjpeg_to_rgb_into(
    jpeg: &[u8],
    (src_w, src_h): (u32, u32),
    dst: &mut [u8],
    (dst_w, dst_h): (u32, u32),
    full_size: bool,
) -> Result<(u32, u32), MjpegError> {
    let bytes = jpeg.len();
    let n = if full_size {
        1
    } else {
        decode_scale(src_w, src_h, dst_w, dst_h)
    };
    let decoded = catch_unwind(AssertUnwindSafe(|| decode(jpeg, (src_w, src_h), n)))
        .map_err(|_| MjpegError::DecoderPanicked { bytes })??;
    let (w, h, rgb) = decoded;
    rgb24_to_rgb_into(&rgb, w, h, dst, dst_w, dst_h)?;
    Ok((w, h))
}

/// The frame decoded at `1/n`: its size and RGB8 pixels.
fn decode(
    jpeg: &[u8],
    (src_w, src_h): (u32, u32),
    n: u32,
) -> Result<(u32, u32, Vec<u8>), MjpegError> {
    let bytes = jpeg.len();
    let err = |source| MjpegError::Decode { bytes, source };
    let mut decoder = jpeg_decoder::Decoder::new(jpeg);
    decoder.read_info().map_err(err)?;
    let info = decoder.info().ok_or(MjpegError::Size {
        got_w: 0,
        got_h: 0,
        want_w: src_w,
        want_h: src_h,
    })?;
    if (u32::from(info.width), u32::from(info.height)) != (src_w, src_h) {
        return Err(MjpegError::Size {
            got_w: info.width.into(),
            got_h: info.height.into(),
            want_w: src_w,
            want_h: src_h,
        });
    }
    if info.pixel_format != jpeg_decoder::PixelFormat::RGB24 {
        return Err(MjpegError::PixelFormat {
            format: info.pixel_format,
        });
    }
    // The decoder takes the smallest scale that is at least the size asked for.
    let want = |side: u32| u16::try_from(side.div_ceil(n)).unwrap_or(u16::MAX);
    let (w, h) = decoder.scale(want(src_w), want(src_h)).map_err(err)?;
    let rgb = decoder.decode().map_err(err)?;
    Ok((u32::from(w), u32::from(h), rgb))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2048 x 1536 test frame: smooth gradients and a sharp square, as JPEG at `quality`.
    fn frame_jpeg(w: u16, h: u16, quality: u8) -> (Vec<u8>, Vec<u8>) {
        let mut rgb = Vec::with_capacity(usize::from(w) * usize::from(h) * 3);
        for y in 0..h {
            for x in 0..w {
                let inside = (w / 3..2 * w / 3).contains(&x) && (h / 3..2 * h / 3).contains(&y);
                let base = [(x / 8) as u8, (y / 6) as u8, ((x + y) / 14) as u8];
                rgb.extend(base.map(|v| if inside { 255 - v } else { v }));
            }
        }
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, quality)
            .encode(&rgb, w, h, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        (jpeg, rgb)
    }

    #[test]
    fn the_scale_keeps_the_crop_at_least_as_large_as_the_image() {
        assert_eq!(decode_scale(2048, 1536, 224, 224), 4);
        assert_eq!(decode_scale(1920, 1080, 224, 224), 4);
        assert_eq!(decode_scale(640, 480, 224, 224), 2);
        assert_eq!(decode_scale(320, 240, 224, 224), 1);
        assert_eq!(decode_scale(2048, 1536, 2048, 1536), 1);
    }

    #[test]
    fn a_scaled_decode_is_within_a_few_levels_of_the_full_sized_one() {
        let (jpeg, _) = frame_jpeg(2048, 1536, 85);
        let (mut scaled, mut full) = (vec![0u8; 224 * 224 * 3], vec![0u8; 224 * 224 * 3]);
        let at = mjpeg_to_rgb_into(&jpeg, (2048, 1536), &mut scaled, (224, 224), false).unwrap();
        assert_eq!(at, (512, 384));
        let at = mjpeg_to_rgb_into(&jpeg, (2048, 1536), &mut full, (224, 224), true).unwrap();
        assert_eq!(at, (2048, 1536));
        let diff: Vec<i32> = (scaled.iter().zip(&full))
            .map(|(a, b)| (i32::from(*a) - i32::from(*b)).abs())
            .collect();
        let mean = diff.iter().sum::<i32>() as f64 / diff.len() as f64;
        let max = *diff.iter().max().unwrap();
        // The two take their two taps from different decodes: the full-size path samples the
        // square's edges where the scaled one averaged them.
        assert!(mean < 2.0, "mean |scaled - full| {mean:.2} levels");
        assert!(
            max <= 96,
            "max |scaled - full| {max} levels (at the square's edges)"
        );
    }

    #[test]
    fn a_frame_of_another_size_is_refused() {
        let (jpeg, _) = frame_jpeg(320, 240, 85);
        let mut dst = vec![0u8; 224 * 224 * 3];
        let e = mjpeg_to_rgb_into(&jpeg, (640, 480), &mut dst, (224, 224), false).unwrap_err();
        assert!(matches!(e, MjpegError::Size { got_w: 320, .. }), "{e}");
    }

    #[test]
    fn truncated_frames_and_broken_markers_are_refused_and_none_panics() {
        use rand::{Rng, SeedableRng};
        let (jpeg, _) = frame_jpeg(640, 480, 85);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(32);
        let mut dst = vec![0u8; 224 * 224 * 3];
        let mut outcomes = std::collections::BTreeMap::<&str, (u32, u32)>::new();
        for k in 0..100 {
            let mut bad = jpeg.clone();
            let kind = match k % 3 {
                0 => {
                    bad.truncate(rng.gen_range(2..jpeg.len() - 2));
                    "truncated"
                }
                1 => {
                    for _ in 0..rng.gen_range(1..8) {
                        let i = rng.gen_range(2..bad.len() - 2);
                        bad[i] ^= 1 << rng.gen_range(0..8);
                    }
                    "flipped bits"
                }
                _ => {
                    // A marker replaced: the SOI, a segment's, or the EOI.
                    let markers: Vec<usize> = (0..bad.len() - 1)
                        .filter(|&i| bad[i] == 0xFF && bad[i + 1] != 0 && bad[i + 1] != 0xFF)
                        .collect();
                    let i = markers[rng.gen_range(0..markers.len())];
                    bad[i + 1] = rng.gen_range(0x01..0xBF);
                    "wrong marker"
                }
            };
            let refused = mjpeg_to_rgb_into(&bad, (640, 480), &mut dst, (224, 224), false).is_err();
            let e = outcomes.entry(kind).or_default();
            e.0 += u32::from(refused);
            e.1 += 1;
        }
        // Truncation and broken markers are refused, every one. Flipped bits in the entropy-
        // coded data mostly decode (JPEG carries no checksum): a garbled frame of the right
        // size, which only a check on the estimate can catch; none of them panics.
        for kind in ["truncated", "wrong marker"] {
            let (refused, of) = outcomes[kind];
            assert_eq!(refused, of, "{kind}: {refused} of {of} refused");
        }
        let (refused, of) = outcomes["flipped bits"];
        assert!(
            of == 33 && refused < of,
            "flipped bits: {refused} of {of} refused"
        );
    }
}
