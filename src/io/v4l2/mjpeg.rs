//! MJPEG frames (what USB cameras send at full resolution and frame rate) into the controller's
//! RGB8 image: the JPEG is decoded by libjpeg-turbo (TurboJPEG 2.1, the `turbojpeg` crate over
//! Debian's `libturbojpeg0-dev`) at the smallest of JPEG's DCT-domain scales (1, 1/2, 1/4, 1/8
//! of full size: TurboJPEG's scaled decompression) that still gives the crop at least the
//! destination's pixels, into a buffer allocated once, then centre-cropped and resampled as the
//! other formats are ([`rgb24_to_rgb_into`]). A 2048 x 1536 frame for a 224 x 224 image decodes
//! at 1/4 (512 x 384): a sixteenth of the full decode's pixels. Anything the decoder refuses
//! (truncated data, a bad marker, entropy-coded data that does not add up, another size than
//! the stream's) is an error naming what it was: a bad frame is skipped and counted, never the
//! end of the capture process. What it cannot catch: a corruption that still decodes into
//! valid codes of the right count (JPEG carries no checksum; none of the test's 33 bit flips
//! did), which only a check on the estimate can catch.
//!
//! The V4L2 device streams MJPEG when rt.toml's `[v4l2] prefer_mjpeg` asks for it (or the
//! camera offers nothing else) and decodes each frame here.

use super::{rgb24_to_rgb_into, V4l2Error};

/// Why an MJPEG frame was refused.
#[derive(Debug, thiserror::Error)]
pub enum MjpegError {
    #[error("MJPEG frame ({bytes} bytes) does not decode")]
    Decode {
        bytes: usize,
        #[source]
        source: turbojpeg::Error,
    },
    #[error("MJPEG frame is {got_w} x {got_h} px, the camera streams {want_w} x {want_h}")]
    Size {
        got_w: usize,
        got_h: usize,
        want_w: u32,
        want_h: u32,
    },
    #[error("the MJPEG decoder cannot start")]
    Start {
        #[source]
        source: turbojpeg::Error,
    },
    #[error(transparent)]
    Convert(#[from] V4l2Error),
}

/// The DCT-domain scale a frame of `src` pixels is decoded at for a `dst` image: the largest
/// reduction `1/n` (n = 1, 2, 4, 8) whose centre crop to the destination's aspect ratio still
/// has at least the destination's pixels on both axes.
pub fn decode_scale(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> u32 {
    let (sw, sh, dw, dh) = (
        u64::from(src_w),
        u64::from(src_h),
        u64::from(dst_w),
        u64::from(dst_h),
    );
    // The crop of the full frame, as the resample takes it.
    let (crop_w, crop_h) = if sw * dh > sh * dw {
        (sh * dw / dh, sh)
    } else {
        (sw, sw * dh / dw)
    };
    [8, 4, 2]
        .into_iter()
        .find(|n| crop_w / n >= dw && crop_h / n >= dh)
        .map_or(1, |n| n as u32)
}

/// The MJPEG decoder of one camera stream (`src_w x src_h`) for a `dst_w x dst_h` image: its
/// TurboJPEG handle and the decoded frame's buffer, both made once.
pub struct MjpegDecoder {
    turbo: turbojpeg::Decompressor,
    src: (u32, u32),
    dst: (u32, u32),
    /// The scaled decode's size and pixels.
    scaled: (u32, u32),
    rgb: Vec<u8>,
}

impl MjpegDecoder {
    /// A decoder at [`decode_scale`]; `full_size` decodes at full size instead (the baseline
    /// of `hvs bench capture`).
    pub fn new(src: (u32, u32), dst: (u32, u32), full_size: bool) -> Result<Self, MjpegError> {
        let n = if full_size {
            1
        } else {
            decode_scale(src.0, src.1, dst.0, dst.1)
        };
        let scaled = (src.0.div_ceil(n), src.1.div_ceil(n));
        let turbo =
            turbojpeg::Decompressor::new().map_err(|source| MjpegError::Start { source })?;
        Ok(Self {
            turbo,
            src,
            dst,
            scaled,
            rgb: vec![0; scaled.0 as usize * scaled.1 as usize * 3],
        })
    }

    /// The size frames are decoded at.
    pub fn decoded_size(&self) -> (u32, u32) {
        self.scaled
    }

    /// The stream's frame size and the image's it was made for.
    pub fn sizes(&self) -> ((u32, u32), (u32, u32)) {
        (self.src, self.dst)
    }

    /// Decodes one MJPEG frame into `dst` (`dst_w x dst_h` RGB8).
    pub fn decode_into(&mut self, jpeg: &[u8], dst: &mut [u8]) -> Result<(), MjpegError> {
        let bytes = jpeg.len();
        let err = |source| MjpegError::Decode { bytes, source };
        let header = self.turbo.read_header(jpeg).map_err(err)?;
        let (want_w, want_h) = self.src;
        if (header.width, header.height) != (want_w as usize, want_h as usize) {
            return Err(MjpegError::Size {
                got_w: header.width,
                got_h: header.height,
                want_w,
                want_h,
            });
        }
        let (w, h) = (self.scaled.0 as usize, self.scaled.1 as usize);
        let image = turbojpeg::Image {
            pixels: &mut self.rgb[..],
            width: w,
            pitch: 3 * w,
            height: h,
            format: turbojpeg::PixelFormat::RGB,
        };
        // TurboJPEG picks the largest scale that fits the size asked for: exactly 1/n here.
        self.turbo.decompress(jpeg, image).map_err(err)?;
        let (dw, dh) = self.dst;
        rgb24_to_rgb_into(&self.rgb, self.scaled.0, self.scaled.1, dst, dw, dh)?;
        Ok(())
    }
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
        let mut dec = MjpegDecoder::new((2048, 1536), (224, 224), false).unwrap();
        assert_eq!(dec.decoded_size(), (512, 384));
        dec.decode_into(&jpeg, &mut scaled).unwrap();
        let mut dec = MjpegDecoder::new((2048, 1536), (224, 224), true).unwrap();
        assert_eq!(dec.decoded_size(), (2048, 1536));
        dec.decode_into(&jpeg, &mut full).unwrap();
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
        let mut dec = MjpegDecoder::new((640, 480), (224, 224), false).unwrap();
        let e = dec.decode_into(&jpeg, &mut dst).unwrap_err();
        assert!(matches!(e, MjpegError::Size { got_w: 320, .. }), "{e}");
    }

    #[test]
    fn a_hundred_corrupted_frames_are_all_refused() {
        use rand::{Rng, SeedableRng};
        let (jpeg, _) = frame_jpeg(640, 480, 85);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(32);
        let mut dst = vec![0u8; 224 * 224 * 3];
        let mut dec = MjpegDecoder::new((640, 480), (224, 224), false).unwrap();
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
            let refused = dec.decode_into(&bad, &mut dst).is_err();
            let e = outcomes.entry(kind).or_default();
            e.0 += u32::from(refused);
            e.1 += 1;
        }
        // Every one refused: libjpeg-turbo reports entropy-coded data that does not add up
        // (a flipped bit desynchronises the Huffman codes) as corrupt, and the call fails.
        assert_eq!(outcomes.len(), 3);
        for (kind, (refused, of)) in &outcomes {
            assert_eq!(refused, of, "{kind}: {refused} of {of} refused");
        }
    }
}
