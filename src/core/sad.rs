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
    // Exact integer sum. Per chunk of 4096 bytes a u32 cannot overflow (4096 * 255 < 2^32), and
    // the plain zip/map/sum form auto-vectorises.
    let mut total: u64 = 0;
    for (a, b) in target.chunks(4096).zip(current.chunks(4096)) {
        let chunk: u32 = a
            .iter()
            .zip(b)
            .map(|(x, y)| u32::from(x.abs_diff(*y)))
            .sum();
        total += u64::from(chunk);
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
