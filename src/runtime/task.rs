//! The shape of every process (as copper-rs tasks): a task is a plain struct whose
//! [`Task::process`] takes the clock and the activation's inputs and returns its outputs. It
//! opens nothing, reads no clock of its own and never sleeps, so the same task runs in its
//! process under CLOCK_MONOTONIC ([`Monotonic`]) and in a unit test under a simulated clock
//! ([`SimClock`]). The runners of [`super::runner`] own set-up, the loop, the stop signal and
//! tear-down around it.

use std::cell::Cell;

/// Where a task reads the time (nanoseconds on one clock shared by the processes).
pub trait Clock {
    fn now_ns(&self) -> u64;
}

/// CLOCK_MONOTONIC: the clock of the runtime's processes.
#[derive(Debug, Clone, Copy, Default)]
pub struct Monotonic;

impl Clock for Monotonic {
    fn now_ns(&self) -> u64 {
        super::rt::monotonic_ns()
    }
}

/// A simulated clock: it reads `now` and moves by `tick_ns` after each read (0: it stands
/// still until set), so a test steps time exactly.
#[derive(Debug, Default)]
pub struct SimClock {
    now_ns: Cell<u64>,
    tick_ns: u64,
}

impl SimClock {
    pub fn at(now_ns: u64) -> Self {
        Self {
            now_ns: Cell::new(now_ns),
            tick_ns: 0,
        }
    }

    /// A clock that advances by `tick_ns` at every read (time passing inside an activation).
    pub fn ticking(now_ns: u64, tick_ns: u64) -> Self {
        Self {
            now_ns: Cell::new(now_ns),
            tick_ns,
        }
    }

    pub fn set(&self, now_ns: u64) {
        self.now_ns.set(now_ns);
    }

    pub fn advance(&self, by_ns: u64) {
        self.now_ns.set(self.now_ns.get() + by_ns);
    }

    /// The time, without reading it as a task would (no tick).
    pub fn peek(&self) -> u64 {
        self.now_ns.get()
    }
}

impl Clock for SimClock {
    fn now_ns(&self) -> u64 {
        let now = self.now_ns.get();
        self.now_ns.set(now + self.tick_ns);
        now
    }
}

/// A process's logic: one activation (a period, a frame, bytes on the line) at a time.
pub trait Task {
    /// What one activation is given (messages taken from the ports, a buffer to fill).
    type Input<'i>;
    /// What it gives back (messages to publish, what the runner is to do).
    type Output;

    fn process(&mut self, clock: &impl Clock, input: Self::Input<'_>) -> Self::Output;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ticking_clock_moves_after_each_read_and_a_set_one_stands_still() {
        let c = SimClock::ticking(100, 5);
        assert_eq!((c.now_ns(), c.now_ns(), c.peek()), (100, 105, 110));
        let s = SimClock::at(7);
        assert_eq!((s.now_ns(), s.now_ns()), (7, 7));
        s.advance(3);
        assert_eq!(s.now_ns(), 10);
    }
}
