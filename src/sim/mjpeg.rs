//! A camera streaming MJPEG in the lockstep simulator (a scenario's `jpeg_quality`): every
//! frame, and the target image, encoded at that quality as the camera would send it and decoded
//! as hvs decodes a camera's MJPEG ([`MjpegDecoder`]), so the controller sees JPEG's artefacts.

use crate::io::v4l2::{MjpegDecoder, MjpegError};

/// Why a frame could not go through the simulated MJPEG camera.
#[derive(Debug, thiserror::Error)]
pub enum MjpegCameraError {
    #[error("the simulated MJPEG camera cannot encode a {width_px} x {height_px} frame")]
    Encode {
        width_px: u32,
        height_px: u32,
        #[source]
        source: jpeg_encoder::EncodingError,
    },
    #[error(transparent)]
    Decode(#[from] MjpegError),
}

/// The encoder's quality, the decoder and the encoded frame's buffer (reused).
pub struct MjpegCamera {
    quality: u8,
    size_px: (u32, u32),
    decoder: MjpegDecoder,
    encoded: Vec<u8>,
}

impl MjpegCamera {
    pub fn new(size_px: (u32, u32), quality: u8) -> Result<Self, MjpegCameraError> {
        Ok(Self {
            quality,
            size_px,
            decoder: MjpegDecoder::new(size_px, size_px, true)?,
            encoded: Vec::new(),
        })
    }

    /// `rgb` (RGB8 of the camera's size) through the encoder and back.
    pub fn round_trip(&mut self, rgb: &mut [u8]) -> Result<(), MjpegCameraError> {
        let (w, h) = self.size_px;
        let encode_err = |source| MjpegCameraError::Encode {
            width_px: w,
            height_px: h,
            source,
        };
        let side = |v: u32| u16::try_from(v).unwrap_or(u16::MAX);
        self.encoded.clear();
        jpeg_encoder::Encoder::new(&mut self.encoded, self.quality)
            .encode(rgb, side(w), side(h), jpeg_encoder::ColorType::Rgb)
            .map_err(encode_err)?;
        self.decoder.decode_into(&self.encoded, rgb)?;
        Ok(())
    }
}

impl std::fmt::Debug for MjpegCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MjpegCamera")
            .field("quality", &self.quality)
            .field("size_px", &self.size_px)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lower_quality_moves_the_frame_further_from_the_original() {
        let (w, h) = (64u32, 48u32);
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|k| ((k * 29 + k / 97) % 256) as u8)
            .collect();
        let error = |quality| {
            let mut cam = MjpegCamera::new((w, h), quality).unwrap();
            let mut frame = rgb.clone();
            cam.round_trip(&mut frame).unwrap();
            (frame.iter().zip(&rgb))
                .map(|(a, b)| f64::from(a.abs_diff(*b)))
                .sum::<f64>()
                / rgb.len() as f64
        };
        let (q95, q60) = (error(95), error(60));
        assert!(q95 > 0.0, "JPEG is lossy");
        assert!(q60 > q95, "quality 60: {q60:.2} levels, 95: {q95:.2}");
    }
}
