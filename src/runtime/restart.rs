//! When the supervisor restarts a crashed estimator: after a delay that doubles with each
//! crash in quick succession (up to a maximum), and not at all after too many of them in a row
//! (a crash loop ends the run instead of hammering the machine). A child that stayed up for
//! `healthy_after` is forgiven. Time is passed in.

/// rt.toml's `[supervisor]`, in nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RestartPolicy {
    pub delay_ns: u64,
    pub max_delay_ns: u64,
    /// Crashes in a row (each within `healthy_after_ns` of its start) that are restarted.
    pub max_quick_restarts: u32,
    pub healthy_after_ns: u64,
}

/// What to do about a child that died.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Start it again at this time.
    RestartAt(u64),
    /// It crashed this many times in a row: stop restarting.
    GiveUp { crashes_in_a_row: u32 },
}

/// One child's restart state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    policy: RestartPolicy,
    started_ns: u64,
    quick: u32,
}

impl Backoff {
    pub fn new(policy: RestartPolicy, started_ns: u64) -> Self {
        Self {
            policy,
            started_ns,
            quick: 0,
        }
    }

    /// The child was (re)started at `now_ns`.
    pub fn started(&mut self, now_ns: u64) {
        self.started_ns = now_ns;
    }

    /// The child died at `now_ns`.
    pub fn died(&mut self, now_ns: u64) -> Verdict {
        if now_ns.saturating_sub(self.started_ns) >= self.policy.healthy_after_ns {
            self.quick = 0;
        }
        if self.quick >= self.policy.max_quick_restarts {
            return Verdict::GiveUp {
                crashes_in_a_row: self.quick + 1,
            };
        }
        let delay = self
            .policy
            .delay_ns
            .saturating_mul(1u64 << self.quick.min(32))
            .min(self.policy.max_delay_ns);
        self.quick += 1;
        Verdict::RestartAt(now_ns.saturating_add(delay))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const POLICY: RestartPolicy = RestartPolicy {
        delay_ns: 100 * MS,
        max_delay_ns: 500 * MS,
        max_quick_restarts: 4,
        healthy_after_ns: 10_000 * MS,
    };

    #[test]
    fn quick_crashes_back_off_then_give_up_and_a_healthy_run_is_forgiven() {
        let mut b = Backoff::new(POLICY, 0);
        let mut now = 1_000 * MS;
        let mut delays = Vec::new();
        for _ in 0..4 {
            match b.died(now) {
                Verdict::RestartAt(t) => {
                    delays.push((t - now) / MS);
                    now = t;
                    b.started(now);
                    now += 50 * MS; // crashes again soon
                }
                v => panic!("{v:?}"),
            }
        }
        assert_eq!(delays, [100, 200, 400, 500], "doubling, capped");
        assert_eq!(
            b.died(now),
            Verdict::GiveUp {
                crashes_in_a_row: 5
            }
        );
        // After a run of 10 s the count starts again.
        let mut b = Backoff::new(POLICY, 0);
        for _ in 0..4 {
            let _ = b.died(now);
        }
        b.started(now);
        assert_eq!(
            b.died(now + 10_000 * MS),
            Verdict::RestartAt(now + 10_100 * MS)
        );
    }
}
