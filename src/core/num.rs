//! Small numeric helpers shared by the hot loops.

/// `x.floor() as i64` without the libm call that baseline x86-64 (no SSE4.1 `roundsd`) makes
/// for `f64::floor`. Exact for |x| < 2^63.
#[inline(always)]
pub fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x {
        i - 1
    } else {
        i
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_matches_std() {
        for x in [
            -2.5,
            -2.0,
            -1e-12,
            0.0,
            1e-12,
            0.999_999,
            1.0,
            3.7,
            -1e9 - 0.5,
            1e15 + 0.5,
        ] {
            assert_eq!(floor_i64(x), x.floor() as i64, "x = {x}");
        }
    }
}
