//! `hvs monitor`'s terminal view, a pure function of what the monitor has seen: the status
//! line, the applied method, SAD and |q - q*| over the last minute as sparklines, and the
//! wake-up latency histogram of the decisions seen.

use crate::core::hybrid::MethodId;

/// Seconds of history the sparklines show (one sample per status line).
pub const HISTORY_LEN: usize = 60;

/// Upper bounds of the latency histogram's bins (us; the last bin is everything above).
pub const LATENCY_BINS_US: [u64; 6] = [10, 50, 100, 500, 1_000, 5_000];

const BLOCKS: [char; 8] = ['▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'];

/// One sample per status line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Second {
    pub method: Option<MethodId>,
    pub sad: f64,
    pub error_mm: f64,
}

/// What the view draws from.
#[derive(Debug, Clone, Default)]
pub struct ViewState {
    pub seconds: std::collections::VecDeque<Second>,
    /// Decisions per latency bin ([`LATENCY_BINS_US`], then above the last).
    pub latency_bins: [u64; LATENCY_BINS_US.len() + 1],
}

impl ViewState {
    pub fn push_second(&mut self, s: Second) {
        if self.seconds.len() == HISTORY_LEN {
            self.seconds.pop_front();
        }
        self.seconds.push_back(s);
    }

    pub fn count_latency_us(&mut self, wake_latency_us: f64) {
        let bin = LATENCY_BINS_US
            .iter()
            .position(|&hi| wake_latency_us < hi as f64)
            .unwrap_or(LATENCY_BINS_US.len());
        self.latency_bins[bin] += 1;
    }
}

/// A sparkline of `values` on a log10 scale between their smallest and largest positive value
/// (SAD and |q - q*| fall by decades while servoing); non-finite or non-positive values are
/// drawn as spaces.
pub fn sparkline(values: &[f64]) -> String {
    let logs: Vec<Option<f64>> = values
        .iter()
        .map(|v| (v.is_finite() && *v > 0.0).then(|| v.log10()))
        .collect();
    let (lo, hi) = logs
        .iter()
        .flatten()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(*v), hi.max(*v))
        });
    logs.iter()
        .map(|v| match v {
            None => ' ',
            Some(_) if hi - lo < 1e-12 => BLOCKS[0],
            Some(v) => {
                let k = ((v - lo) / (hi - lo) * (BLOCKS.len() - 1) as f64).round();
                BLOCKS[k as usize]
            }
        })
        .collect()
}

/// The applied method per second: I (IBVS), D (DLBVS), . (none).
pub fn method_strip(seconds: &[Second]) -> String {
    seconds
        .iter()
        .map(|s| match s.method {
            Some(MethodId::Ibvs) => 'I',
            Some(MethodId::Dlbvs) => 'D',
            None => '.',
        })
        .collect()
}

/// The latency histogram, one line per bin with a bar `width` characters at the fullest bin.
pub fn histogram_lines(bins: &[u64; LATENCY_BINS_US.len() + 1], width: usize) -> Vec<String> {
    let top = bins.iter().copied().max().unwrap_or(0).max(1);
    let label = |k: usize| match k {
        0 => format!("< {} us", LATENCY_BINS_US[0]),
        k if k < LATENCY_BINS_US.len() => {
            format!("{}-{} us", LATENCY_BINS_US[k - 1], LATENCY_BINS_US[k])
        }
        _ => format!(">= {} us", LATENCY_BINS_US[LATENCY_BINS_US.len() - 1]),
    };
    bins.iter()
        .enumerate()
        .map(|(k, &n)| {
            let bar = (n as usize * width).div_ceil(top as usize);
            format!("  {:>12} {:<width$} {n}", label(k), "#".repeat(bar))
        })
        .collect()
}

/// The whole view (what one redraw prints, without the screen-clearing codes).
pub fn render(instance: &str, status_line: &str, v: &ViewState) -> String {
    let seconds: Vec<Second> = v.seconds.iter().copied().collect();
    let sad: Vec<f64> = seconds.iter().map(|s| s.sad).collect();
    let err: Vec<f64> = seconds.iter().map(|s| s.error_mm).collect();
    let newest = seconds.last();
    let mut out = format!("hvs monitor: instance {instance} (Ctrl-C detaches; the run goes on)\n");
    out.push_str(status_line);
    out.push('\n');
    out.push_str(&format!(
        "method  {}  (last {} s: I ibvs, D dlbvs, . none)\n",
        method_strip(&seconds),
        seconds.len()
    ));
    out.push_str(&format!(
        "SAD     {}  {:.4}\n",
        sparkline(&sad),
        newest.map_or(f64::NAN, |s| s.sad)
    ));
    out.push_str(&format!(
        "|q-q*|  {}  {:.4} mm\n",
        sparkline(&err),
        newest.map_or(f64::NAN, |s| s.error_mm)
    ));
    out.push_str("wake-up latency of the decisions seen:\n");
    for line in histogram_lines(&v.latency_bins, 40) {
        out.push_str(&line);
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sparkline_spans_the_decades_of_its_values() {
        assert_eq!(sparkline(&[1.0, 0.1, 0.01, 0.001]), "█▆▃▁");
        assert_eq!(sparkline(&[0.5, f64::NAN, 0.0, 0.5]), "▁  ▁");
        assert_eq!(sparkline(&[]), "");
    }

    #[test]
    fn latencies_fall_in_their_bins_and_bars_scale_to_the_fullest() {
        let mut v = ViewState::default();
        for us in [0.5, 9.999, 10.0, 2_000.0, 9_000.0] {
            v.count_latency_us(us);
        }
        assert_eq!(v.latency_bins, [2, 1, 0, 0, 0, 1, 1]);
        let lines = histogram_lines(&v.latency_bins, 10);
        assert_eq!(lines.len(), 7);
        let bar = |l: &str| l.chars().filter(|c| *c == '#').count();
        assert!(lines[0].contains("< 10 us") && lines[0].ends_with(" 2") && bar(&lines[0]) == 10);
        assert!(lines[1].contains("10-50 us") && lines[1].ends_with(" 1") && bar(&lines[1]) == 5);
        assert_eq!(bar(&lines[2]), 0);
        assert!(lines[6].contains(">= 5000 us"));
    }

    #[test]
    fn the_history_keeps_the_last_minute_and_the_view_shows_it() {
        let mut v = ViewState::default();
        for k in 0..70 {
            v.push_second(Second {
                method: if k % 2 == 0 {
                    Some(MethodId::Ibvs)
                } else {
                    None
                },
                sad: 0.3 / f64::from(k + 1),
                error_mm: 1.0 / f64::from(k + 1),
            });
        }
        assert_eq!(v.seconds.len(), HISTORY_LEN);
        let text = render("lab", "t 70 s  converged", &v);
        assert!(text.contains("instance lab") && text.contains("converged"));
        assert!(text.contains(&"I.".repeat(30)), "{text}");
        assert!(text.contains("0.0143 mm"), "{text}");
    }
}
