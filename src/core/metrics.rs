//! The paper's Table 2 metrics (Sec. 3.3.2), computed from a run's telemetry (DESIGN.md
//! "Metrics and reports").

/// What the metrics need of each iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterationSample {
    pub sad: f64,
    pub dq_mm: [f64; 2],
    /// |q - q*|_inf after the step of this iteration.
    pub q_error_after_mm: f64,
}

/// Table 2 for one run, plus the final tendon error.
#[derive(Debug, Clone, PartialEq)]
pub struct RunMetrics {
    pub iterations: usize,
    /// First iteration (1-based) after which SAD stays below the threshold; None if never.
    pub convergence_iteration: Option<usize>,
    pub final_sad: f64,
    /// Standard deviation (population) of dq per tendon.
    pub dq_std: [f64; 2],
    /// Total path length of dq per tendon: sum |dq_{k+1} - dq_k|.
    pub tpl: [f64; 2],
    pub final_q_error_mm: f64,
    /// First iteration (1-based) after which |q - q*|_inf stays below the tolerance.
    pub tolerance_iteration: Option<usize>,
    pub task_completed: bool,
}

/// First 1-based index from which `pred` holds to the end.
fn holds_from(values: impl DoubleEndedIterator<Item = bool> + ExactSizeIterator) -> Option<usize> {
    let n = values.len();
    let tail = values.rev().take_while(|&ok| ok).count();
    (tail > 0).then(|| n - tail + 1)
}

pub fn compute(samples: &[IterationSample], sad_converged: f64, tolerance_mm: f64) -> RunMetrics {
    let n = samples.len();
    let mut dq_std = [0.0; 2];
    let mut tpl = [0.0; 2];
    for k in 0..2 {
        if n > 0 {
            let mean = samples.iter().map(|s| s.dq_mm[k]).sum::<f64>() / n as f64;
            let var = samples
                .iter()
                .map(|s| (s.dq_mm[k] - mean).powi(2))
                .sum::<f64>()
                / n as f64;
            dq_std[k] = var.sqrt();
        }
        tpl[k] = samples
            .windows(2)
            .map(|w| (w[1].dq_mm[k] - w[0].dq_mm[k]).abs())
            .sum();
    }
    let final_q_error_mm = samples.last().map_or(f64::INFINITY, |s| s.q_error_after_mm);
    RunMetrics {
        iterations: n,
        convergence_iteration: holds_from(samples.iter().map(|s| s.sad < sad_converged)),
        final_sad: samples.last().map_or(f64::NAN, |s| s.sad),
        dq_std,
        tpl,
        final_q_error_mm,
        tolerance_iteration: holds_from(samples.iter().map(|s| s.q_error_after_mm < tolerance_mm)),
        task_completed: final_q_error_mm < tolerance_mm,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(sad: f64, dq: [f64; 2], err: f64) -> IterationSample {
        IterationSample {
            sad,
            dq_mm: dq,
            q_error_after_mm: err,
        }
    }

    #[test]
    fn convergence_is_the_first_iteration_that_stays_below() {
        let s = [
            sample(0.2, [1.0, 0.0], 5.0),
            sample(0.05, [0.5, 0.0], 1.0),
            sample(0.07, [0.2, 0.0], 0.5),
            sample(0.05, [0.1, 0.0], 0.04),
            sample(0.04, [0.0, 0.0], 0.01),
        ];
        let m = compute(&s, 0.06, 0.05);
        assert_eq!(m.convergence_iteration, Some(4));
        assert_eq!(m.tolerance_iteration, Some(4));
        assert!(m.task_completed);
        assert!((m.tpl[0] - 1.0).abs() < 1e-12);
        assert_eq!(m.tpl[1], 0.0);
        assert_eq!(m.final_sad, 0.04);
        let never = compute(&s[..3], 0.06, 0.05);
        assert_eq!(never.convergence_iteration, None);
        assert!(!never.task_completed);
    }
}
