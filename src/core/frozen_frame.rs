//! A frozen camera: the same pixels delivered again with fresh stamps while the robot moves
//! (a stalled driver, a camera that hands its last buffer out again). Its frames look fresh by
//! their time, and servoing on them winds the setpoint up; they are known by their content.
//! A still robot legitimately sees the same picture (a rendered view is bit-identical), so a
//! frame counts as frozen only once the robot has moved more than a bound since those pixels
//! first came.

/// Remembers the newest distinct picture and the pose at which it first came.
#[derive(Debug, Clone)]
pub struct FrozenFrameDetector {
    last_rgb: Vec<u8>,
    /// The pose (mm) of the frame that first showed `last_rgb`.
    first_q_mm: [f64; 2],
    motion_mm: f64,
    seen: bool,
}

impl FrozenFrameDetector {
    /// For frames of `frame_len` bytes; a picture is frozen once the robot moved more than
    /// `motion_mm` (|dq|inf) since it first came. The buffer is allocated here, once.
    pub fn new(frame_len: usize, motion_mm: f64) -> Self {
        Self {
            last_rgb: vec![0; frame_len],
            first_q_mm: [0.0; 2],
            motion_mm,
            seen: false,
        }
    }

    /// Whether the frame `rgb` taken at pose `q_mm` is a frozen one.
    pub fn is_frozen(&mut self, rgb: &[u8], q_mm: [f64; 2]) -> bool {
        if rgb.len() != self.last_rgb.len() {
            return false;
        }
        if !self.seen || rgb != self.last_rgb.as_slice() {
            self.last_rgb.copy_from_slice(rgb);
            self.first_q_mm = q_mm;
            self.seen = true;
            return false;
        }
        let moved = (q_mm[0] - self.first_q_mm[0])
            .abs()
            .max((q_mm[1] - self.first_q_mm[1]).abs());
        moved > self.motion_mm
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_picture_is_frozen_only_once_the_robot_moved() {
        let mut d = FrozenFrameDetector::new(4, 0.5);
        let (a, b) = ([1u8, 2, 3, 4], [1u8, 2, 3, 5]);
        assert!(!d.is_frozen(&a, [0.0, 0.0]));
        // A still robot sees the same picture: not frozen.
        assert!(!d.is_frozen(&a, [0.0, 0.0]));
        // Moving a little per frame: the motion adds up since the picture first came.
        assert!(!d.is_frozen(&a, [0.3, 0.0]));
        assert!(d.is_frozen(&a, [0.6, 0.0]));
        assert!(d.is_frozen(&a, [0.6, -0.2]));
        // A new picture: fresh again, from its own pose.
        assert!(!d.is_frozen(&b, [0.7, 0.0]));
        assert!(!d.is_frozen(&b, [1.1, 0.0]));
        assert!(d.is_frozen(&b, [1.3, 0.0]));
        // Another size never matches.
        assert!(!d.is_frozen(&[0u8; 3], [9.0, 9.0]));
    }
}
