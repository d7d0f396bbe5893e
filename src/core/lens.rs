//! A real camera: intrinsics and lens distortion, projection and its inverse.
//!
//! Points in the camera frame (z along the optical axis, x right, y down) go to normalised
//! coordinates `(x / z, y / z)`, through the lens's distortion, then to pixels
//! `u = fx xd + cx`, `v = fy yd + cy`. Distortion models as OpenCV and ROS `camera_info` define
//! them:
//! - `plumb_bob` (Brown-Conrady): `r^2 = x^2 + y^2`, `xd = x (1 + k1 r^2 + k2 r^4 + k3 r^6) +
//!   2 p1 x y + p2 (r^2 + 2 x^2)`, `yd = y (...) + p1 (r^2 + 2 y^2) + 2 p2 x y`
//!   (OpenCV `calib3d` "Detailed Description");
//! - `equidistant` (Kannala-Brandt, OpenCV's `fisheye` module): `theta = atan(r)`,
//!   `theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`,
//!   `(xd, yd) = (theta_d / r) (x, y)`.
//!
//! Pixel convention: hvs's continuous pixels, the origin at the top-left corner of the image
//! (pixel (col, row) covers `[col, col + 1) x [row, row + 1)`, `core::camera`). OpenCV and ROS put
//! the centre of the top-left pixel at (0, 0): their `cx, cy` are hvs's less 0.5
//! ([`Intrinsics::from_opencv`]). Pure and deterministic.

use nalgebra::{Matrix2, Point2, Point3, Vector2};

use crate::core::camera::PinholeCamera;

/// Where the inverse of the distortion stops: the distorted point it gives is within this of the
/// one asked for (in normalised coordinates; 1e-14 is about 1e-11 px at fx = 1000 px).
pub const UNDISTORT_TOLERANCE: f64 = 1e-14;
/// Iterations of Newton's method before the inverse gives up (it converges in under 10 inside
/// the image of every lens measured; more means a point outside where the model is invertible).
pub const UNDISTORT_MAX_ITERATIONS: u32 = 50;

/// hvs's pixel coordinates less OpenCV's and ROS's (their top-left pixel's centre is at (0, 0),
/// hvs's at (0.5, 0.5)).
pub const OPENCV_TO_HVS_PX: f64 = 0.5;

/// Focal lengths and principal point in pixels, in hvs's pixel convention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
}

impl Intrinsics {
    /// From OpenCV's / ROS's `fx, fy, cx, cy` (the top-left pixel's centre at (0, 0)).
    pub fn from_opencv(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            fx_px: fx,
            fy_px: fy,
            cx_px: cx + OPENCV_TO_HVS_PX,
            cy_px: cy + OPENCV_TO_HVS_PX,
        }
    }

    /// As OpenCV and ROS write them: `[fx, fy, cx, cy]`.
    pub fn to_opencv(&self) -> [f64; 4] {
        let (cx, cy) = (self.cx_px - OPENCV_TO_HVS_PX, self.cy_px - OPENCV_TO_HVS_PX);
        [self.fx_px, self.fy_px, cx, cy]
    }
}

/// The lens's distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    None,
    /// `[k1, k2, p1, p2, k3]`, as OpenCV's `distCoeffs` and ROS's `plumb_bob` order them.
    PlumbBob([f64; 5]),
    /// `[k1, k2, k3, k4]`, as OpenCV's `fisheye` module and ROS's `equidistant`.
    Equidistant([f64; 4]),
}

impl Distortion {
    /// The distorted normalised point of the undistorted `p`.
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        match *self {
            Distortion::None => p,
            Distortion::PlumbBob([k1, k2, p1, p2, k3]) => {
                let (x, y) = (p.x, p.y);
                let r2 = x * x + y * y;
                let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                Vector2::new(
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
            Distortion::Equidistant(k) => {
                let r = p.norm();
                if r < 1e-300 {
                    return p;
                }
                p * (theta_d(&k, r.atan()) / r)
            }
        }
    }

    /// The undistorted normalised point whose distortion is `d` (Newton's method on the
    /// distortion, started at `d`); None where it does not converge to
    /// [`UNDISTORT_TOLERANCE`] in [`UNDISTORT_MAX_ITERATIONS`].
    pub fn undistort(&self, d: Vector2<f64>) -> Option<Vector2<f64>> {
        self.undistort_from(d, d)
    }

    /// [`Distortion::undistort`] with Newton's method started at `start` (e.g. the inverse of
    /// a nearby point, which saves most iterations); the same tolerance and fold check.
    pub fn undistort_from(&self, d: Vector2<f64>, start: Vector2<f64>) -> Option<Vector2<f64>> {
        match *self {
            Distortion::None => Some(d),
            Distortion::PlumbBob(_) => self.newton(d, start),
            Distortion::Equidistant(k) => {
                // Radially symmetric: solve theta_d(theta) = |d| for theta, then r = tan(theta).
                let rd = d.norm();
                if rd < 1e-300 {
                    return Some(d);
                }
                let mut theta = start.norm().atan();
                for _ in 0..UNDISTORT_MAX_ITERATIONS {
                    let residual = theta_d(&k, theta) - rd;
                    if residual.abs() <= UNDISTORT_TOLERANCE {
                        let within = theta.is_finite() && theta.abs() < std::f64::consts::FRAC_PI_2;
                        return within.then(|| d * (theta.tan() / rd));
                    }
                    theta -= residual / theta_d_slope(&k, theta);
                }
                None
            }
        }
    }

    /// Newton's method on plumb_bob's 2-D distortion with its Jacobian.
    fn newton(&self, d: Vector2<f64>, start: Vector2<f64>) -> Option<Vector2<f64>> {
        let Distortion::PlumbBob(k) = *self else {
            return Some(d);
        };
        let mut p = start;
        for _ in 0..UNDISTORT_MAX_ITERATIONS {
            let residual = self.distort(p) - d;
            let jacobian = plumb_bob_jacobian(&k, p);
            if residual.amax() <= UNDISTORT_TOLERANCE {
                // Only where the lens maps one way: beyond the fold of a strong barrel the
                // distortion reaches the same point again from the far side of the axis.
                let one_way = jacobian.determinant() > 0.0 && p.dot(&d) >= 0.0;
                return (one_way && p.iter().all(|v| v.is_finite())).then_some(p);
            }
            p -= jacobian.try_inverse()? * residual;
        }
        None
    }
}

/// d(xd, yd) / d(x, y) of plumb_bob at `p`: with `R = 1 + k1 r^2 + k2 r^4 + k3 r^6` and
/// `R' = dR / d(r^2) = k1 + 2 k2 r^2 + 3 k3 r^4`,
/// `dxd/dx = R + 2 x^2 R' + 2 p1 y + 6 p2 x`, `dxd/dy = 2 x y R' + 2 p1 x + 2 p2 y`,
/// `dyd/dx = 2 x y R' + 2 p1 x + 2 p2 y`, `dyd/dy = R + 2 y^2 R' + 6 p1 y + 2 p2 x`.
fn plumb_bob_jacobian(k: &[f64; 5], p: Vector2<f64>) -> Matrix2<f64> {
    let [k1, k2, p1, p2, k3] = *k;
    let (x, y) = (p.x, p.y);
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    let slope = k1 + r2 * (2.0 * k2 + r2 * 3.0 * k3);
    let cross = 2.0 * x * y * slope + 2.0 * p1 * x + 2.0 * p2 * y;
    Matrix2::new(
        radial + 2.0 * x * x * slope + 2.0 * p1 * y + 6.0 * p2 * x,
        cross,
        cross,
        radial + 2.0 * y * y * slope + 6.0 * p1 * y + 2.0 * p2 * x,
    )
}

/// `theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`.
fn theta_d(k: &[f64; 4], theta: f64) -> f64 {
    let t2 = theta * theta;
    theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
}

/// d theta_d / d theta.
fn theta_d_slope(k: &[f64; 4], theta: f64) -> f64 {
    let t2 = theta * theta;
    1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])))
}

/// A camera with a lens: its image size, intrinsics and distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LensCamera {
    pub width_px: u32,
    pub height_px: u32,
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
}

impl LensCamera {
    /// The ideal pinhole as a lens camera (no distortion, `fx = fy = f`).
    pub fn from_pinhole(p: &PinholeCamera) -> Self {
        Self {
            width_px: p.width_px,
            height_px: p.height_px,
            intrinsics: Intrinsics {
                fx_px: p.f_px,
                fy_px: p.f_px,
                cx_px: p.cx_px,
                cy_px: p.cy_px,
            },
            distortion: Distortion::None,
        }
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width_px as usize * self.height_px as usize
    }

    /// True when the pixel `p` lies inside the image with `margin_px` to spare.
    pub fn contains(&self, p: &Point2<f64>, margin_px: f64) -> bool {
        self.ideal().contains(p, margin_px)
    }

    /// True when the camera is its own ideal pinhole: no distortion and square pixels, so
    /// [`LensCamera::to_ideal`] is the identity.
    pub fn is_ideal_pinhole(&self) -> bool {
        self.distortion == Distortion::None && self.intrinsics.fx_px == self.intrinsics.fy_px
    }

    /// The ideal pinhole of this camera: no distortion, square pixels of focal length `fx`, the
    /// same principal point and image size. Its pixels are where [`LensCamera::to_ideal`] puts
    /// the camera's; IBVS's interaction matrix (paper eq. (1)) and the renderer's culling use it.
    pub fn ideal(&self) -> PinholeCamera {
        let k = &self.intrinsics;
        PinholeCamera {
            width_px: self.width_px,
            height_px: self.height_px,
            f_px: k.fx_px,
            cx_px: k.cx_px,
            cy_px: k.cy_px,
        }
    }

    /// Where the ray through pixel `p` meets the [`LensCamera::ideal`] pinhole's image (`p`
    /// itself, untouched, for an ideal pinhole); None where the distortion cannot be inverted.
    pub fn to_ideal(&self, p: &Point2<f64>) -> Option<Point2<f64>> {
        if self.is_ideal_pinhole() {
            return Some(*p);
        }
        let n = self.unproject(p)?;
        let k = &self.intrinsics;
        Some(Point2::new(
            k.cx_px + k.fx_px * n.x,
            k.cy_px + k.fx_px * n.y,
        ))
    }

    /// The camera's pixel of the [`LensCamera::ideal`] pinhole's pixel `p` (the inverse of
    /// [`LensCamera::to_ideal`]); None behind the camera.
    pub fn from_ideal(&self, p: &Point2<f64>) -> Option<Point2<f64>> {
        if self.is_ideal_pinhole() {
            return Some(*p);
        }
        let k = &self.intrinsics;
        let n = Point3::new((p.x - k.cx_px) / k.fx_px, (p.y - k.cy_px) / k.fx_px, 1.0);
        self.project(&n)
    }

    /// The working image of `out_w_px x out_h_px` the capture makes of this (sensor) camera:
    /// [`centre_crop`] then resample, as the V4L2 source converts its frames.
    pub fn working_image(&self, out_w_px: u32, out_h_px: u32) -> LensCamera {
        let (x0, y0, w, h) = centre_crop(self.width_px, self.height_px, out_w_px, out_h_px);
        self.cropped(
            [f64::from(x0), f64::from(y0)],
            [f64::from(w), f64::from(h)],
            [out_w_px, out_h_px],
        )
    }

    /// The pixel of a point in the camera frame; None behind the camera.
    pub fn project(&self, p_cam: &Point3<f64>) -> Option<Point2<f64>> {
        (p_cam.z > 1e-9).then(|| {
            let d = self
                .distortion
                .distort(Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z));
            let k = &self.intrinsics;
            Point2::new(k.fx_px * d.x + k.cx_px, k.fy_px * d.y + k.cy_px)
        })
    }

    /// The undistorted normalised coordinates `(x / z, y / z)` of the ray through pixel `p`;
    /// None where the distortion cannot be inverted.
    pub fn unproject(&self, p: &Point2<f64>) -> Option<Vector2<f64>> {
        self.distortion.undistort(self.distorted_normalised(p))
    }

    /// [`LensCamera::unproject`] with the inverse's iteration started at `near`, the
    /// undistorted normalised coordinates of a nearby pixel.
    pub fn unproject_near(&self, p: &Point2<f64>, near: Vector2<f64>) -> Option<Vector2<f64>> {
        self.distortion
            .undistort_from(self.distorted_normalised(p), near)
    }

    /// The distorted normalised coordinates of pixel `p` (the intrinsics undone).
    fn distorted_normalised(&self, p: &Point2<f64>) -> Vector2<f64> {
        let k = &self.intrinsics;
        Vector2::new((p.x - k.cx_px) / k.fx_px, (p.y - k.cy_px) / k.fy_px)
    }

    /// The camera of the working image: the sensor's region from `(x0_px, y0_px)` of
    /// `crop_w_px x crop_h_px` resampled to `out_w_px x out_h_px`. The distortion acts on
    /// normalised coordinates and is the same; the intrinsics scale and shift (exact in the
    /// continuous pixel convention: sensor pixel x goes to (x - x0) * out_w / crop_w).
    pub fn cropped(&self, origin_px: [f64; 2], crop_px: [f64; 2], out_px: [u32; 2]) -> LensCamera {
        let sx = f64::from(out_px[0]) / crop_px[0];
        let sy = f64::from(out_px[1]) / crop_px[1];
        let k = &self.intrinsics;
        LensCamera {
            width_px: out_px[0],
            height_px: out_px[1],
            intrinsics: Intrinsics {
                fx_px: k.fx_px * sx,
                fy_px: k.fy_px * sy,
                cx_px: (k.cx_px - origin_px[0]) * sx,
                cy_px: (k.cy_px - origin_px[1]) * sy,
            },
            distortion: self.distortion,
        }
    }
}

/// A camera as a dataset and a model card record it: the working image's size, intrinsics
/// (hvs's pixel convention) and distortion, so a network is known to be for the lens it was
/// trained through.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraRecord {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// `none`, `plumb_bob` (k1, k2, p1, p2, k3) or `equidistant` (k1..k4).
    pub distortion: String,
    pub coefficients: Vec<f64>,
}

/// Relative difference below which two recorded numbers are the same camera's (a record that
/// went through JSON and back, or was computed another way, differs by rounding only).
const RECORD_TOLERANCE: f64 = 1e-9;

impl CameraRecord {
    pub fn of(camera: &LensCamera) -> Self {
        let k = &camera.intrinsics;
        let (distortion, coefficients) = match camera.distortion {
            Distortion::None => ("none", Vec::new()),
            Distortion::PlumbBob(c) => ("plumb_bob", c.to_vec()),
            Distortion::Equidistant(c) => ("equidistant", c.to_vec()),
        };
        Self {
            width_px: camera.width_px,
            height_px: camera.height_px,
            fx_px: k.fx_px,
            fy_px: k.fy_px,
            cx_px: k.cx_px,
            cy_px: k.cy_px,
            distortion: distortion.to_string(),
            coefficients,
        }
    }

    /// What differs between this record and `other` (each field with both values), or None when
    /// they are the same camera.
    pub fn difference(&self, other: &CameraRecord) -> Option<String> {
        let same = |a: f64, b: f64| (a - b).abs() <= RECORD_TOLERANCE * a.abs().max(b.abs());
        let mut parts = Vec::new();
        if (self.width_px, self.height_px) != (other.width_px, other.height_px) {
            parts.push(format!(
                "image {} x {} vs {} x {} px",
                self.width_px, self.height_px, other.width_px, other.height_px
            ));
        }
        for (name, a, b) in [
            ("fx_px", self.fx_px, other.fx_px),
            ("fy_px", self.fy_px, other.fy_px),
            ("cx_px", self.cx_px, other.cx_px),
            ("cy_px", self.cy_px, other.cy_px),
        ] {
            if !same(a, b) {
                parts.push(format!("{name} {a} vs {b}"));
            }
        }
        let coefficients_same = self.coefficients.len() == other.coefficients.len()
            && self
                .coefficients
                .iter()
                .zip(&other.coefficients)
                .all(|(a, b)| same(*a, *b));
        if self.distortion != other.distortion || !coefficients_same {
            parts.push(format!(
                "distortion {} {:?} vs {} {:?}",
                self.distortion, self.coefficients, other.distortion, other.coefficients
            ));
        }
        (!parts.is_empty()).then(|| parts.join(", "))
    }
}

/// The centred crop of `src_w x src_h` with the aspect ratio of `dst_w x dst_h`:
/// `(x_off, y_off, crop_w, crop_h)`, the cropped side rounded to the nearest pixel. The one
/// place the capture's crop is decided: the V4L2 conversion crops so, and
/// [`LensCamera::working_image`] gives the working image's intrinsics from it.
pub fn centre_crop(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> (u32, u32, u32, u32) {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A lens of about 110 degrees across the paper's OV3660 sensor (2048 x 1536): the edge at
    /// 1024 px / 1000.5 px = 1.02 distorted, 1.45 = tan(55 deg) undistorted, barrel distortion.
    fn wide(distortion: Distortion) -> LensCamera {
        LensCamera {
            width_px: 2048,
            height_px: 1536,
            intrinsics: Intrinsics::from_opencv(1000.5, 1001.0, 1023.25, 767.75),
            distortion,
        }
    }

    const BARREL: Distortion = Distortion::PlumbBob([-0.3, 0.1, 0.001, -0.0005, -0.01]);
    const FISHEYE: Distortion = Distortion::Equidistant([0.02, -0.01, 0.004, -0.001]);

    #[test]
    fn unproject_inverts_project_over_the_whole_image() {
        for lens in [Distortion::None, BARREL, FISHEYE] {
            let cam = wide(lens);
            for row in 0..=16 {
                for col in 0..=16 {
                    let px = Point2::new(f64::from(col) * 128.0, f64::from(row) * 96.0);
                    let n = cam
                        .unproject(&px)
                        .unwrap_or_else(|| panic!("{lens:?} at {px}"));
                    let back = cam.project(&Point3::new(n.x, n.y, 1.0)).unwrap();
                    assert!((back - px).amax() < 1e-9, "{lens:?}: {px} -> {back}");
                }
            }
        }
    }

    #[test]
    fn the_plumb_bob_jacobian_is_the_distortions_derivative() {
        let Distortion::PlumbBob(k) = BARREL else {
            unreachable!()
        };
        let h = 1e-6;
        for p in [
            Vector2::new(0.3, -0.7),
            Vector2::new(-1.1, 0.4),
            Vector2::new(0.0, 0.9),
        ] {
            let j = plumb_bob_jacobian(&k, p);
            for (axis, e) in [Vector2::x(), Vector2::y()].into_iter().enumerate() {
                let numeric = (BARREL.distort(p + e * h) - BARREL.distort(p - e * h)) / (2.0 * h);
                assert!(
                    (j.column(axis) - numeric).amax() < 1e-8,
                    "{p}: {j} vs {numeric}"
                );
            }
        }
    }

    #[test]
    fn the_working_image_is_the_captures_centre_crop() {
        let sensor = wide(BARREL);
        assert_eq!(centre_crop(2048, 1536, 224, 224), (256, 0, 1536, 1536));
        assert_eq!(
            sensor.working_image(224, 224),
            sensor.cropped([256.0, 0.0], [1536.0, 1536.0], [224, 224])
        );
    }

    #[test]
    fn the_ideal_pinhole_sees_the_ray_through_each_pixel() {
        let pinhole = PinholeCamera::from_hfov(224, 224, 110.0);
        let same = LensCamera::from_pinhole(&pinhole);
        assert!(same.is_ideal_pinhole() && same.ideal() == pinhole);
        let p = Point2::new(12.3, 200.1);
        assert_eq!(
            same.to_ideal(&p),
            Some(p),
            "an ideal pinhole's pixels are its own"
        );
        let lens = wide(BARREL).working_image(224, 224);
        assert!(!lens.is_ideal_pinhole());
        let ideal = lens.ideal();
        for pt in [Point3::new(0.4, -0.3, 1.0), Point3::new(-1.2, 1.0, 1.0)] {
            let seen = lens.project(&pt).unwrap();
            let expect = ideal.project(&pt).unwrap();
            let got = lens.to_ideal(&seen).unwrap();
            assert!((got - expect).amax() < 1e-9, "{pt}: {got} vs {expect}");
            let back = lens.from_ideal(&got).unwrap();
            assert!((back - seen).amax() < 1e-9, "{pt}: {back} vs {seen}");
        }
    }

    #[test]
    fn a_camera_record_names_what_differs() {
        let pinhole = LensCamera::from_pinhole(&PinholeCamera::from_hfov(224, 224, 110.0));
        let record = CameraRecord::of(&pinhole);
        assert_eq!(record.difference(&record.clone()), None);
        let rounded = CameraRecord {
            fx_px: record.fx_px * (1.0 + 1e-12),
            ..record.clone()
        };
        assert_eq!(
            record.difference(&rounded),
            None,
            "rounding is the same camera"
        );
        let lens = CameraRecord::of(&wide(BARREL).working_image(224, 224));
        let diff = record.difference(&lens).expect("another camera");
        for part in ["fx_px", "fy_px", "distortion none", "plumb_bob"] {
            assert!(diff.contains(part), "{diff}");
        }
        assert!(!diff.contains("image"), "{diff}");
    }

    #[test]
    fn plumb_bob_and_equidistant_by_hand() {
        // x = 0.5, y = 0: r^2 = 0.25; radial 1 - 0.3 r^2 + 0.1 r^4 - 0.01 r^6; tangential
        // p2 (r^2 + 2 x^2) = -0.0005 * 0.75, p1 (r^2) = 0.001 * 0.25.
        let d = BARREL.distort(Vector2::new(0.5, 0.0));
        let radial = 1.0 - 0.3 * 0.25 + 0.1 * 0.0625 - 0.01 * 0.015625;
        assert!((d.x - (0.5 * radial - 0.0005 * 0.75)).abs() < 1e-15);
        assert!((d.y - 0.001 * 0.25).abs() < 1e-15);
        // Equidistant with k = 0 is theta: |d| = atan(r).
        let d = Distortion::Equidistant([0.0; 4]).distort(Vector2::new(1.0, 0.0));
        assert!((d.x - std::f64::consts::FRAC_PI_4).abs() < 1e-15 && d.y == 0.0);
    }

    #[test]
    fn the_working_image_scales_and_shifts_the_intrinsics() {
        let sensor = wide(BARREL);
        // The central 1536 x 1536 square resampled to 224 x 224.
        let work = sensor.cropped([256.0, 0.0], [1536.0, 1536.0], [224, 224]);
        let s = 224.0 / 1536.0;
        assert_eq!(work.intrinsics.fx_px, 1000.5 * s);
        assert!((work.intrinsics.cx_px - (1023.75 - 256.0) * s).abs() < 1e-12);
        assert!((work.intrinsics.cy_px - 768.25 * s).abs() < 1e-12);
        // A point lands where its sensor pixel goes.
        let p = Point3::new(0.3, -0.2, 1.0);
        let on_sensor = sensor.project(&p).unwrap();
        let on_work = work.project(&p).unwrap();
        assert!((on_work.x - (on_sensor.x - 256.0) * s).abs() < 1e-12);
        assert!((on_work.y - on_sensor.y * s).abs() < 1e-12);
    }

    #[test]
    fn opencv_intrinsics_are_half_a_pixel_from_hvs() {
        let k = Intrinsics::from_opencv(500.0, 501.0, 319.5, 239.5);
        assert_eq!((k.cx_px, k.cy_px), (320.0, 240.0));
        assert_eq!(k.to_opencv(), [500.0, 501.0, 319.5, 239.5]);
    }

    #[test]
    fn a_point_behind_the_camera_or_beyond_the_lens_has_no_image() {
        let cam = wide(BARREL);
        assert_eq!(cam.project(&Point3::new(0.0, 0.0, -1.0)), None);
        // Far outside the image a strong barrel folds back: no inverse there.
        let far = Distortion::PlumbBob([-0.6, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(far.undistort(Vector2::new(5.0, 5.0)), None);
    }
}
