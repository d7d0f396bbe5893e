//! Noise-aware servoing: once the error a method sees is inside its own noise, stop chasing it.
//!
//! With white noise of sigma on what the camera sees (actuator noise, image noise), a constant
//! gain lambda leaves the rest pose wandering with a standard deviation of
//! `sigma * sqrt(lambda / (2 - lambda))` per tendon (the stationary variance of
//! `x' = (1 - lambda) x - lambda n`). Each method's step is therefore scaled, per tendon, by
//! `min_scale + (1 - min_scale) (1 - exp(-(|u| / (band_sigmas * sigma_hat))^2))`, where `u` is
//! the method's unit-gain step (its estimate of `q* - q`) and `sigma_hat` its noise, estimated
//! online: far outside the band the factor is 1 (convergence speed unchanged), inside it the gain
//! falls towards `min_scale * lambda`, which averages the noise instead of following it.
//!
//! The noise is estimated from the feature error alone: between two applied estimates `j`, `k`
//! of the same method, `u_k = q* - S_k - n_k` and `u_j = q* - S_j - n_j` with `S` the setpoint
//! each was decided at, so the innovation `r = u_k - u_j + (S_k - S_j) = n_j - n_k` has variance
//! `2 sigma^2`. `sigma_hat^2` is an exponentially weighted mean of `r^2 / 2`, learnt only across
//! setpoint moves `|S_k - S_j|inf <= learn_max_step_mm` (over a long step the estimator's model
//! error is not noise: the approach is never slowed by it); after a warm-up, one innovation counts
//! at most `(clip_sigmas * sigma_hat)^2` (a knock is not noise either). Pure and deterministic:
//! the arbiter owns one per method.

use crate::core::estimate::innovation_mm;
use crate::core::kinematics::TendonMm;

/// The settings (from controller.toml `[hybrid.noise_band]`, `config::controller`; a control
/// record keeps them in its `record.json`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseBandParams {
    /// Weight of one innovation in the noise variance estimate, in (0, 1].
    pub noise_weight: f64,
    /// The band's half-width in estimated standard deviations.
    pub band_sigmas: f64,
    /// The factor at zero error, in (0, 1].
    pub min_scale: f64,
    /// After the warm-up, an innovation beyond this many standard deviations counts as this many.
    pub clip_sigmas: f64,
    /// Innovations before the clip applies.
    pub warmup: u32,
    /// Innovations are learnt only across setpoint moves no larger than this (|dS|inf, mm).
    pub learn_max_step_mm: f64,
    /// Weight of one frame in the filtered error the factor is taken from, in (0, 1]; 0: the
    /// factor is taken from each frame's own unit step (the band's half-width then in units of
    /// sigma_hat, else of the filtered error's spread sigma_hat sqrt(w / (2 - w))).
    #[serde(default)]
    pub error_weight: f64,
}

/// The noise bands as a decision leaves them, per method (`[ibvs, dlbvs]`, `MethodId::slot`)
/// and tendon: sigma_hat (mm; NaN with the band off) and the factor the method's step is
/// scaled by now (1 with the band off or before its first estimate). Telemetry shows it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandView {
    pub sigma_mm: [[f64; 2]; 2],
    pub factor: [[f64; 2]; 2],
}

impl BandView {
    /// No band.
    pub const OFF: BandView = BandView {
        sigma_mm: [[f64::NAN; 2]; 2],
        factor: [[1.0; 2]; 2],
    };

    /// The view of the bands `[ibvs, dlbvs]`.
    pub fn of(bands: &[NoiseBand; 2]) -> Self {
        BandView {
            sigma_mm: bands.map(|b| b.sigma_mm()),
            factor: bands.map(|b| b.factor()),
        }
    }
}

/// One method's noise estimate and the last estimate it was applied at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseBand {
    cfg: NoiseBandParams,
    /// sigma_hat^2 per tendon (mm^2).
    var_mm2: [f64; 2],
    innovations: u32,
    /// The last applied estimate's unit-gain step and the setpoint it was decided at.
    last: Option<([f64; 2], TendonMm)>,
    /// The filtered error (mm per tendon, at the last setpoint), when `error_weight` > 0.
    error_mm: Option<[f64; 2]>,
}

impl NoiseBand {
    pub fn new(cfg: NoiseBandParams) -> Self {
        Self {
            cfg,
            var_mm2: [0.0; 2],
            innovations: 0,
            last: None,
            error_mm: None,
        }
    }

    /// Whether it has learnt nothing yet.
    pub fn untrained(&self) -> bool {
        self.innovations == 0
    }

    /// Starts an untrained band from another's noise estimate (the actuator noise both methods
    /// see is the same): its variance and, up to the warm-up, its count of innovations. Only
    /// with the filtered error on (`error_weight` > 0).
    pub fn seed_from(&mut self, other: &NoiseBand) {
        if self.cfg.error_weight > 0.0 && self.untrained() && !other.untrained() {
            self.var_mm2 = other.var_mm2;
            self.innovations = other.innovations.min(self.cfg.warmup);
        }
    }

    /// The filtered error at the last setpoint (None without `error_weight` or before a frame).
    pub fn error_mm(&self) -> Option<[f64; 2]> {
        self.error_mm
    }

    /// The estimated noise per tendon (mm).
    pub fn sigma_mm(&self) -> [f64; 2] {
        self.var_mm2.map(f64::sqrt)
    }

    /// The standard deviation per tendon of the error it reports ([`NoiseBand::error_mm`] when
    /// filtered, else one frame's): sigma_hat, times sqrt(w / (2 - w)) when filtered.
    pub fn error_sigma_mm(&self) -> [f64; 2] {
        let w = self.cfg.error_weight;
        let spread = if w > 0.0 { (w / (2.0 - w)).sqrt() } else { 1.0 };
        self.sigma_mm().map(|s| s * spread)
    }

    /// The factor per tendon its method's step is scaled by now: of the filtered error, else of
    /// the last applied estimate's unit step (1 before any).
    pub fn factor(&self) -> [f64; 2] {
        match (self.error_mm, self.last) {
            (Some(e), _) => self.scale(&e),
            (None, Some((u, _))) => self.scale(&u),
            (None, None) => [1.0; 2],
        }
    }

    /// The factor per tendon for the unit-gain step `unit_step_mm` (1 with no noise estimate yet).
    pub fn scale(&self, unit_step_mm: &[f64; 2]) -> [f64; 2] {
        let c = &self.cfg;
        let sigma = self.error_sigma_mm();
        std::array::from_fn(|i| {
            let band = c.band_sigmas * sigma[i];
            if band.is_nan() || band <= 0.0 || !unit_step_mm[i].is_finite() {
                return 1.0;
            }
            let x = unit_step_mm[i] / band;
            c.min_scale + (1.0 - c.min_scale) * (1.0 - (-x * x).exp())
        })
    }

    /// Learns from an estimate applied at setpoint `setpoint_mm` (before its step) and returns
    /// the factor per tendon for its step. A non-finite unit step teaches nothing and scales by 1.
    pub fn apply(&mut self, unit_step_mm: &[f64; 2], setpoint_mm: &TendonMm) -> [f64; 2] {
        if !unit_step_mm.iter().all(|v| v.is_finite()) {
            return [1.0; 2];
        }
        if let Some((u_last, s_last)) = self.last {
            if (setpoint_mm - s_last).amax() <= self.cfg.learn_max_step_mm {
                self.learn(innovation_mm(unit_step_mm, setpoint_mm, &u_last, &s_last));
            }
        }
        if self.cfg.error_weight > 0.0 {
            self.error_mm = Some(self.filtered(unit_step_mm, setpoint_mm));
        }
        self.last = Some((*unit_step_mm, *setpoint_mm));
        match self.error_mm {
            Some(e) => self.scale(&e),
            None => self.scale(unit_step_mm),
        }
    }

    /// The filtered error after the unit step `u` at setpoint `s`: the previous one moved with
    /// the setpoint (it predicts `u` less the noise), then `error_weight` of the way to `u`. It
    /// starts again at `u` after a long setpoint move or, once warm, a jump beyond
    /// `clip_sigmas` sigma_hat (a knock is not noise: it is followed at once).
    fn filtered(&self, u: &[f64; 2], s: &TendonMm) -> [f64; 2] {
        let c = &self.cfg;
        let (Some(e), Some((_, s_last))) = (self.error_mm, self.last) else {
            return *u;
        };
        let moved = s - s_last;
        if moved.amax() > c.learn_max_step_mm {
            return *u;
        }
        let predicted = [e[0] - moved[0], e[1] - moved[1]];
        let jump = self.innovations >= c.warmup
            && (0..2).any(|i| (u[i] - predicted[i]).abs() > c.clip_sigmas * self.var_mm2[i].sqrt());
        if jump {
            return *u;
        }
        std::array::from_fn(|i| predicted[i] + c.error_weight * (u[i] - predicted[i]))
    }

    fn learn(&mut self, innovation_mm: [f64; 2]) {
        let c = &self.cfg;
        let warm = self.innovations >= c.warmup;
        for (var, r) in self.var_mm2.iter_mut().zip(innovation_mm) {
            let cap = (c.clip_sigmas * c.clip_sigmas) * *var;
            let r2 = if warm { (r * r).min(cap) } else { r * r };
            *var += c.noise_weight * (r2 / 2.0 - *var);
        }
        self.innovations = self.innovations.saturating_add(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: NoiseBandParams = NoiseBandParams {
        noise_weight: 0.05,
        band_sigmas: 5.0,
        min_scale: 0.02,
        clip_sigmas: 4.0,
        warmup: 20,
        learn_max_step_mm: 0.2,
        error_weight: 0.0,
    };

    /// A deterministic stand-in for white noise of unit variance (a 64-bit LCG, Box-Muller).
    struct Gauss(u64);
    impl Gauss {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn next(&mut self) -> f64 {
            let (a, b) = (self.uniform(), self.uniform());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        }
    }

    /// Servoes x (the rest error q - q*) seen through noise of `sigma_mm` for `n` frames with gain
    /// `gain`, the band on or off; returns the last 200 rest errors and the band.
    fn servo(sigma_mm: f64, gain: f64, band_on: bool, n: usize) -> (Vec<f64>, NoiseBand) {
        let mut band = NoiseBand::new(CFG);
        let mut noise = Gauss(7);
        let mut setpoint = TendonMm::new(4.0, -3.0);
        let mut rest = Vec::new();
        for _ in 0..n {
            let u = [
                -setpoint[0] - sigma_mm * noise.next(),
                -setpoint[1] - sigma_mm * noise.next(),
            ];
            let s = if band_on {
                band.apply(&u, &setpoint)
            } else {
                [1.0; 2]
            };
            setpoint += TendonMm::new(gain * u[0] * s[0], gain * u[1] * s[1]);
            rest.push(setpoint[0]);
        }
        (rest[n - 200..].to_vec(), band)
    }

    /// DLBVS-like servoing (gain 0.15) under noise of 0.1 mm: 600 frames at the target, then a
    /// knock of `knock_mm`; the rest errors after the knock.
    fn after_knock(cfg: NoiseBandParams, knock_mm: f64, n: usize) -> Vec<f64> {
        let mut band = NoiseBand::new(cfg);
        let mut noise = Gauss(11);
        let mut setpoint = TendonMm::zeros();
        let mut rest = Vec::new();
        for k in 0..600 + n {
            // The knock moves the robot, not the setpoint: the error seen jumps by it.
            let offset = if k >= 600 { knock_mm } else { 0.0 };
            let x = setpoint[0] + offset;
            let u = [-x - 0.1 * noise.next(), -setpoint[1] - 0.1 * noise.next()];
            let s = band.apply(&u, &setpoint);
            setpoint += TendonMm::new(0.15 * u[0] * s[0], 0.15 * u[1] * s[1]);
            if k >= 600 {
                rest.push(setpoint[0] + offset);
            }
        }
        rest
    }

    #[test]
    fn with_a_filtered_error_a_residual_inside_the_noise_closes_and_the_noise_is_averaged() {
        let filtered = NoiseBandParams {
            error_weight: 0.1,
            ..CFG
        };
        // The mean |rest error| over frames 40-49 after the knock.
        let tail = |v: Vec<f64>| v[40..50].iter().map(|x| x.abs()).sum::<f64>() / 10.0;
        // After a 3 mm knock the last tenth of a millimetre lies inside one frame's band
        // (5 x 0.1 mm) and closes at the averaging rate; the filtered error stands out of its own
        // smaller spread and closes at the gain's.
        let single = tail(after_knock(CFG, 3.0, 50));
        let averaged = tail(after_knock(filtered, 3.0, 50));
        assert!(single > 0.07, "single-frame factor: {single} mm");
        assert!(averaged < 0.05, "filtered: {averaged} mm");
        // At rest the filtered band still averages the noise: far less wander than the gain's
        // sigma sqrt(lambda / (2 - lambda)).
        let rest = after_knock(filtered, 0.0, 400);
        let plain = 0.1 * (0.15f64 / 1.85).sqrt();
        assert!(
            std(&rest[200..]) < 0.3 * plain,
            "{} vs {plain}",
            std(&rest[200..])
        );
    }

    fn std(v: &[f64]) -> f64 {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    }

    #[test]
    fn the_noise_is_estimated_from_the_innovations() {
        let (_, band) = servo(0.1, 0.35, true, 600);
        for s in band.sigma_mm() {
            assert!((0.07..0.13).contains(&s), "sigma_hat {s} mm for 0.1 mm");
        }
    }

    #[test]
    fn inside_the_band_the_rest_pose_wanders_far_less_than_with_a_constant_gain() {
        let (plain, _) = servo(0.1, 0.35, false, 600);
        let (banded, _) = servo(0.1, 0.35, true, 600);
        // sigma sqrt(lambda / (2 - lambda)) = 0.046 mm with the constant gain.
        assert!((0.035..0.06).contains(&std(&plain)), "{}", std(&plain));
        assert!(
            std(&banded) < 0.5 * std(&plain),
            "{} vs {}",
            std(&banded),
            std(&plain)
        );
        assert!(banded.iter().all(|x| x.abs() < 0.05), "{banded:?}");
    }

    #[test]
    fn far_outside_the_band_the_step_is_unchanged() {
        let mut band = NoiseBand::new(CFG);
        band.var_mm2 = [0.01; 2]; // sigma 0.1 mm: band 0.5 mm
        let s = band.scale(&[2.5, -2.0]);
        assert!(s.iter().all(|&f| f > 0.999_999), "{s:?}");
        let inside = band.scale(&[0.0, 0.1]);
        assert_eq!(inside[0], CFG.min_scale);
        assert!(inside[1] > CFG.min_scale && inside[1] < 0.2, "{inside:?}");
    }

    #[test]
    fn without_a_noise_estimate_or_with_a_bad_error_nothing_is_scaled() {
        let mut band = NoiseBand::new(CFG);
        assert_eq!(band.apply(&[0.01, 0.0], &TendonMm::zeros()), [1.0; 2]);
        assert_eq!(band.apply(&[f64::NAN, 0.0], &TendonMm::zeros()), [1.0; 2]);
        // The NaN taught nothing: the next innovation is against the first estimate.
        band.apply(&[0.03, 0.0], &TendonMm::zeros());
        assert!((band.sigma_mm()[0] - (0.05f64 * 0.02 * 0.02 / 2.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn a_knock_after_the_warm_up_counts_as_at_most_clip_sigmas() {
        let mut band = NoiseBand::new(CFG);
        band.var_mm2 = [0.01; 2];
        band.innovations = CFG.warmup;
        band.apply(&[0.0, 0.0], &TendonMm::zeros());
        band.apply(&[5.0, 0.0], &TendonMm::zeros());
        let capped = 0.01 + 0.05 * (16.0 * 0.01 / 2.0 - 0.01);
        assert!(
            (band.var_mm2[0] - capped).abs() < 1e-15,
            "{:?}",
            band.var_mm2
        );
        // The setpoint's own move is not noise.
        let mut moved = NoiseBand::new(CFG);
        moved.apply(&[0.375, 0.375], &TendonMm::zeros());
        moved.apply(&[0.25, 0.25], &TendonMm::new(0.125, 0.125));
        assert_eq!(moved.sigma_mm(), [0.0; 2]);
        // Nor is what changed over a long move (the model error of the step): not learnt.
        moved.apply(&[0.5, 0.25], &TendonMm::new(1.125, 0.125));
        assert_eq!(moved.sigma_mm(), [0.0; 2]);
    }
}
