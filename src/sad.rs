//! The image difference the hybrid switch uses. The paper's eq. (10) writes
//! `SAD = sum |I0* - I*|` on normalised images without fixing the normalisation; DESIGN.md
//! decides: the mean over pixels and channels of `|I0/255 - I/255|`, so SAD lies in [0, 1] and the
//! paper's convergence threshold is 0.06 on this scale.

/// Mean absolute difference of two equally sized 8-bit images, in [0, 1].
pub fn sad(target: &[u8], current: &[u8]) -> f64 {
    assert_eq!(
        target.len(),
        current.len(),
        "SAD of images of different sizes"
    );
    if target.is_empty() {
        return 0.0;
    }
    // Integer sum (exact, order-independent); 8 lanes let the compiler vectorise it.
    let mut lanes = [0u32; 8];
    let mut total: u64 = 0;
    for (a, b) in target.chunks(1 << 16).zip(current.chunks(1 << 16)) {
        // A chunk of 65536 bytes sums to at most 65536 * 255 / 8 per lane: no u32 overflow.
        for (ca, cb) in a.chunks(8).zip(b.chunks(8)) {
            for i in 0..ca.len() {
                lanes[i] += u32::from(ca[i].abs_diff(cb[i]));
            }
        }
        total += lanes.iter().map(|&v| u64::from(v)).sum::<u64>();
        lanes = [0; 8];
    }
    total as f64 / (255.0 * target.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sad_bounds_and_value() {
        let a = vec![0u8; 300];
        let b = vec![255u8; 300];
        assert_eq!(sad(&a, &a), 0.0);
        assert_eq!(sad(&a, &b), 1.0);
        let c: Vec<u8> = (0..300).map(|i| (i % 2 * 51) as u8).collect();
        assert!((sad(&a, &c) - 0.1).abs() < 1e-12);
        // Longer than one accumulation chunk.
        let big_a = vec![10u8; 200_000];
        let big_b = vec![13u8; 200_000];
        assert!((sad(&big_a, &big_b) - 3.0 / 255.0).abs() < 1e-12);
    }
}
