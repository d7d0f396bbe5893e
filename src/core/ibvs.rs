//! Image-based visual servoing on the four block corners (paper Sec. 2.1, eqs. (1)-(5)).
//!
//! Sign convention: the paper prints eq. (1) with the opposite overall sign of the classic
//! interaction matrix. We use the classic one (Chaumette & Hutchinson; ViSP's
//! `vpFeaturePoint::interaction`): `s_dot = L_x v_c` for the camera's own twist `v_c = [v; w]`
//! expressed in the camera frame, first row `[-f/z, 0, u/z, uv/f, -(f^2+u^2)/f, v]`. Under it the
//! paper's law eq. (5), `dq = -lambda L_e^+ (s - s*)`, converges.

use nalgebra::{Matrix2x6, Matrix6, Rotation3, SMatrix, SVector, Vector2};

use crate::core::camera::PinholeCamera;
use crate::core::features::Corners;
use crate::core::kinematics::{limit_step, Tdcr, TendonMm};
use crate::core::lens::LensCamera;

/// Stacked feature vector s = (u1, v1, ..., u4, v4), pixels relative to the principal point.
pub type FeatureVector = SVector<f64, 8>;
/// eq. (2): the stacked image Jacobian.
pub type ImageJacobian = SMatrix<f64, 8, 6>;
/// eq. (3): the interaction matrix of the tendon displacements.
pub type TaskJacobian = SMatrix<f64, 8, 2>;

/// eq. (1): interaction matrix of one image point (u, v relative to the principal point, focal
/// length f in pixels, depth z in mm), classic sign (see the module comment).
pub fn point_interaction(u: f64, v: f64, f: f64, z: f64) -> Matrix2x6<f64> {
    Matrix2x6::new(
        -f / z,
        0.0,
        u / z,
        u * v / f,
        -(f * f + u * u) / f,
        v,
        0.0,
        -f / z,
        v / z,
        (f * f + v * v) / f,
        -u * v / f,
        -u,
    )
}

/// eq. (2): `J_img = [L_x1; L_x2; L_x3; L_x4]` for points `s` with per-point depths.
pub fn image_jacobian(s: &FeatureVector, f: f64, depths_mm: &[f64; 4]) -> ImageJacobian {
    let mut j = ImageJacobian::zeros();
    for (i, &z) in depths_mm.iter().enumerate() {
        j.fixed_view_mut::<2, 6>(2 * i, 0)
            .copy_from(&point_interaction(s[2 * i], s[2 * i + 1], f, z));
    }
    j
}

/// eq. (4): `H = blockdiag(R, R)` with R the rotation from the base frame to the camera frame,
/// i.e. the transpose of the camera orientation `r_base_camera`.
pub fn twist_to_camera(r_base_camera: &Rotation3<f64>) -> Matrix6<f64> {
    let r = r_base_camera.inverse().into_inner();
    let mut h = Matrix6::zeros();
    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    h.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    h
}

/// eq. (3): `L_e = J_img H J_robot`.
pub fn task_jacobian(
    j_img: &ImageJacobian,
    h: &Matrix6<f64>,
    j_robot: &SMatrix<f64, 6, 2>,
) -> TaskJacobian {
    j_img * h * j_robot
}

/// eq. (5): `dq = -lambda L_e^+ (s - s*)`, the pseudo-inverse by SVD dropping singular values
/// below `cutoff * sigma_max`. `None` if L_e is degenerate or the result is not finite.
pub fn control_law(
    l_e: &TaskJacobian,
    error: &FeatureVector,
    gain: f64,
    cutoff: f64,
) -> Option<Vector2<f64>> {
    let svd = l_e.svd(true, true);
    let sigma_max = svd.singular_values.max();
    if sigma_max.is_nan() || sigma_max <= 0.0 {
        return None;
    }
    let pinv = svd.pseudo_inverse(cutoff * sigma_max).ok()?;
    let dq = -gain * (pinv * error);
    dq.iter().all(|v| v.is_finite()).then_some(dq)
}

/// ViSP's adaptive gain (vpAdaptiveGain): `lambda(x) = (l0 - linf) exp(-l0' x / (l0 - linf)) +
/// linf`, from `l0` at x = 0 down to `linf` for large x, with slope `-l0'` at 0.
pub fn adaptive_gain(x: f64, at_zero: f64, at_infinity: f64, slope_at_zero: f64) -> f64 {
    let span = at_zero - at_infinity;
    if span <= 0.0 {
        return at_zero;
    }
    span * (-slope_at_zero * x / span).exp() + at_infinity
}

/// Feature vector of detected corners, relative to the principal point.
pub fn feature_vector(corners: &Corners, camera: &PinholeCamera) -> FeatureVector {
    let mut s = FeatureVector::zeros();
    for (i, p) in corners.0.iter().enumerate() {
        let c = camera.centered(p);
        s[2 * i] = c.x;
        s[2 * i + 1] = c.y;
    }
    s
}

/// The corners as the camera's ideal pinhole sees them (undistorted, square pixels of focal
/// length fx), as ViSP converts pixels to metres through its distortion model before forming
/// features; the corners themselves for an ideal pinhole. None when one lies outside the lens
/// model.
pub fn undistorted(corners: &Corners, camera: &LensCamera) -> Option<Corners> {
    let mut out = *corners;
    for p in out.0.iter_mut() {
        *p = camera.to_ideal(p)?;
    }
    Some(out)
}

/// Why IBVS produced no step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum IbvsError {
    #[error("interaction matrix is degenerate")]
    Degenerate,
    #[error("a corner lies outside the lens model")]
    OutsideLens,
}

/// One IBVS output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IbvsStep {
    /// Tendon step, already limited to `max_step_mm`.
    pub dq_mm: Vector2<f64>,
    /// The step at unit gain before the limit, `-L_e^+ (s - s*)` (mm): [`gained_step`] of it is
    /// `dq_mm`.
    pub unit_step_mm: Vector2<f64>,
    /// RMS feature error |s - s*| / 2 per point (px).
    pub error_rms_px: f64,
}

/// Which feature set the interaction matrix is evaluated at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InteractionAt {
    /// Current features (the paper's choice).
    Current,
    /// Desired features.
    Desired,
    /// Mean of the two interaction matrices.
    Mean,
}

/// ViSP's adaptive gain, see [`adaptive_gain`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveGain {
    pub at_zero: f64,
    pub at_infinity: f64,
    /// -d lambda / dx at x = 0 (1/mm).
    pub slope_at_zero_per_mm: f64,
}

/// The parameters of the IBVS law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IbvsParams {
    /// lambda of eq. (5), unless `adaptive_gain` is set.
    pub gain: f64,
    pub adaptive_gain: Option<AdaptiveGain>,
    /// Constant feature depth z of eq. (1).
    pub depth_mm: f64,
    /// Singular values below `svd_cutoff * sigma_max` are dropped in the pseudo-inverse.
    pub svd_cutoff: f64,
    /// Largest tendon step per iteration (|dq|_inf); larger steps are scaled down.
    pub max_step_mm: f64,
    pub interaction: InteractionAt,
}

/// The IBVS estimator: the paper's law plus a step limit, on the corners undistorted by the
/// camera's lens model.
#[derive(Debug, Clone, PartialEq)]
pub struct Ibvs {
    pub params: IbvsParams,
    /// The camera whose pixels the corners are in; its ideal pinhole is eq. (1)'s camera.
    pub camera: LensCamera,
}

impl Ibvs {
    pub fn new(params: IbvsParams, camera: LensCamera) -> Self {
        Self { params, camera }
    }

    /// The tendon step that drives `current` towards `desired` from configuration `q_mm`.
    pub fn step(
        &self,
        robot: &Tdcr,
        q_mm: &TendonMm,
        current: &Corners,
        desired: &Corners,
    ) -> Result<IbvsStep, IbvsError> {
        let current = current.matched_to(desired);
        let current = undistorted(&current, &self.camera).ok_or(IbvsError::OutsideLens)?;
        let desired = undistorted(desired, &self.camera).ok_or(IbvsError::OutsideLens)?;
        let ideal = self.camera.ideal();
        let s = feature_vector(&current, &ideal);
        let s_star = feature_vector(&desired, &ideal);
        let f = ideal.f_px;
        let p = &self.params;
        let depths = [p.depth_mm; 4];
        let j_img = match p.interaction {
            InteractionAt::Current => image_jacobian(&s, f, &depths),
            InteractionAt::Desired => image_jacobian(&s_star, f, &depths),
            InteractionAt::Mean => {
                (image_jacobian(&s, f, &depths) + image_jacobian(&s_star, f, &depths)) * 0.5
            }
        };
        let pose = robot.camera_pose(q_mm);
        let h = twist_to_camera(&pose.rotation.to_rotation_matrix());
        let l_e = task_jacobian(&j_img, &h, &robot.camera_jacobian(q_mm));
        let error = s - s_star;
        // eq. (5) at unit gain: -L_e^+ (s - s*), the tendon error estimate (mm).
        let unit = control_law(&l_e, &error, 1.0, p.svd_cutoff).ok_or(IbvsError::Degenerate)?;
        Ok(IbvsStep {
            dq_mm: gained_step(&unit, p),
            unit_step_mm: unit,
            error_rms_px: (error.norm_squared() / 4.0).sqrt(),
        })
    }
}

/// eq. (5)'s gain (or ViSP's adaptive gain) applied to the unit-gain step, then the step limit.
pub fn gained_step(unit_step_mm: &Vector2<f64>, p: &IbvsParams) -> Vector2<f64> {
    let gain = match &p.adaptive_gain {
        Some(a) => adaptive_gain(
            unit_step_mm.amax(),
            a.at_zero,
            a.at_infinity,
            a.slope_at_zero_per_mm,
        ),
        None => p.gain,
    };
    limit_step(unit_step_mm * gain, p.max_step_mm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Vector3};
    use rand::{Rng, SeedableRng};

    /// Projection of a world point seen by a camera at `pose` (camera-to-world).
    fn project(cam: &PinholeCamera, pose: &Isometry3<f64>, p: &Point3<f64>) -> Vector2<f64> {
        let q = cam.project(&pose.inverse_transform_point(p)).unwrap();
        cam.centered(&q).coords
    }

    #[test]
    fn adaptive_gain_runs_from_its_value_at_zero_to_its_value_at_infinity() {
        let (l0, linf, slope) = (0.5, 0.1, 0.4);
        assert!((adaptive_gain(0.0, l0, linf, slope) - l0).abs() < 1e-12);
        assert!((adaptive_gain(1e3, l0, linf, slope) - linf).abs() < 1e-9);
        let h = 1e-6;
        let d0 = (adaptive_gain(h, l0, linf, slope) - adaptive_gain(0.0, l0, linf, slope)) / h;
        assert!((d0 + slope).abs() < 1e-5, "slope at 0: {d0}");
        // The step lambda(x) x grows with x for these parameters (validated in config).
        let mut last = 0.0;
        for k in 1..2000 {
            let x = k as f64 * 0.01;
            let step = adaptive_gain(x, l0, linf, slope) * x;
            assert!(step > last, "x {x}");
            last = step;
        }
    }

    #[test]
    fn eq1_matches_numerical_derivative_of_projection() {
        let cam = PinholeCamera::from_hfov(224, 224, 110.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..50 {
            let z = rng.gen_range(50.0..1000.0);
            let x = rng.gen_range(-0.8..0.8) * z;
            let y = rng.gen_range(-0.8..0.8) * z;
            let p = Point3::new(x, y, z);
            let s = project(&cam, &Isometry3::identity(), &p);
            let l = point_interaction(s.x, s.y, cam.f_px, z);
            let mut numeric = Matrix2x6::zeros();
            for k in 0..6 {
                // Camera moves by exp(eps * e_k) (its own frame); the point is fixed.
                let eps = 1e-4;
                let twist = |e: f64| {
                    let mut v = [0.0; 6];
                    v[k] = e;
                    Isometry3::new(
                        Vector3::new(v[0], v[1], v[2]),
                        Vector3::new(v[3], v[4], v[5]),
                    )
                };
                let d = (project(&cam, &twist(eps), &p) - project(&cam, &twist(-eps), &p))
                    / (2.0 * eps);
                numeric.set_column(k, &d);
            }
            let rel = (l - numeric).norm() / l.norm();
            assert!(
                rel < 1e-6,
                "point {p:?}: analytic {l} numeric {numeric} rel {rel}"
            );
        }
    }

    #[test]
    fn task_jacobian_matches_numerical_derivative_in_the_basin() {
        let robot = crate::testutil::robot();
        let cam = crate::testutil::camera().ideal();
        let scene = crate::testutil::scene();
        let world = scene.block_corners_mm();
        let corners_at = |q: &TendonMm| {
            let pose = robot.camera_pose(q);
            let mut s = FeatureVector::zeros();
            let mut depth = [0.0; 4];
            for (i, p) in world.iter().enumerate() {
                let pc = pose.inverse_transform_point(p);
                depth[i] = pc.z;
                let uv = project(&cam, &pose, p);
                s[2 * i] = uv.x;
                s[2 * i + 1] = uv.y;
            }
            (s, depth)
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..40 {
            let r = rng.gen_range(0.0..2.5);
            let a = rng.gen_range(0.0..std::f64::consts::TAU);
            let q = TendonMm::new(r * a.cos(), r * a.sin());
            let (s, depth) = corners_at(&q);
            let pose = robot.camera_pose(&q);
            let l_e = task_jacobian(
                &image_jacobian(&s, cam.f_px, &depth),
                &twist_to_camera(&pose.rotation.to_rotation_matrix()),
                &robot.camera_jacobian(&q),
            );
            let h = 1e-4;
            for j in 0..2 {
                let mut dq = TendonMm::zeros();
                dq[j] = h;
                let numeric = (corners_at(&(q + dq)).0 - corners_at(&(q - dq)).0) / (2.0 * h);
                let rel = (l_e.column(j) - numeric).norm() / numeric.norm();
                assert!(rel < 0.01, "q {q:?} column {j}: relative error {rel}");
            }
        }
    }

    #[test]
    fn control_law_inverts_a_known_jacobian() {
        let mut l_e = TaskJacobian::zeros();
        for i in 0..4 {
            l_e[(2 * i, 0)] = -20.0;
            l_e[(2 * i + 1, 1)] = -20.0;
        }
        let dq_true = Vector2::new(0.3, -0.2);
        let error = l_e * dq_true;
        let dq = control_law(&l_e, &error, 1.0, 1e-6).unwrap();
        assert!((dq + dq_true).norm() < 1e-12);
        assert!(control_law(&TaskJacobian::zeros(), &error, 1.0, 1e-6).is_none());
    }
}
