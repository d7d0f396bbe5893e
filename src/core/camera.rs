//! Pinhole camera (no lens distortion).
//!
//! Camera frame: z along the optical axis, x to the right, y down. Image coordinates are
//! continuous pixels with the origin at the top-left corner of the image, so pixel (col, row)
//! covers `[col, col + 1) x [row, row + 1)` and its centre is `(col + 0.5, row + 0.5)`.

use nalgebra::{Point2, Point3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub width_px: u32,
    pub height_px: u32,
    /// Focal length in pixels (square pixels).
    pub f_px: f64,
    /// Principal point (image centre).
    pub cx_px: f64,
    pub cy_px: f64,
}

impl PinholeCamera {
    /// Camera whose horizontal field of view is `hfov_deg` across `width_px`.
    pub fn from_hfov(width_px: u32, height_px: u32, hfov_deg: f64) -> Self {
        let half_width = f64::from(width_px) / 2.0;
        Self {
            width_px,
            height_px,
            f_px: half_width / (hfov_deg.to_radians() / 2.0).tan(),
            cx_px: half_width,
            cy_px: f64::from(height_px) / 2.0,
        }
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width_px as usize * self.height_px as usize
    }

    /// Projects a point given in the camera frame; `None` behind the camera.
    pub fn project(&self, p_cam: &Point3<f64>) -> Option<Point2<f64>> {
        (p_cam.z > 1e-9).then(|| {
            Point2::new(
                self.cx_px + self.f_px * p_cam.x / p_cam.z,
                self.cy_px + self.f_px * p_cam.y / p_cam.z,
            )
        })
    }

    /// Ray direction (camera frame, z = 1) through the image point (x, y).
    pub fn ray_direction(&self, x_px: f64, y_px: f64) -> Vector3<f64> {
        Vector3::new(
            (x_px - self.cx_px) / self.f_px,
            (y_px - self.cy_px) / self.f_px,
            1.0,
        )
    }

    /// Point relative to the principal point (the u, v of the paper's eq. (1)).
    pub fn centered(&self, p: &Point2<f64>) -> Point2<f64> {
        Point2::new(p.x - self.cx_px, p.y - self.cy_px)
    }

    /// True when the point lies inside the image with `margin_px` to spare.
    pub fn contains(&self, p: &Point2<f64>, margin_px: f64) -> bool {
        p.x >= margin_px
            && p.y >= margin_px
            && p.x <= f64::from(self.width_px) - margin_px
            && p.y <= f64::from(self.height_px) - margin_px
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn focal_length_of_the_design_camera() {
        let cam = PinholeCamera::from_hfov(224, 224, 110.0);
        assert!((cam.f_px - 78.43).abs() < 0.01, "f = {}", cam.f_px);
    }

    #[test]
    fn projection_inverts_ray_direction() {
        let cam = PinholeCamera::from_hfov(224, 224, 110.0);
        let ray = cam.ray_direction(10.25, 200.5);
        let p = cam.project(&Point3::from(ray * 123.0)).unwrap();
        assert!((p.x - 10.25).abs() < 1e-12 && (p.y - 200.5).abs() < 1e-12);
        assert!(cam.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }
}
