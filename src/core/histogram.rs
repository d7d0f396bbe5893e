//! A latency histogram with 1 us bins, allocated once (recording never allocates), and its
//! cyclictest-style figures (DESIGN.md: Min/Avg/Max, percentiles, an overflow count).

/// cyclictest-style figures of a histogram (microseconds). The percentiles of an empty
/// histogram are NaN (written to JSON as null, and read back as NaN).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LatencySummary {
    pub min: f64,
    pub mean: f64,
    #[serde(deserialize_with = "null_as_nan")]
    pub p50: f64,
    #[serde(deserialize_with = "null_as_nan")]
    pub p99: f64,
    #[serde(deserialize_with = "null_as_nan")]
    pub p999: f64,
    pub max: f64,
    pub overflow: u64,
}

/// JSON has no NaN: serde_json writes it as null.
fn null_as_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

impl LatencySummary {
    pub fn of(h: &Histogram) -> Self {
        Self {
            min: h.min_ns() as f64 / 1e3,
            mean: h.mean_ns() / 1e3,
            p50: h.percentile_us(50.0),
            p99: h.percentile_us(99.0),
            p999: h.percentile_us(99.9),
            max: h.max_ns() as f64 / 1e3,
            overflow: h.overflow(),
        }
    }
}

/// Latency histogram with 1 us bins, allocated once; recording never allocates.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    bins: Vec<u64>,
    overflow: u64,
    count: u64,
    sum_ns: u128,
    min_ns: u64,
    max_ns: u64,
}

impl Histogram {
    /// Bins for 0..`range_us` microseconds; larger values count as overflow (max still exact).
    pub fn new(range_us: usize) -> Self {
        Self {
            bins: vec![0; range_us.max(1)],
            overflow: 0,
            count: 0,
            sum_ns: 0,
            min_ns: u64::MAX,
            max_ns: 0,
        }
    }

    pub fn record_ns(&mut self, v_ns: u64) {
        let us = (v_ns / 1_000) as usize;
        match self.bins.get_mut(us) {
            Some(b) => *b += 1,
            None => self.overflow += 1,
        }
        self.count += 1;
        self.sum_ns += u128::from(v_ns);
        self.min_ns = self.min_ns.min(v_ns);
        self.max_ns = self.max_ns.max(v_ns);
    }

    /// Raises the recorded maximum (for histograms built from binned data).
    pub fn record_max_ns(&mut self, v_ns: u64) {
        self.max_ns = self.max_ns.max(v_ns);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn overflow(&self) -> u64 {
        self.overflow
    }

    pub fn max_ns(&self) -> u64 {
        self.max_ns
    }

    pub fn min_ns(&self) -> u64 {
        if self.count == 0 {
            0
        } else {
            self.min_ns
        }
    }

    pub fn mean_ns(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_ns as f64 / self.count as f64
        }
    }

    /// Upper edge (us) of the bin holding the p-th percentile (nearest rank); overflowed values
    /// report the exact maximum.
    pub fn percentile_us(&self, p: f64) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        let rank = ((p / 100.0) * self.count as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (us, n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return (us + 1) as f64;
            }
        }
        self.max_ns as f64 / 1_000.0
    }

    /// Values at or above `threshold_ns` (counted from the bins; exact when the threshold is a
    /// whole microsecond).
    pub fn count_at_or_above_ns(&self, threshold_ns: u64) -> u64 {
        let first = (threshold_ns / 1_000) as usize;
        self.bins.iter().skip(first).sum::<u64>() + self.overflow
    }

    /// Non-empty bins as (us, count), for JSON output.
    pub fn nonzero_bins(&self) -> Vec<(usize, u64)> {
        self.bins
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(us, n)| (us, *n))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_percentiles_and_overflow() {
        let mut h = Histogram::new(100);
        for v in 0..100u64 {
            h.record_ns(v * 1_000 + 500);
        }
        h.record_ns(250_000);
        assert_eq!(h.count(), 101);
        assert_eq!(h.overflow(), 1);
        assert_eq!(h.percentile_us(50.0), 51.0);
        assert_eq!(h.percentile_us(100.0), 250.0);
        assert_eq!(h.max_ns(), 250_000);
        assert_eq!(h.min_ns(), 500);
        assert_eq!(h.count_at_or_above_ns(99_000), 2);
    }
}
