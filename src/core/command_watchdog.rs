//! The actuator side's command watchdog: the plant and the servo bridge hold (stop following)
//! and flag when the newest command is older than a configured age, e.g. because `control`
//! died or hangs. Time is passed in (the writer's and the reader's CLOCK_MONOTONIC).

/// Whether the newest command may be followed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandFreshness {
    /// No command written yet (the actuator holds its start pose).
    None,
    Fresh,
    /// Older than the limit, or stamped in the future (a clock that cannot be trusted).
    Stale,
}

/// Watches the age of the newest command; counts the times it went stale.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandWatchdog {
    max_age_ns: u64,
    stale: bool,
    /// Times the command went from fresh to stale.
    pub stale_events: u64,
}

impl CommandWatchdog {
    pub fn new(max_age_ns: u64) -> Self {
        Self {
            max_age_ns,
            stale: false,
            stale_events: 0,
        }
    }

    /// The freshness at `now_ns` of a command stamped `command_t_ns` (None: no command yet).
    pub fn check(&mut self, now_ns: u64, command_t_ns: Option<u64>) -> CommandFreshness {
        let Some(t) = command_t_ns else {
            return CommandFreshness::None;
        };
        let too_old = now_ns.saturating_sub(t) > self.max_age_ns;
        let from_future = t > now_ns.saturating_add(self.max_age_ns);
        let stale = too_old || from_future;
        if stale && !self.stale {
            self.stale_events += 1;
        }
        self.stale = stale;
        if stale {
            CommandFreshness::Stale
        } else {
            CommandFreshness::Fresh
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_command_older_than_the_limit_is_stale_until_a_fresh_one_comes() {
        let mut w = CommandWatchdog::new(50_000_000);
        assert_eq!(w.check(1_000, None), CommandFreshness::None);
        assert_eq!(
            w.check(100_000_000, Some(60_000_000)),
            CommandFreshness::Fresh
        );
        assert_eq!(
            w.check(110_000_000, Some(60_000_000)),
            CommandFreshness::Fresh
        );
        assert_eq!(
            w.check(110_000_001, Some(60_000_000)),
            CommandFreshness::Stale
        );
        assert_eq!(
            w.check(200_000_000, Some(60_000_000)),
            CommandFreshness::Stale
        );
        assert_eq!(w.stale_events, 1, "one episode");
        assert_eq!(
            w.check(200_000_000, Some(199_000_000)),
            CommandFreshness::Fresh
        );
        // A stamp from the future is not trusted either.
        assert_eq!(
            w.check(200_000_000, Some(900_000_000)),
            CommandFreshness::Stale
        );
        assert_eq!(w.stale_events, 2);
    }
}
