//! cyclictest (rt-tests), the baseline of `hvs bench latency`: its output parsed, its wake-ups
//! laid out in time, and each late wake-up of one sampler matched with the other's, so that a
//! late cycle of the control loop can be told apart as the machine's (cyclictest was late across
//! the same instant) or its own.

use hvs::core::histogram::Histogram;

/// What one cyclictest thread printed with `-q -h N -v`.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    /// Its latency histogram, in the same form as the control loop's.
    pub histogram: Histogram,
    /// Every wake-up latency of thread 0 in order (whole microseconds, `-v`).
    pub samples_us: Vec<u64>,
}

/// Parses cyclictest's output: histogram rows `usec count`, the overflow and maximum lines, and
/// (with `-v`) the sample lines `thread: cycle: latency`.
pub fn parse(text: &str, histogram_range_us: usize) -> Result<Output, String> {
    let mut h = Histogram::new(histogram_range_us);
    let mut samples_us = Vec::new();
    let mut max_us: Option<u64> = None;
    let mut overflows = 0u64;
    let first_number = |rest: &str| rest.split_whitespace().next().and_then(|v| v.parse().ok());
    for line in text.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            max_us = first_number(rest);
        } else if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            overflows = first_number(rest).unwrap_or(0);
        } else if line.starts_with('#') || line.is_empty() {
            continue;
        } else if line.contains(':') {
            let fields: Vec<&str> = line.split(':').map(str::trim).collect();
            if let [thread, _cycle, latency] = fields.as_slice() {
                if *thread == "0" {
                    let us = latency
                        .parse::<u64>()
                        .map_err(|_| format!("sample line {line:?}: latency {latency:?}"))?;
                    samples_us.push(us);
                }
            }
        } else {
            let mut f = line.split_whitespace();
            let (Some(Ok(us)), Some(Ok(n))) = (
                f.next().map(str::parse::<u64>),
                f.next().map(str::parse::<u64>),
            ) else {
                continue;
            };
            for _ in 0..n {
                // Bin centre: cyclictest counts whole microseconds.
                h.record_ns(us * 1_000 + 500);
            }
        }
    }
    let max_us = max_us.ok_or("no `# Max Latencies` line in cyclictest's output")?;
    for _ in 0..overflows {
        h.record_ns(max_us * 1_000);
    }
    if h.count() == 0 {
        return Err("cyclictest printed no histogram".into());
    }
    h.record_max_ns(max_us * 1_000);
    Ok(Output {
        histogram: h,
        samples_us,
    })
}

/// One wake-up: when it was scheduled and how late it came (ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Wake {
    pub target_ns: u64,
    pub latency_ns: u64,
}

impl From<&hvs::runtime::control::LateCycle> for Wake {
    fn from(l: &hvs::runtime::control::LateCycle) -> Self {
        Self {
            target_ns: l.target_ns,
            latency_ns: l.latency_ns,
        }
    }
}

impl Wake {
    fn woke_ns(&self) -> u64 {
        self.target_ns + self.latency_ns
    }
}

/// cyclictest's wake-ups from its samples: the first one period after `start_ns` (with
/// `--secaligned[=offset]`, the whole second it started on plus the offset), each next one a
/// period on, past every period the wake-up itself overran (cyclictest skips to the first
/// scheduled time not before it woke).
pub fn timeline(start_ns: u64, period_ns: u64, samples_us: &[u64]) -> Vec<Wake> {
    let mut target_ns = start_ns + period_ns;
    samples_us
        .iter()
        .map(|&us| {
            let w = Wake {
                target_ns,
                latency_ns: us * 1_000,
            };
            target_ns += period_ns * w.latency_ns.div_ceil(period_ns).max(1);
            w
        })
        .collect()
}

/// Of `a`'s late wake-ups (latency at least `late_ns`), scheduled within `window_ns`: those that
/// overlap in time (from scheduled time to wake-up) a late wake-up of `b`'s — a stall both saw —
/// each with the time between the two wake-ups (ns, the nearest such of `b`'s), and how many do
/// not (`a`'s alone).
pub fn shared_late(a: &[Wake], b: &[Wake], late_ns: u64, window_ns: (u64, u64)) -> Shared {
    let b_late: Vec<&Wake> = b.iter().filter(|w| w.latency_ns >= late_ns).collect();
    let mut out = Shared::default();
    let in_window =
        |w: &&Wake| w.latency_ns >= late_ns && (window_ns.0..=window_ns.1).contains(&w.target_ns);
    for w in a.iter().filter(in_window) {
        let gap = b_late
            .iter()
            .filter(|v| v.target_ns <= w.woke_ns() && w.target_ns <= v.woke_ns())
            .map(|v| w.woke_ns().abs_diff(v.woke_ns()))
            .min();
        match gap {
            Some(g) => out.wake_gaps_ns.push(g),
            None => out.alone += 1,
        }
    }
    out
}

/// What [`shared_late`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Shared {
    /// One per shared late wake-up: how far apart the two wake-ups were (ns).
    pub wake_gaps_ns: Vec<u64>,
    pub alone: u64,
}

impl Shared {
    pub fn shared(&self) -> u64 {
        self.wake_gaps_ns.len() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OUTPUT: &str = "\
# /dev/cpu_dma_latency set to 0us
       0:       0:      62
       0:       1:    1500
       0:       2:      20
# Histogram
000020 000001
000062 000001
001500 000001
# Total: 000000003
# Min Latencies: 00020
# Avg Latencies: 00527
# Max Latencies: 01500
# Histogram Overflows: 00000
# Histogram Overflow at cycle number:
# Thread 0:
";

    #[test]
    fn parses_histogram_and_samples() {
        let out = parse(OUTPUT, 100_000).unwrap();
        assert_eq!(out.samples_us, vec![62, 1500, 20]);
        assert_eq!(out.histogram.count(), 3);
        // Whole microseconds are recorded at their bin centre.
        assert_eq!(out.histogram.max_ns(), 1_500_500);
        assert_eq!(out.histogram.count_at_or_above_ns(1_001_000), 1);
        assert!(parse("# Histogram\n", 100).is_err());
        let bad = OUTPUT.replace("    1500\n", "    15x0\n");
        assert!(parse(&bad, 100_000).unwrap_err().contains("15x0"));
    }

    #[test]
    fn timeline_skips_the_periods_a_late_wake_up_overran() {
        let p = 1_000_000;
        let t = timeline(5 * p, p, &[10, 2500, 30, 1000, 0]);
        let targets: Vec<u64> = t.iter().map(|w| w.target_ns / p).collect();
        // 2.5 ms late at 7 ms: woke at 9.5, next at 10; exactly 1 ms late at 11: next at 12.
        assert_eq!(targets, vec![6, 7, 10, 11, 12]);
        assert_eq!(t[1].latency_ns, 2_500_000);
    }

    #[test]
    fn late_wake_ups_pair_when_they_overlap_in_time() {
        let late = 1_001_000;
        let w = |target_ns, latency_ns| Wake {
            target_ns,
            latency_ns,
        };
        // A stall from 1.00 to 3.60 ms hits b at 1.00 (2.6 ms late) and a at 1.05 (2.55 ms).
        // One that begins after b woke at 10.02 hits a alone at 10.05.
        let a = [
            w(1_050_000, 2_550_000),
            w(10_050_000, 1_300_000),
            w(20_050_000, 5),
        ];
        let b = [
            w(1_000_000, 2_600_000),
            w(10_000_000, 20_000),
            w(11_000_000, 350_000),
        ];
        let ab = shared_late(&a, &b, late, (0, u64::MAX));
        assert_eq!((ab.shared(), ab.alone), (1, 1));
        // Both woke at 3.60 ms.
        assert_eq!(ab.wake_gaps_ns, vec![0]);
        let ba = shared_late(&b, &a, late, (0, u64::MAX));
        assert_eq!((ba.shared(), ba.alone), (1, 0));
        // Outside the window nothing counts.
        let ab = shared_late(&a, &b, late, (5_000_000, 30_000_000));
        assert_eq!((ab.shared(), ab.alone), (0, 1));
    }
}
