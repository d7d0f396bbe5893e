//! `rt-config/soak.toml`: how often `hvs soak` measures the processes and how it judges that a
//! measure grows without bound.

use serde::Deserialize;

use super::{Checker, ConfigError, Validate};

/// `rt-config/soak.toml`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SoakConfig {
    /// The processes are measured this often while a run goes on (s).
    pub sample_period_s: f64,
    /// Resident memory may exceed the first half's maximum by this fraction of it ...
    pub rss_tolerance_fraction: f64,
    /// ... or by this much, whichever is larger (KiB).
    pub rss_tolerance_kib: u64,
    /// Counts (fds, threads, /dev/shm segments, node folders) may exceed the first half's
    /// maximum by this many.
    pub count_tolerance: u64,
}

impl Validate for SoakConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_open_min("sample_period_s", self.sample_period_s, 0.0, 60.0)?;
        c.range(
            "rss_tolerance_fraction",
            self.rss_tolerance_fraction,
            0.0,
            1.0,
        )?;
        c.range_u64("rss_tolerance_kib", self.rss_tolerance_kib, 0, 1 << 22)?;
        c.range_u64("count_tolerance", self.count_tolerance, 0, 1 << 16)
    }
}
