//! PNG files of camera frames.

use std::path::Path;

use crate::core::lens::LensCamera;

/// Writes an RGB8 frame of `camera`'s size as PNG.
pub fn save_png(path: &Path, camera: &LensCamera, rgb: &[u8]) -> Result<(), image::ImageError> {
    save_rgb_png(path, camera.width_px, camera.height_px, rgb)
}

/// Writes an RGB8 frame (three bytes per pixel, row-major) as PNG.
pub fn save_rgb_png(
    path: &Path,
    width_px: u32,
    height_px: u32,
    rgb: &[u8],
) -> Result<(), image::ImageError> {
    image::save_buffer(
        path,
        rgb,
        width_px,
        height_px,
        image::ExtendedColorType::Rgb8,
    )
}

/// Writes a grey frame (one byte per pixel, row-major) as PNG.
pub fn save_gray_png(
    path: &Path,
    width_px: u32,
    height_px: u32,
    gray: &[u8],
) -> Result<(), image::ImageError> {
    image::save_buffer(
        path,
        gray,
        width_px,
        height_px,
        image::ExtendedColorType::L8,
    )
}
