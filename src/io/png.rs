//! PNG files of camera frames.

use std::path::Path;

use crate::core::lens::LensCamera;

/// Writes an RGB8 frame of `camera`'s size as PNG.
pub fn save_png(path: &Path, camera: &LensCamera, rgb: &[u8]) -> Result<(), image::ImageError> {
    image::save_buffer(
        path,
        rgb,
        camera.width_px,
        camera.height_px,
        image::ExtendedColorType::Rgb8,
    )
}
