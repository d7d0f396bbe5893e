//! Constant-curvature kinematics of the two-DOF tendon-driven continuum robot (DESIGN.md "Robot
//! model"), the finite-difference robot Jacobian of the paper (Sec. 2.1) and the tendon-to-servo
//! tick mapping.
//!
//! Base frame: origin at the robot base, z along the straight backbone (towards the target plane).
//! Tendon displacements `q = (q1, q2)` in mm; `theta = |q| / d`, `phi = atan2(q2, q1)`.

use nalgebra::{Isometry3, Matrix6x2, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};

/// Tendon displacements (q1, q2) in millimetres.
pub type TendonMm = Vector2<f64>;

/// Below this bending angle the closed forms switch to their Taylor series (exact to f64).
const SERIES_THETA_RAD: f64 = 1e-4;

/// The robot: backbone length, tendon radius, tip-to-camera transform, FD step.
#[derive(Debug, Clone, PartialEq)]
pub struct Tdcr {
    pub length_mm: f64,
    pub tendon_radius_mm: f64,
    pub tendon_limit_mm: f64,
    pub jacobian_step_mm: f64,
    /// Camera pose in the tip frame.
    pub tip_to_camera: Isometry3<f64>,
}

impl Tdcr {
    /// Bending angle theta = |q| / d (rad).
    pub fn bending_angle(&self, q_mm: &TendonMm) -> f64 {
        q_mm.norm() / self.tendon_radius_mm
    }

    /// Tip pose in the base frame (mm). Constant curvature:
    /// `p = (L/theta) [cos(phi)(1-cos theta), sin(phi)(1-cos theta), sin theta]`,
    /// `R = Rz(phi) Ry(theta) Rz(-phi)`.
    ///
    /// Written with `theta cos(phi) = q1/d`, `theta sin(phi) = q2/d` and the smooth functions
    /// `(1 - cos theta)/theta^2` and `sin theta / theta`, so q = 0 is exact and NaN-free.
    pub fn tip_pose(&self, q_mm: &TendonMm) -> Isometry3<f64> {
        let d = self.tendon_radius_mm;
        let l = self.length_mm;
        let theta = self.bending_angle(q_mm);
        // (1 - cos t) / t^2 = sinc(t/2)^2 / 2 (no cancellation), sinc by series near 0.
        let sinc = |t: f64| {
            if t < SERIES_THETA_RAD {
                1.0 - t * t / 6.0
            } else {
                t.sin() / t
            }
        };
        let one_minus_cos_over_t2 = 0.5 * sinc(theta / 2.0).powi(2);
        let sin_over_t = sinc(theta);
        let position = Vector3::new(
            l * (q_mm.x / d) * one_minus_cos_over_t2,
            l * (q_mm.y / d) * one_minus_cos_over_t2,
            l * sin_over_t,
        );
        // Rz(phi) Ry(theta) Rz(-phi) is the rotation by theta about (-sin phi, cos phi, 0).
        let rotation = Rotation3::new(Vector3::new(-q_mm.y / d, q_mm.x / d, 0.0));
        Isometry3::from_parts(
            Translation3::from(position),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    /// Camera pose in the base frame (eye-in-hand: tip pose then the tip-to-camera transform).
    pub fn camera_pose(&self, q_mm: &TendonMm) -> Isometry3<f64> {
        self.tip_pose(q_mm) * self.tip_to_camera
    }

    /// J_robot: camera twist `[v; omega]` in the base frame per mm of tendon displacement, by
    /// central finite differences with step `jacobian_step_mm` (paper Sec. 2.1: 0.1 mm).
    pub fn camera_jacobian(&self, q_mm: &TendonMm) -> Matrix6x2<f64> {
        self.camera_jacobian_with_step(q_mm, self.jacobian_step_mm)
    }

    /// [`Self::camera_jacobian`] with an explicit step (tests compare steps). Central differences
    /// on the five-point stencil `(-2h, -h, h, 2h)`: truncation error O(h^4), about 1e-9 relative at
    /// h = 0.1 mm, where the two-point stencil's O(h^2) error is about 1e-5.
    pub fn camera_jacobian_with_step(&self, q_mm: &TendonMm, step_mm: f64) -> Matrix6x2<f64> {
        let mut jac = Matrix6x2::zeros();
        for j in 0..2 {
            let mut dq = TendonMm::zeros();
            dq[j] = step_mm;
            let base = self.camera_pose(q_mm);
            // Displacement of the pose at q + k*dq relative to q: (translation, rotation vector).
            let delta = |k: f64| {
                let pose = self.camera_pose(&(q_mm + dq * k));
                let v = pose.translation.vector - base.translation.vector;
                let w = (pose.rotation * base.rotation.inverse()).scaled_axis();
                (v, w)
            };
            let (v_m2, w_m2) = delta(-2.0);
            let (v_m1, w_m1) = delta(-1.0);
            let (v_p1, w_p1) = delta(1.0);
            let (v_p2, w_p2) = delta(2.0);
            let d = 12.0 * step_mm;
            let v = (v_m2 - v_m1 * 8.0 + v_p1 * 8.0 - v_p2) / d;
            let w = (w_m2 - w_m1 * 8.0 + w_p1 * 8.0 - w_p2) / d;
            jac.fixed_view_mut::<3, 1>(0, j).copy_from(&v);
            jac.fixed_view_mut::<3, 1>(3, j).copy_from(&w);
        }
        jac
    }

    /// Clamps each tendon displacement to the configured limit.
    pub fn clamp_to_limits(&self, q_mm: &TendonMm) -> TendonMm {
        q_mm.map(|v| v.clamp(-self.tendon_limit_mm, self.tendon_limit_mm))
    }

    /// True when q is finite and inside the tendon limits.
    pub fn within_limits(&self, q_mm: &TendonMm) -> bool {
        q_mm.iter()
            .all(|v| v.is_finite() && v.abs() <= self.tendon_limit_mm)
    }
}

/// Scales a tendon step down (keeping its direction) so that |dq|_inf <= max_step_mm.
pub fn limit_step(dq_mm: TendonMm, max_step_mm: f64) -> TendonMm {
    let largest = dq_mm.amax();
    if largest > max_step_mm {
        dq_mm * (max_step_mm / largest)
    } else {
        dq_mm
    }
}

/// A tendon command the servo mapping refuses.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ServoMapError {
    #[error("tendon {tendon} displacement {value_mm} mm is non-finite or beyond the limit of {limit_mm} mm")]
    OutOfLimits {
        tendon: usize,
        value_mm: f64,
        limit_mm: f64,
    },
}

/// Tendon displacement <-> XL430 position ticks. Four tendons at 90 degrees: servos 0..3 pull
/// tendons at phi = 0, 90, 180, 270 degrees, so opposite servos get opposite displacements
/// `(q1, q2, -q1, -q2)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoMap {
    pub spool_radius_mm: f64,
    pub ticks_per_rev: u32,
    pub zero_tick: u32,
    pub tendon_limit_mm: f64,
}

impl ServoMap {
    fn ticks_per_mm(&self) -> f64 {
        f64::from(self.ticks_per_rev) / (2.0 * std::f64::consts::PI * self.spool_radius_mm)
    }

    /// Goal positions for the four servos; refuses anything non-finite or out of limits.
    pub fn to_ticks(&self, q_mm: &TendonMm) -> Result<[u32; 4], ServoMapError> {
        for (tendon, &value_mm) in q_mm.iter().enumerate() {
            if !value_mm.is_finite() || value_mm.abs() > self.tendon_limit_mm {
                return Err(ServoMapError::OutOfLimits {
                    tendon,
                    value_mm,
                    limit_mm: self.tendon_limit_mm,
                });
            }
        }
        let displacement = [q_mm.x, q_mm.y, -q_mm.x, -q_mm.y];
        // The config check guarantees the limit maps inside [0, ticks_per_rev].
        Ok(displacement
            .map(|mm| (f64::from(self.zero_tick) + mm * self.ticks_per_mm()).round() as u32))
    }

    /// Tendon displacements from four servo positions (mean of each opposite pair).
    pub fn from_ticks(&self, ticks: &[u32; 4]) -> TendonMm {
        let mm = ticks.map(|t| (f64::from(t) - f64::from(self.zero_tick)) / self.ticks_per_mm());
        TendonMm::new(0.5 * (mm[0] - mm[2]), 0.5 * (mm[1] - mm[3]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot() -> Tdcr {
        Tdcr {
            length_mm: 500.0,
            tendon_radius_mm: 10.0,
            tendon_limit_mm: 15.0,
            jacobian_step_mm: 0.1,
            tip_to_camera: Isometry3::identity(),
        }
    }

    fn grid() -> impl Iterator<Item = TendonMm> {
        (-15..=15).flat_map(|i| (-15..=15).map(move |j| TendonMm::new(i as f64, j as f64)))
    }

    #[test]
    fn straight_robot_is_exact() {
        let pose = robot().tip_pose(&TendonMm::zeros());
        assert_eq!(pose.translation.vector, Vector3::new(0.0, 0.0, 500.0));
        assert_eq!(pose.rotation.angle(), 0.0);
    }

    #[test]
    fn rotation_is_orthonormal_and_finite_everywhere() {
        let r = robot();
        for q in grid().chain([TendonMm::new(1e-9, -1e-9), TendonMm::new(0.0, 1e-6)]) {
            let pose = r.tip_pose(&q);
            let m = pose.rotation.to_rotation_matrix().into_inner();
            assert!(
                (m.transpose() * m - nalgebra::Matrix3::identity())
                    .abs()
                    .max()
                    < 1e-12
            );
            assert!((m.determinant() - 1.0).abs() < 1e-12);
            assert!(pose.translation.vector.iter().all(|v| v.is_finite()));
            assert!(r.camera_jacobian(&q).iter().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn closed_form_matches_the_paper_formula_away_from_zero() {
        let r = robot();
        for q in grid().filter(|q| q.norm() > 0.5) {
            let theta = q.norm() / 10.0;
            let phi = q.y.atan2(q.x);
            let p = 500.0 / theta
                * Vector3::new(
                    phi.cos() * (1.0 - theta.cos()),
                    phi.sin() * (1.0 - theta.cos()),
                    theta.sin(),
                );
            let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), phi)
                * Rotation3::from_axis_angle(&Vector3::y_axis(), theta)
                * Rotation3::from_axis_angle(&Vector3::z_axis(), -phi);
            let pose = r.tip_pose(&q);
            assert!((pose.translation.vector - p).norm() < 1e-9);
            let diff = pose.rotation.to_rotation_matrix().into_inner() - rot.into_inner();
            assert!(diff.abs().max() < 1e-12);
        }
    }

    #[test]
    fn continuous_across_theta_zero() {
        let r = robot();
        let at_zero = r.tip_pose(&TendonMm::zeros());
        for eps in [1e-3, 1e-4, 1.0001e-3 * 0.1, 9.9e-4, 1e-6, 1e-9] {
            for dir in [(1.0, 0.0), (0.0, 1.0), (-0.6, 0.8)] {
                let q = TendonMm::new(dir.0 * eps, dir.1 * eps);
                let pose = r.tip_pose(&q);
                // The pose moves by O(eps): 500 mm * theta / 2 in x and theta in angle.
                let dp = (pose.translation.vector - at_zero.translation.vector).norm();
                assert!(dp <= 500.0 * eps / 10.0 + 1e-12, "eps {eps}: dp {dp}");
                assert!((pose.rotation.angle() - eps / 10.0).abs() < 1e-12);
            }
        }
        // Across the series switch (theta = 1e-4 rad, |q| = 1e-3 mm) the pose moves by exactly the
        // slope L / (2 d) times the step in q, with no jump.
        let below = r.tip_pose(&TendonMm::new(0.999_999e-3, 0.0));
        let above = r.tip_pose(&TendonMm::new(1.000_001e-3, 0.0));
        let jump = (above.translation.vector - below.translation.vector).norm();
        assert!((jump - 500.0 / 20.0 * 2e-9).abs() < 1e-13, "jump {jump}");
    }

    #[test]
    fn fd_jacobian_agrees_with_finer_step() {
        let r = robot();
        for q in grid().step_by(7).chain([TendonMm::zeros()]) {
            let coarse = r.camera_jacobian(&q);
            let fine = r.camera_jacobian_with_step(&q, 0.01);
            let rel = (coarse - fine).norm() / fine.norm();
            assert!(rel < 1e-6, "q {q:?}: relative difference {rel}");
            // And both agree with a plain two-point central difference at a tiny step.
            let base = r.camera_pose(&q).translation.vector;
            let h = 1e-5;
            let tiny = (r
                .camera_pose(&(q + TendonMm::new(h, 0.0)))
                .translation
                .vector
                - base)
                / h;
            assert!((tiny - coarse.fixed_view::<3, 1>(0, 0)).norm() / tiny.norm() < 1e-4);
        }
    }

    #[test]
    fn mirrored_configurations_give_mirrored_poses() {
        let r = robot();
        for q in grid() {
            let p = r.tip_pose(&q).translation.vector;
            let mx = r.tip_pose(&TendonMm::new(-q.x, q.y)).translation.vector;
            let my = r.tip_pose(&TendonMm::new(q.x, -q.y)).translation.vector;
            let swap = r.tip_pose(&TendonMm::new(q.y, q.x)).translation.vector;
            assert!((mx - Vector3::new(-p.x, p.y, p.z)).norm() < 1e-9);
            assert!((my - Vector3::new(p.x, -p.y, p.z)).norm() < 1e-9);
            assert!((swap - Vector3::new(p.y, p.x, p.z)).norm() < 1e-9);
            // The tip tangent is mirrored the same way.
            let t = r.tip_pose(&q).rotation * Vector3::z();
            let tx = r.tip_pose(&TendonMm::new(-q.x, q.y)).rotation * Vector3::z();
            assert!((tx - Vector3::new(-t.x, t.y, t.z)).norm() < 1e-12);
        }
    }

    #[test]
    fn servo_ticks_round_trip_and_refuse_out_of_limits() {
        let map = ServoMap {
            spool_radius_mm: 10.0,
            ticks_per_rev: 4096,
            zero_tick: 2048,
            tendon_limit_mm: 15.0,
        };
        assert_eq!(map.to_ticks(&TendonMm::zeros()).unwrap(), [2048; 4]);
        let q = TendonMm::new(5.0, -3.0);
        let ticks = map.to_ticks(&q).unwrap();
        assert!(ticks[0] > 2048 && ticks[2] < 2048 && ticks[1] < 2048 && ticks[3] > 2048);
        let back = map.from_ticks(&ticks);
        let tick_mm = 2.0 * std::f64::consts::PI * 10.0 / 4096.0;
        assert!((back - q).abs().max() <= tick_mm / 2.0);
        assert!(map.to_ticks(&TendonMm::new(15.01, 0.0)).is_err());
        assert!(map.to_ticks(&TendonMm::new(0.0, f64::NAN)).is_err());
        assert!(map.to_ticks(&TendonMm::new(f64::INFINITY, 0.0)).is_err());
    }
}
