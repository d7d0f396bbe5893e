//! What a camera driver's frame numbers and error flags say about the frames that never reached
//! the controller: a gap in V4L2's sequence numbers (`v4l2_buffer.sequence`, counted up by the
//! driver for every frame it captured, 32 bits, wrapping) is frames the driver dropped; a buffer
//! flagged as an error, or short, is a frame refused. Both are counted here; the control task
//! sees either as a frame that did not come (a miss at its deadline).

/// The counts of one capture stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DriverFrames {
    last_sequence: Option<u32>,
    /// Frames missing from the driver's numbering.
    pub dropped: u64,
    /// Buffers refused (flagged as an error by the driver, or holding less than a frame).
    pub refused: u64,
}

impl DriverFrames {
    /// A good frame numbered `sequence` arrived.
    pub fn frame(&mut self, sequence: u32) {
        if let Some(last) = self.last_sequence {
            let step = sequence.wrapping_sub(last);
            // A step back (or none) is a restarted stream's numbering, not a gap.
            if (1..=i32::MAX as u32).contains(&step) {
                self.dropped += u64::from(step - 1);
            }
        }
        self.last_sequence = Some(sequence);
    }

    /// A buffer was refused (its number still counts as seen).
    pub fn refused(&mut self, sequence: u32) {
        self.refused += 1;
        self.frame(sequence);
    }

    /// Everything counted (what a fault log is rewritten on).
    pub fn total(&self) -> u64 {
        self.dropped + self.refused
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_in_the_numbering_are_dropped_frames_and_refusals_count_apart() {
        let mut d = DriverFrames::default();
        for s in [7, 8, 9, 12, 13] {
            d.frame(s);
        }
        assert_eq!(d.dropped, 2, "10 and 11 never came");
        d.refused(14);
        d.frame(15);
        assert_eq!((d.dropped, d.refused, d.total()), (2, 1, 3));
        // The 32-bit counter wraps.
        let mut w = DriverFrames::default();
        w.frame(u32::MAX - 1);
        w.frame(1);
        assert_eq!(w.dropped, 2, "u32::MAX and 0 never came");
        // A stream started again numbers from 0: no gap.
        w.frame(0);
        assert_eq!(w.dropped, 2);
    }
}
