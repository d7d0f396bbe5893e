//! The simulated robot of the lockstep loop: where the tendons really are, given the setpoint
//! the controller commands, white actuator noise and physical impacts (paper Sec. 3.3.3,
//! Scenario 3). Pure and seeded: the same seed gives the same poses.
//!
//! An impact displaces the robot from where the actuators put it, from its iteration on (the
//! robot is knocked into a new rest pose); the controller only sees the result in the camera
//! image and has to servo back. Actuator noise is drawn afresh every iteration and is not
//! accumulated: the actuators realise `setpoint + offset + n_k`, `n_k ~ N(0, sigma^2)` per tendon.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::core::kinematics::TendonMm;

/// A physical impact: from `iteration` on, the robot sits displaced by `displacement_mm` from
/// where the actuators put it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impact {
    pub iteration: u32,
    pub displacement_mm: [f64; 2],
}

/// The pose of the simulated robot in one iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantPose {
    /// Where the robot rests: setpoint plus impact displacements (no noise), within the limits.
    pub q_rest_mm: TendonMm,
    /// Where it is at the frame: `q_rest_mm` plus this iteration's actuator noise.
    pub q_mm: TendonMm,
}

/// Disturbances of the lockstep robot.
#[derive(Debug, Clone)]
pub struct LockstepPlant {
    noise_sigma_mm: f64,
    impacts: Vec<Impact>,
    tendon_limit_mm: f64,
    rng: ChaCha8Rng,
}

impl LockstepPlant {
    pub fn new(noise_sigma_mm: f64, impacts: &[Impact], tendon_limit_mm: f64, seed: u64) -> Self {
        Self {
            noise_sigma_mm,
            impacts: impacts.to_vec(),
            tendon_limit_mm,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Restarts the noise stream for a new run.
    pub fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Sum of the displacements of the impacts that happened up to `iteration` (1-based).
    pub fn offset_mm(&self, iteration: u32) -> TendonMm {
        self.impacts
            .iter()
            .filter(|i| i.iteration <= iteration)
            .map(|i| TendonMm::from(i.displacement_mm))
            .sum()
    }

    fn clamp(&self, q: TendonMm) -> TendonMm {
        q.map(|v| v.clamp(-self.tendon_limit_mm, self.tendon_limit_mm))
    }

    /// The pose for `setpoint_mm` at `iteration`; draws this iteration's noise.
    pub fn pose(&mut self, setpoint_mm: &TendonMm, iteration: u32) -> PlantPose {
        let q_rest_mm = self.clamp(setpoint_mm + self.offset_mm(iteration));
        let noise = if self.noise_sigma_mm > 0.0 {
            TendonMm::new(self.gaussian(), self.gaussian()) * self.noise_sigma_mm
        } else {
            TendonMm::zeros()
        };
        PlantPose {
            q_rest_mm,
            q_mm: self.clamp(q_rest_mm + noise),
        }
    }

    /// The rest pose for `setpoint_mm` at `iteration` without drawing noise.
    pub fn rest_pose(&self, setpoint_mm: &TendonMm, iteration: u32) -> TendonMm {
        self.clamp(setpoint_mm + self.offset_mm(iteration))
    }

    /// Standard normal sample (Box-Muller; one of the pair is used).
    fn gaussian(&mut self) -> f64 {
        // u1 in (0, 1]: ln never sees 0.
        let u1 = 1.0 - self.rng.gen::<f64>();
        let u2 = self.rng.gen::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Position-controlled servos as a first-order lag: each step moves the tendons towards the
/// setpoint by the exact discretisation of `tau dq/dt = setpoint - q` over one period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoLag {
    q_mm: TendonMm,
    /// Fraction of the remaining gap closed per period, `1 - exp(-period / tau)` (1: no lag).
    blend: f64,
}

impl ServoLag {
    pub fn new(start_mm: TendonMm, time_constant_ns: f64, period_ns: u64) -> Self {
        let blend = if time_constant_ns > 0.0 {
            1.0 - (-(period_ns as f64) / time_constant_ns).exp()
        } else {
            1.0
        };
        Self {
            q_mm: start_mm,
            blend,
        }
    }

    /// One period towards `setpoint_mm`; the new position.
    pub fn step(&mut self, setpoint_mm: &TendonMm) -> TendonMm {
        self.q_mm += (setpoint_mm - self.q_mm) * self.blend;
        self.q_mm
    }

    pub fn q_mm(&self) -> TendonMm {
        self.q_mm
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impacts_accumulate_from_their_iteration_and_poses_stay_in_limits() {
        let impacts = [
            Impact {
                iteration: 10,
                displacement_mm: [2.0, -1.0],
            },
            Impact {
                iteration: 20,
                displacement_mm: [1.0, 0.5],
            },
        ];
        let mut p = LockstepPlant::new(0.0, &impacts, 15.0, 1);
        let q = TendonMm::new(1.0, 1.0);
        assert_eq!(p.pose(&q, 9).q_mm, q);
        assert_eq!(p.pose(&q, 10).q_mm, TendonMm::new(3.0, 0.0));
        assert_eq!(p.pose(&q, 25).q_rest_mm, TendonMm::new(4.0, 0.5));
        let far = TendonMm::new(14.5, -14.9);
        assert_eq!(p.pose(&far, 30).q_mm, TendonMm::new(15.0, -15.0));
    }

    #[test]
    fn noise_has_the_configured_spread_and_is_reproducible() {
        let mut a = LockstepPlant::new(0.03, &[], 15.0, 42);
        let mut b = LockstepPlant::new(0.03, &[], 15.0, 42);
        let n = 20_000;
        let (mut sum, mut sum2) = (0.0, 0.0);
        for k in 0..n {
            let pa = a.pose(&TendonMm::zeros(), k);
            assert_eq!(pa, b.pose(&TendonMm::zeros(), k));
            assert_eq!(pa.q_rest_mm, TendonMm::zeros());
            for v in pa.q_mm.iter() {
                sum += v;
                sum2 += v * v;
            }
        }
        let m = 2.0 * n as f64;
        let mean = sum / m;
        let std = (sum2 / m - mean * mean).sqrt();
        assert!(mean.abs() < 0.001, "mean {mean}");
        assert!((std - 0.03).abs() < 0.001, "std {std}");
    }

    #[test]
    fn the_servo_lag_closes_63_percent_of_a_step_in_one_time_constant() {
        // tau = 20 ms at 1 kHz: after 20 periods 1 - e^-1 of the step.
        let mut lag = ServoLag::new(TendonMm::zeros(), 20e6, 1_000_000);
        let target = TendonMm::new(1.0, -2.0);
        for _ in 0..20 {
            lag.step(&target);
        }
        let expected = 1.0 - (-1.0f64).exp();
        assert!((lag.q_mm().x - expected).abs() < 1e-12, "{:?}", lag.q_mm());
        assert!((lag.q_mm().y + 2.0 * expected).abs() < 1e-12);
        // Without a lag the servos are at the setpoint after one period.
        let mut none = ServoLag::new(TendonMm::zeros(), 0.0, 1_000_000);
        assert_eq!(none.step(&target), target);
    }
}
