//! `rt-config/doctor.toml`: what `hvs doctor` asks of a host beyond rt.toml.

use serde::Deserialize;

use super::{Checker, ConfigError, Validate};

/// `rt-config/doctor.toml`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DoctorConfig {
    /// RLIMIT_MEMLOCK a process that locks its memory needs (MiB).
    pub memlock_mib: u64,
    /// Shared memory one instance's services take (MiB).
    pub shm_mib: u64,
    /// The USB serial adapter's latency timer at most (ms).
    pub latency_timer_ms: u32,
}

impl Validate for DoctorConfig {
    fn validate(&self, c: &Checker<'_>) -> Result<(), ConfigError> {
        c.range_u64("memlock_mib", self.memlock_mib, 1, 1 << 20)?;
        c.range_u64("shm_mib", self.shm_mib, 1, 1 << 20)?;
        c.range_u64("latency_timer_ms", self.latency_timer_ms.into(), 1, 255)
    }
}
