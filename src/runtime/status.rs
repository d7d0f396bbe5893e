//! `hvs run`'s status line, printed once a second from the decisions of the last second and the
//! estimates the supervisor saw (a pure function of them).

use super::hang_watch::Counts;
use crate::core::hybrid::{MethodId, Reason};
use crate::core::telemetry::DecisionRow;

/// What one status line is made of.
#[derive(Debug, Clone, Copy)]
pub struct StatusInputs<'a> {
    /// Seconds since the run started.
    pub elapsed_s: f64,
    /// The decisions of the last window.
    pub window: &'a [DecisionRow],
    pub window_s: f64,
    /// The newest decision of the run (None: none yet).
    pub newest: Option<&'a DecisionRow>,
    pub target_q_mm: [f64; 2],
    pub plant_q_mm: [f64; 2],
    pub completion_tolerance_mm: f64,
    /// Frames capture published and estimates per estimator in the window.
    pub counts: &'a Counts,
}

/// The controller's state as a word (waiting, servoing, fallback, holding, safe stop, converged).
pub fn state(newest: Option<&DecisionRow>, error_mm: f64, tolerance_mm: f64) -> &'static str {
    match newest.map(|r| r.reason) {
        None => "waiting",
        Some(Reason::Stop) => "safe stop",
        Some(Reason::Hold) => "holding",
        Some(Reason::Fallback) => "fallback",
        Some(Reason::Preferred) if error_mm < tolerance_mm => "converged",
        Some(Reason::Preferred) => "servoing",
    }
}

fn method_name(m: Option<MethodId>) -> &'static str {
    match m {
        Some(MethodId::Ibvs) => "ibvs",
        Some(MethodId::Dlbvs) => "dlbvs",
        None => "-",
    }
}

/// The p-quantile (nearest rank) of sorted values.
fn quantile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// |q - q*|inf of the plant's pose.
pub fn error_mm(plant_q_mm: [f64; 2], target_q_mm: [f64; 2]) -> f64 {
    (plant_q_mm[0] - target_q_mm[0])
        .abs()
        .max((plant_q_mm[1] - target_q_mm[1]).abs())
}

/// The noise bands of the newest decision: sigma_hat (mm) and the factor, per method and tendon.
fn band_text(newest: Option<&DecisionRow>) -> String {
    let Some(r) = newest.filter(|r| !r.noise_sigma_mm[0][0].is_nan()) else {
        return "band off".to_string();
    };
    let [si, sd] = r.noise_sigma_mm;
    let [fi, fd] = r.band_factor;
    format!(
        "sigma ibvs {:.3}/{:.3} dlbvs {:.3}/{:.3} mm  band ibvs {:.2}/{:.2} dlbvs {:.2}/{:.2}",
        si[0], si[1], sd[0], sd[1], fi[0], fi[1], fd[0], fd[1]
    )
}

/// One status line.
pub fn status_line(s: &StatusInputs<'_>) -> String {
    let error_mm = error_mm(s.plant_q_mm, s.target_q_mm);
    let mut wake_us: Vec<f64> = s.window.iter().map(|r| r.wake_latency_us).collect();
    wake_us.sort_by(f64::total_cmp);
    let mut applied_frames: Vec<u64> = s
        .window
        .iter()
        .map(|r| r.frame_seq)
        .filter(|&f| f > 0)
        .collect();
    applied_frames.dedup();
    let per_s = |n: usize| n as f64 / s.window_s.max(1e-9);
    let estimates: Vec<String> = s
        .counts
        .estimates
        .iter()
        .map(|(name, n)| format!("{name} {:.0}/s", per_s(*n as usize)))
        .collect();
    let newest = s.newest;
    format!(
        "t {:>4.0} s  {:<9}  method {:<5}  SAD {:.4}  |q-q*| {:.4} mm  {}  wake p50 {:.1} p99 {:.1} max {:.1} us  overruns {}  misses {}  frames {:.0}/s  decisions {:.0}/s  applied {:.0}/s  estimates {}",
        s.elapsed_s,
        state(newest, error_mm, s.completion_tolerance_mm),
        method_name(newest.and_then(|r| r.applied)),
        newest.map_or(f64::NAN, |r| r.sad),
        error_mm,
        band_text(newest),
        quantile(&wake_us, 0.5),
        quantile(&wake_us, 0.99),
        wake_us.last().copied().unwrap_or(0.0),
        newest.map_or(0, |r| r.overruns),
        newest.map_or(0, |r| r.total_misses),
        per_s(s.counts.frames as usize),
        per_s(s.window.len()),
        per_s(applied_frames.len()),
        if estimates.is_empty() { "-".to_string() } else { estimates.join(", ") },
    ) + &s.counts.camera.map_or(String::new(), |(dropped, bad)| {
        format!("  camera dropped {dropped} bad {bad}")
    })
}

/// When the next status line is due, and where the last one's window ended.
#[derive(Debug, Clone)]
pub struct StatusClock {
    t0_ns: u64,
    /// 0: no status lines.
    every_ns: u64,
    next_ns: u64,
    /// The first row of the next window.
    first_row: usize,
    target_q_mm: [f64; 2],
    completion_tolerance_mm: f64,
}

impl StatusClock {
    pub fn new(t0_ns: u64, rt_cfg: &super::RuntimeSetup) -> Self {
        let every_ns = (rt_cfg.rt.supervisor.status_every_s * 1e9) as u64;
        Self {
            t0_ns,
            every_ns,
            next_ns: t0_ns + every_ns,
            first_row: 0,
            target_q_mm: rt_cfg.rt.target_q_mm,
            completion_tolerance_mm: rt_cfg.config.controller.metrics.completion_tolerance_mm,
        }
    }

    pub fn due(&self, now_ns: u64) -> bool {
        self.every_ns > 0 && now_ns >= self.next_ns
    }

    /// The line for the window that ends now (call when [`Self::due`]).
    pub fn line(
        &mut self,
        now_ns: u64,
        rec: &super::recorder::Recording,
        counts: &Counts,
    ) -> String {
        let window_s = (now_ns - (self.next_ns - self.every_ns)) as f64 * 1e-9;
        let first = self.first_row.min(rec.rows.len());
        let line = status_line(&StatusInputs {
            elapsed_s: (now_ns - self.t0_ns) as f64 * 1e-9,
            window: &rec.rows[first..],
            window_s,
            newest: rec.rows.last(),
            target_q_mm: self.target_q_mm,
            plant_q_mm: rec.plant_q_mm,
            completion_tolerance_mm: self.completion_tolerance_mm,
            counts,
        });
        self.first_row = rec.rows.len();
        self.next_ns = now_ns + self.every_ns;
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seq: u64, frame_seq: u64, reason: Reason, wake_ns: u64) -> DecisionRow {
        DecisionRow {
            seq,
            t_s: seq as f64 * 0.033,
            frame_seq,
            overruns: 3,
            q_mm: [0.0; 2],
            sad: 0.25,
            features_found: true,
            preferred: MethodId::Ibvs,
            applied: Some(MethodId::Ibvs),
            reason,
            total_misses: 2,
            wake_latency_us: wake_ns as f64 * 1e-3,
            cycle_time_us: 0.0,
            q_plant_mm: [0.0; 2],
            q_rest_mm: [0.0; 2],
            ..DecisionRow::default()
        }
    }

    fn inputs<'a>(
        rows: &'a [DecisionRow],
        plant_q_mm: [f64; 2],
        counts: &'a Counts,
    ) -> StatusInputs<'a> {
        StatusInputs {
            elapsed_s: 3.0,
            window: rows,
            window_s: 1.0,
            newest: rows.last(),
            target_q_mm: [0.0, 0.0],
            plant_q_mm,
            completion_tolerance_mm: 0.05,
            counts,
        }
    }

    #[test]
    fn the_state_follows_the_newest_decision_and_the_error() {
        assert_eq!(state(None, 1.0, 0.05), "waiting");
        let r = |reason| row(1, 1, reason, 0);
        assert_eq!(state(Some(&r(Reason::Preferred)), 1.0, 0.05), "servoing");
        assert_eq!(state(Some(&r(Reason::Preferred)), 0.01, 0.05), "converged");
        assert_eq!(state(Some(&r(Reason::Fallback)), 0.01, 0.05), "fallback");
        assert_eq!(state(Some(&r(Reason::Hold)), 1.0, 0.05), "holding");
        assert_eq!(state(Some(&r(Reason::Stop)), 1.0, 0.05), "safe stop");
    }

    #[test]
    fn a_line_has_the_window_rates_and_wake_up_quantiles() {
        // 30 decisions applying 15 frames (each decided twice) in 1 s; wake-ups 1..=30 us.
        let mut rows: Vec<DecisionRow> = (1..=30)
            .map(|i| row(i, i.div_ceil(2), Reason::Preferred, i * 1000))
            .collect();
        rows[29].noise_sigma_mm = [[0.1, 0.095], [0.0, 0.0]];
        rows[29].band_factor = [[0.31, 0.457], [1.0, 1.0]];
        let mut counts = Counts {
            frames: 31,
            estimates: vec![("ibvs", 30), ("dlbvs", 29)],
            camera: None,
        };
        let line = status_line(&inputs(&rows, [0.2, -0.1], &counts));
        for part in [
            "servoing",
            "method ibvs",
            "SAD 0.2500",
            "|q-q*| 0.2000 mm",
            "sigma ibvs 0.100/0.095 dlbvs 0.000/0.000 mm  band ibvs 0.31/0.46 dlbvs 1.00/1.00",
            "wake p50 15.0 p99 30.0 max 30.0 us",
            "overruns 3",
            "misses 2",
            "frames 31/s",
            "decisions 30/s",
            "applied 15/s",
            "estimates ibvs 30/s, dlbvs 29/s",
        ] {
            assert!(line.contains(part), "{part:?} not in {line:?}");
        }
        assert!(!line.contains("camera"), "no camera counts, no camera part");
        counts.camera = Some((4, 1));
        let line = status_line(&inputs(&rows, [0.2, -0.1], &counts));
        assert!(line.ends_with("camera dropped 4 bad 1"), "{line}");
        let empty = status_line(&inputs(&[], [1.0, 0.0], &Counts::default()));
        assert!(
            empty.contains("waiting")
                && empty.contains("estimates -")
                && empty.contains("band off"),
            "{empty}"
        );
    }
}
