//! How a real camera's picture differs from the renderer's, as settings of a rendered frame:
//! vignetting and blur (the lens), exposure and white balance (the sensor's response), applied
//! in that order to the rendered RGB8 frame; the sensor's noise follows
//! ([`super::add_sensor_noise`]). Each at its neutral value leaves the frame untouched (no pass
//! is made), so runs without an appearance are the renderer's to the bit.

use serde::Deserialize;

/// The appearance of a camera's frames (`[disturbances.appearance]` in a scenario).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Appearance {
    /// Every channel times this (1: as rendered; 0.6 underexposed, 1.5 overexposed).
    #[serde(default = "one")]
    pub exposure: f64,
    /// Red, green and blue times these (1, 1, 1: neutral; a white balance off by 15 % per
    /// channel is e.g. 1.15, 1.0, 0.85).
    #[serde(default = "ones")]
    pub white_balance: [f64; 3],
    /// Gaussian blur of the lens (standard deviation, px; 0: none).
    #[serde(default)]
    pub blur_sigma_px: f64,
    /// Brightness in the image's corners relative to its centre (1: none; 0.7: 70 %), falling
    /// off with the square of the distance from the centre.
    #[serde(default = "one")]
    pub vignetting_corner: f64,
}

fn one() -> f64 {
    1.0
}

fn ones() -> [f64; 3] {
    [1.0; 3]
}

impl Default for Appearance {
    fn default() -> Self {
        Self::NEUTRAL
    }
}

impl Appearance {
    /// The renderer's own frames.
    pub const NEUTRAL: Self = Self {
        exposure: 1.0,
        white_balance: [1.0; 3],
        blur_sigma_px: 0.0,
        vignetting_corner: 1.0,
    };

    /// Applies the appearance to `rgb` (RGB8, `width_px` wide); `scratch` is the blur's buffer.
    pub fn apply(&self, rgb: &mut [u8], width_px: usize, scratch: &mut Vec<f32>) {
        if self.vignetting_corner != 1.0 {
            vignette(rgb, width_px, self.vignetting_corner);
        }
        if self.blur_sigma_px > 0.0 {
            blur(rgb, width_px, 3, self.blur_sigma_px, scratch);
        }
        let gains = self.white_balance.map(|g| g * self.exposure);
        if gains != [1.0; 3] {
            for px in rgb.chunks_exact_mut(3) {
                for (v, g) in px.iter_mut().zip(gains) {
                    *v = (f64::from(*v) * g).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

/// Brightness times `1 - (1 - corner) (r / r_corner)^2`, `r` the distance from the image centre.
fn vignette(rgb: &mut [u8], width_px: usize, corner: f64) {
    let height_px = rgb.len() / 3 / width_px;
    let (cx, cy) = (width_px as f64 / 2.0, height_px as f64 / 2.0);
    let r2_corner = cx * cx + cy * cy;
    for (k, px) in rgb.chunks_exact_mut(3).enumerate() {
        let (x, y) = (
            (k % width_px) as f64 + 0.5 - cx,
            (k / width_px) as f64 + 0.5 - cy,
        );
        let gain = 1.0 - (1.0 - corner) * (x * x + y * y) / r2_corner;
        for v in px {
            *v = (f64::from(*v) * gain).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Separable Gaussian blur of `pixels` (`channels` interleaved, `width_px` wide) with standard
/// deviation `sigma_px`, taps to 3 sigma, edges clamped; `scratch` holds the horizontal pass.
pub fn blur(
    pixels: &mut [u8],
    width_px: usize,
    channels: usize,
    sigma_px: f64,
    scratch: &mut Vec<f32>,
) {
    if sigma_px <= 0.0 || pixels.is_empty() {
        return;
    }
    let row = width_px * channels;
    let height_px = pixels.len() / row;
    let radius = (3.0 * sigma_px).ceil() as i64;
    let weights: Vec<f32> = (-radius..=radius)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma_px * sigma_px)).exp() as f32)
        .collect();
    let total: f32 = weights.iter().sum();
    let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    scratch.clear();
    scratch.resize(pixels.len(), 0.0);
    for y in 0..height_px {
        for x in 0..width_px {
            for c in 0..channels {
                let acc: f32 = (-radius..=radius)
                    .zip(&weights)
                    .map(|(k, wk)| {
                        let xs = clamp(x as i64 + k, width_px);
                        wk * f32::from(pixels[y * row + xs * channels + c])
                    })
                    .sum();
                scratch[y * row + x * channels + c] = acc / total;
            }
        }
    }
    for y in 0..height_px {
        for i in 0..row {
            let acc: f32 = (-radius..=radius)
                .zip(&weights)
                .map(|(k, wk)| wk * scratch[clamp(y as i64 + k, height_px) * row + i])
                .sum();
            pixels[y * row + i] = (acc / total).round().clamp(0.0, 255.0) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3).map(|k| (k * 37 % 200 + 20) as u8).collect()
    }

    #[test]
    fn the_neutral_appearance_leaves_the_frame_as_rendered() {
        let mut rgb = frame(16, 12);
        let before = rgb.clone();
        Appearance::NEUTRAL.apply(&mut rgb, 16, &mut Vec::new());
        assert_eq!(rgb, before);
    }

    #[test]
    fn exposure_and_white_balance_scale_each_channel() {
        let mut rgb = vec![100u8, 100, 100, 200, 200, 200];
        let a = Appearance {
            exposure: 1.2,
            white_balance: [1.1, 1.0, 0.9],
            ..Appearance::NEUTRAL
        };
        a.apply(&mut rgb, 2, &mut Vec::new());
        assert_eq!(
            rgb,
            [132, 120, 108, 255, 240, 216],
            "rounded, clamped at 255"
        );
    }

    #[test]
    fn vignetting_darkens_the_corners_to_its_factor_and_spares_the_centre() {
        let (w, h) = (40, 30);
        let mut rgb = vec![200u8; w * h * 3];
        let a = Appearance {
            vignetting_corner: 0.7,
            ..Appearance::NEUTRAL
        };
        a.apply(&mut rgb, w, &mut Vec::new());
        let at = |x: usize, y: usize| rgb[(y * w + x) * 3];
        assert!(at(20, 15) >= 199, "centre {}", at(20, 15));
        let corner = f64::from(at(0, 0)) / 200.0;
        assert!(
            (corner - 0.7).abs() < 0.02,
            "corner at {corner:.3} of the centre"
        );
    }

    #[test]
    fn the_rgb_blur_blurs_each_channel_as_the_grey_blur_does() {
        let (w, h) = (20, 10);
        let rgb = frame(w, h);
        let mut blurred = rgb.clone();
        blur(&mut blurred, w, 3, 1.5, &mut Vec::new());
        for c in 0..3 {
            let mut grey: Vec<u8> = rgb.iter().skip(c).step_by(3).copied().collect();
            blur(&mut grey, w, 1, 1.5, &mut Vec::new());
            let channel: Vec<u8> = blurred.iter().skip(c).step_by(3).copied().collect();
            assert_eq!(channel, grey, "channel {c}");
        }
        assert_ne!(blurred, rgb);
    }
}
