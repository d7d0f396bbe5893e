//! Feature detection accuracy against the projected true corners, and "not detected" when the
//! block is fully occluded or partly out of view.

use crate::common::World;
use hvs::core::kinematics::TendonMm;
use hvs::core::render::{apply_occluders, Occluder};
use rand::{Rng, SeedableRng};

const SUBPIXEL_RMS_LIMIT_PX: f64 = 0.3;

/// Random configuration in the disk of radius `r_mm`.
fn random_q(rng: &mut impl Rng, r_mm: f64) -> TendonMm {
    let r = r_mm * rng.gen::<f64>().sqrt();
    let a = rng.gen_range(0.0..std::f64::consts::TAU);
    TendonMm::new(r * a.cos(), r * a.sin())
}

#[test]
fn corners_are_subpixel_accurate_over_200_random_views() {
    let mut w = World::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2024);
    let (mut sum_sq, mut n_points, mut worst, mut views) = (0.0, 0usize, 0.0f64, 0);
    let margin_px = 3.0;
    while views < 200 {
        let q = random_q(&mut rng, 3.5);
        let Some(truth) = w.true_corners(&q) else {
            continue;
        };
        if !truth.iter().all(|p| w.camera.contains(p, margin_px)) {
            continue;
        }
        views += 1;
        w.render(&q);
        let found = w
            .detector
            .detect(&w.rgb)
            .unwrap_or_else(|e| panic!("q {q:?}: block fully visible but not detected: {e}"));
        for t in &truth {
            // Ordering is checked by IBVS matching; here each true corner's nearest detection.
            let d = found
                .0
                .iter()
                .map(|p| (p - t).norm())
                .fold(f64::INFINITY, f64::min);
            sum_sq += d * d;
            worst = worst.max(d);
            n_points += 1;
        }
    }
    let rms = (sum_sq / n_points as f64).sqrt();
    println!("corner RMS error {rms:.4} px over {views} views, worst {worst:.4} px");
    assert!(rms <= SUBPIXEL_RMS_LIMIT_PX, "RMS {rms} px");
}

#[test]
fn detection_order_is_consistent_with_the_projection_order() {
    let mut w = World::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let target = {
        w.render(&TendonMm::zeros());
        w.detector.detect(&w.rgb).unwrap()
    };
    for _ in 0..30 {
        let q = random_q(&mut rng, 2.5);
        let truth = w.true_corners(&q).unwrap();
        w.render(&q);
        let found = w.detector.detect(&w.rgb).unwrap().matched_to(&target);
        // The matched ordering puts each detection next to the same true corner as at q = 0.
        let truth0 = w.true_corners(&TendonMm::zeros()).unwrap();
        for i in 0..4 {
            let k = (0..4)
                .min_by(|&a, &b| {
                    (truth0[a] - target.0[i])
                        .norm()
                        .total_cmp(&(truth0[b] - target.0[i]).norm())
                })
                .unwrap();
            assert!((found.0[i] - truth[k]).norm() < 1.0, "q {q:?} corner {i}");
        }
    }
}

#[test]
fn fully_occluded_block_is_never_detected() {
    let mut w = World::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(77);
    let mut tried = 0;
    while tried < 100 {
        let q = random_q(&mut rng, 3.0);
        let Some(truth) = w.true_corners(&q) else {
            continue;
        };
        if !truth.iter().all(|p| w.camera.contains(p, 3.0)) {
            continue;
        }
        tried += 1;
        w.render(&q);
        // A black rectangle over the block's bounding box plus a random margin.
        let pad = rng.gen_range(1.0..12.0);
        let x0 = truth.iter().map(|p| p.x).fold(f64::INFINITY, f64::min) - pad;
        let y0 = truth.iter().map(|p| p.y).fold(f64::INFINITY, f64::min) - pad;
        let x1 = truth.iter().map(|p| p.x).fold(f64::NEG_INFINITY, f64::max) + pad;
        let y1 = truth.iter().map(|p| p.y).fold(f64::NEG_INFINITY, f64::max) + pad;
        let occ = Occluder {
            x_px: x0.max(0.0) as u32,
            y_px: y0.max(0.0) as u32,
            width_px: (x1 - x0.max(0.0)).ceil() as u32,
            height_px: (y1 - y0.max(0.0)).ceil() as u32,
        };
        apply_occluders(&w.camera, &mut w.rgb, &[occ]);
        let det = w.detector.detect(&w.rgb);
        assert!(det.is_err(), "q {q:?}: occluded block reported as {det:?}");
    }
}

#[test]
fn partly_occluded_block_is_never_detected() {
    let mut w = World::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(78);
    for _ in 0..100 {
        let q = random_q(&mut rng, 2.0);
        let truth = w.true_corners(&q).unwrap();
        w.render(&q);
        // A rectangle covering one random corner's neighbourhood or a band across the block.
        let c = truth[rng.gen_range(0..4)];
        let size = rng.gen_range(6.0..20.0);
        let occ = Occluder {
            x_px: (c.x - size / 2.0).max(0.0) as u32,
            y_px: (c.y - size / 2.0).max(0.0) as u32,
            width_px: size as u32,
            height_px: size as u32,
        };
        apply_occluders(&w.camera, &mut w.rgb, &[occ]);
        let det = w.detector.detect(&w.rgb);
        assert!(
            det.is_err(),
            "q {q:?}: partly occluded block reported as {det:?}"
        );
    }
}

#[test]
fn block_cut_by_the_border_is_never_detected() {
    let mut w = World::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(79);
    let mut tried = 0;
    while tried < 100 {
        let q = random_q(&mut rng, 6.0);
        let Some(truth) = w.true_corners(&q) else {
            continue;
        };
        let inside = truth.iter().filter(|p| w.camera.contains(p, 0.0)).count();
        // Half out of view: some corners inside, some outside the image.
        if inside == 0 || inside == 4 {
            continue;
        }
        tried += 1;
        w.render(&q);
        let det = w.detector.detect(&w.rgb);
        assert!(det.is_err(), "q {q:?}: cut block reported as {det:?}");
    }
}
