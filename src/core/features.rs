//! Detection of the four IBVS point features: the top-face corners of the blue block, with
//! sub-pixel accuracy, in a consistent order, or an explicit "not detected".
//!
//! 1. Blueness `B - (R + G) / 2` per pixel (the scene reserves blue for the block, so every
//!    other surface has blueness <= 0 and mixes linearly with it at anti-aliased edges).
//! 2. Largest 4-connected blob above `min_blueness`; rejected if small, touching the image
//!    border (cut off), or bordering pure black (an occluder).
//! 3. Coarse corners from the blob's convex hull (farthest-point construction).
//! 4. Each edge is re-measured at 1 px spacing by integrating the blueness profile across it
//!    (normalised by the local inside level), a total-least-squares line is fitted, and
//!    neighbouring lines are intersected; two passes. A poor line fit or a blob whose area does not
//!    match the fitted quadrilateral is rejected.

use nalgebra::{Point2, Vector2};

use crate::core::lens::LensCamera;
use crate::core::num::floor_i64;

/// Pixels darker than this in every channel count as occluder black.
const OCCLUDER_BLACK_LEVEL: u8 = 8;
/// Half-length of the profile across an edge (px) and its sampling step.
const PROFILE_HALF_PX: f64 = 2.5;
const PROFILE_STEP_PX: f64 = 0.25;
/// Fraction of each edge left out at both ends (near corners the profile sees two edges).
const EDGE_END_MARGIN: f64 = 0.2;
/// Smallest distance of a coarse corner from the opposite diagonal (px).
const MIN_CORNER_OFFSET_PX: f64 = 2.0;
/// Refinement passes (lines from corners, corners from lines).
const REFINE_PASSES: usize = 2;

/// The four corners in image pixels, ordered clockwise on screen starting top-left.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corners(pub [Point2<f64>; 4]);

impl Corners {
    /// Centroid of the four points.
    pub fn centroid(&self) -> Point2<f64> {
        let s = self
            .0
            .iter()
            .fold(Vector2::zeros(), |acc, p| acc + p.coords);
        Point2::from(s / 4.0)
    }

    /// Returns these corners cyclically shifted to best match `reference`'s ordering
    /// (smallest sum of squared centroid-relative differences).
    pub fn matched_to(&self, reference: &Corners) -> Corners {
        let (c, rc) = (self.centroid(), reference.centroid());
        let cost = |shift: usize| -> f64 {
            (0..4)
                .map(|i| ((self.0[(i + shift) % 4] - c) - (reference.0[i] - rc)).norm_squared())
                .sum()
        };
        let best = (0..4)
            .min_by(|&a, &b| cost(a).total_cmp(&cost(b)))
            .unwrap_or(0);
        Corners(std::array::from_fn(|i| self.0[(i + best) % 4]))
    }
}

/// Why the features were not reported.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum NotDetected {
    #[error("no blue blob")]
    NoBlob,
    #[error("blob too small ({area_px} px)")]
    TooSmall { area_px: usize },
    #[error("block cut by the image border")]
    CutByBorder,
    #[error("block partly occluded")]
    Occluded,
    #[error("blob is not a quadrilateral")]
    BadShape,
    #[error("corner fit too poor (edge RMS {rms_px:.2} px)")]
    BadFit { rms_px: f64 },
}

impl NotDetected {
    /// Short machine-readable name for telemetry.
    pub fn code(&self) -> &'static str {
        match self {
            NotDetected::NoBlob => "no-blob",
            NotDetected::TooSmall { .. } => "too-small",
            NotDetected::CutByBorder => "cut-by-border",
            NotDetected::Occluded => "occluded",
            NotDetected::BadShape => "bad-shape",
            NotDetected::BadFit { .. } => "bad-fit",
        }
    }
}

/// Thresholds of the detector (from `controller.toml` `[features]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureParams {
    pub min_blueness: f64,
    pub min_area_px: u32,
    pub max_fit_rms_px: f64,
    pub max_area_mismatch: f64,
}

/// A total-least-squares line fit, accumulated point by point: sums of x, y, xx, xy, yy.
#[derive(Debug, Default)]
struct LineFit {
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    count: usize,
}

impl LineFit {
    fn add(&mut self, p: Point2<f64>) {
        self.sx += p.x;
        self.sy += p.y;
        self.sxx += p.x * p.x;
        self.sxy += p.x * p.y;
        self.syy += p.y * p.y;
        self.count += 1;
    }

    /// The line through the points and their RMS distance to it (None below three points).
    fn line(&self) -> Option<(Line, f64)> {
        if self.count < 3 {
            return None;
        }
        let m = self.count as f64;
        let (mx, my) = (self.sx / m, self.sy / m);
        let (cxx, cxy, cyy) = (
            self.sxx / m - mx * mx,
            self.sxy / m - mx * my,
            self.syy / m - my * my,
        );
        // Smallest eigenvalue of the 2x2 covariance = mean squared distance to the line;
        // its eigenvector is the line normal.
        let tr = cxx + cyy;
        let det = cxx * cyy - cxy * cxy;
        let lambda_min = tr / 2.0 - ((tr * tr / 4.0 - det).max(0.0)).sqrt();
        let normal = if cxy.abs() > 1e-12 {
            Vector2::new(cxy, lambda_min - cxx).normalize()
        } else if cxx < cyy {
            Vector2::new(1.0, 0.0)
        } else {
            Vector2::new(0.0, 1.0)
        };
        let line = Line {
            normal,
            offset: normal.x * mx + normal.y * my,
        };
        Some((line, lambda_min.max(0.0).sqrt()))
    }
}

/// Line `n . p = c` with unit normal.
#[derive(Debug, Clone, Copy)]
struct Line {
    normal: Vector2<f64>,
    offset: f64,
}

impl Line {
    fn intersect(&self, other: &Line) -> Option<Point2<f64>> {
        let det = self.normal.x * other.normal.y - self.normal.y * other.normal.x;
        (det.abs() > 1e-9).then(|| {
            Point2::new(
                (self.offset * other.normal.y - self.normal.y * other.offset) / det,
                (self.normal.x * other.offset - self.offset * other.normal.x) / det,
            )
        })
    }
}

/// The detector with its preallocated scratch buffers (one per image size).
#[derive(Debug, Clone)]
pub struct FeatureDetector {
    params: FeatureParams,
    width: usize,
    height: usize,
    blueness: Vec<f32>,
    labels: Vec<u32>,
    stack: Vec<u32>,
    /// Pixels of all blobs, blob after blob.
    pixels: Vec<u32>,
    points: Vec<Point2<f64>>,
    hull: Vec<Point2<f64>>,
    /// The camera's lens when it bends straight edges (None for an ideal pinhole): edge points
    /// are fitted where its ideal pinhole sees them, so the block's edges are straight lines.
    lens: Option<LensCamera>,
}

impl FeatureDetector {
    /// The detector of frames of `camera`: through a lens, each edge's line is fitted to the
    /// edge points undistorted ([`LensCamera::to_ideal`]) and the corners are mapped back to
    /// the camera's pixels, so a barrel's curved edges meet at the true corners.
    pub fn for_camera(params: FeatureParams, camera: &LensCamera) -> Self {
        let mut detector = Self::new(params, camera.width_px, camera.height_px);
        detector.lens = (!camera.is_ideal_pinhole()).then_some(*camera);
        detector
    }

    pub fn new(params: FeatureParams, width_px: u32, height_px: u32) -> Self {
        let n = width_px as usize * height_px as usize;
        Self {
            params,
            width: width_px as usize,
            height: height_px as usize,
            blueness: vec![0.0; n],
            labels: vec![0; n],
            stack: Vec::with_capacity(n),
            pixels: Vec::with_capacity(n),
            points: Vec::with_capacity(n),
            hull: Vec::with_capacity(n),
            lens: None,
        }
    }

    /// Detects the block corners in a row-major RGB8 frame of the configured size.
    pub fn detect(&mut self, rgb: &[u8]) -> Result<Corners, NotDetected> {
        assert_eq!(rgb.len(), self.width * self.height * 3, "frame size");
        for (b, px) in self.blueness.iter_mut().zip(rgb.chunks_exact(3)) {
            *b = f32::from(px[2]) - 0.5 * (f32::from(px[0]) + f32::from(px[1]));
        }
        let (start, len) = self.largest_blob()?;
        if len < self.params.min_area_px as usize {
            return Err(NotDetected::TooSmall { area_px: len });
        }
        let label = self.labels[self.pixels[start] as usize];
        let (w, h) = (self.width, self.height);

        // Border, occluder and interior level in one pass over the blob.
        let mut interior_sum = 0.0;
        let mut interior_n = 0usize;
        self.points.clear();
        for &p in &self.pixels[start..start + len] {
            let (x, y) = (p as usize % w, p as usize / w);
            if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                return Err(NotDetected::CutByBorder);
            }
            let neighbours = [
                p as usize - 1,
                p as usize + 1,
                p as usize - w,
                p as usize + w,
            ];
            let mut boundary = false;
            for q in neighbours {
                if self.labels[q] != label {
                    boundary = true;
                    if rgb[q * 3..q * 3 + 3]
                        .iter()
                        .all(|&v| v < OCCLUDER_BLACK_LEVEL)
                    {
                        return Err(NotDetected::Occluded);
                    }
                }
            }
            if boundary {
                self.points
                    .push(Point2::new(x as f64 + 0.5, y as f64 + 0.5));
            } else {
                interior_sum += f64::from(self.blueness[p as usize]);
                interior_n += 1;
            }
        }
        if interior_n == 0 {
            return Err(NotDetected::BadShape);
        }
        let level = interior_sum / interior_n as f64;
        let soft_area: f64 = self.pixels[start..start + len]
            .iter()
            .map(|&p| (f64::from(self.blueness[p as usize]) / level).clamp(0.0, 1.0))
            .sum();

        let mut corners = self.coarse_corners()?;
        let mut worst_rms = 0.0;
        for _ in 0..REFINE_PASSES {
            let (refined, rms) = self.refine(&corners)?;
            corners = refined;
            worst_rms = rms;
        }
        if worst_rms > self.params.max_fit_rms_px {
            return Err(NotDetected::BadFit { rms_px: worst_rms });
        }
        let quad_area = polygon_area(&corners);
        if quad_area.is_nan()
            || quad_area <= 0.0
            || ((soft_area - quad_area) / quad_area).abs() > self.params.max_area_mismatch
        {
            return Err(NotDetected::BadShape);
        }
        let inside = |p: &Point2<f64>| p.x > 0.0 && p.y > 0.0 && p.x < w as f64 && p.y < h as f64;
        if !corners
            .iter()
            .all(|p| inside(p) && p.coords.iter().all(|v| v.is_finite()))
        {
            return Err(NotDetected::BadShape);
        }
        Ok(canonical_order(corners))
    }

    /// Labels 4-connected blobs of blue pixels; returns (start, len) of the largest in `pixels`.
    fn largest_blob(&mut self) -> Result<(usize, usize), NotDetected> {
        let (w, h) = (self.width, self.height);
        let threshold = self.params.min_blueness as f32;
        self.labels.fill(0);
        self.pixels.clear();
        let mut best: Option<(usize, usize)> = None;
        let mut next_label = 1u32;
        for seed in 0..w * h {
            if self.labels[seed] != 0 || self.blueness[seed] < threshold {
                continue;
            }
            let start = self.pixels.len();
            self.labels[seed] = next_label;
            self.stack.clear();
            self.stack.push(seed as u32);
            while let Some(p) = self.stack.pop() {
                self.pixels.push(p);
                let (x, y) = (p as usize % w, p as usize / w);
                let mut visit = |q: usize| {
                    if self.labels[q] == 0 && self.blueness[q] >= threshold {
                        self.labels[q] = next_label;
                        self.stack.push(q as u32);
                    }
                };
                if x > 0 {
                    visit(p as usize - 1);
                }
                if x + 1 < w {
                    visit(p as usize + 1);
                }
                if y > 0 {
                    visit(p as usize - w);
                }
                if y + 1 < h {
                    visit(p as usize + w);
                }
            }
            let len = self.pixels.len() - start;
            if best.is_none_or(|(_, l)| len > l) {
                best = Some((start, len));
            }
            next_label += 1;
        }
        best.ok_or(NotDetected::NoBlob)
    }

    /// Four coarse corners from the convex hull of the blob's boundary pixels.
    fn coarse_corners(&mut self) -> Result<[Point2<f64>; 4], NotDetected> {
        convex_hull(&mut self.points, &mut self.hull);
        let hull = &self.hull;
        if hull.len() < 4 {
            return Err(NotDetected::BadShape);
        }
        let centroid = Point2::from(
            hull.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / hull.len() as f64,
        );
        let farthest_from = |q: &Point2<f64>| {
            *hull
                .iter()
                .max_by(|a, b| (*a - q).norm_squared().total_cmp(&(*b - q).norm_squared()))
                .expect("hull is not empty")
        };
        let c0 = farthest_from(&centroid);
        let c2 = farthest_from(&c0);
        let axis = c2 - c0;
        let side = |p: &Point2<f64>| axis.x * (p.y - c0.y) - axis.y * (p.x - c0.x);
        let c1 = *hull
            .iter()
            .max_by(|a, b| side(a).total_cmp(&side(b)))
            .expect("hull is not empty");
        let c3 = *hull
            .iter()
            .min_by(|a, b| side(a).total_cmp(&side(b)))
            .expect("hull is not empty");
        let min_offset = MIN_CORNER_OFFSET_PX * axis.norm();
        if side(&c1) < min_offset || -side(&c3) < min_offset {
            return Err(NotDetected::BadShape);
        }
        Ok([c0, c1, c2, c3])
    }

    /// Blueness at a continuous image point (bilinear between pixel centres, 0 outside).
    fn sample(&self, p: &Point2<f64>) -> f64 {
        let (fx, fy) = (p.x - 0.5, p.y - 0.5);
        let (x0, y0) = (floor_i64(fx), floor_i64(fy));
        let (tx, ty) = (fx - x0 as f64, fy - y0 as f64);
        let (w, h) = (self.width as i64, self.height as i64);
        let at = |x: i64, y: i64| -> f64 {
            if x < 0 || y < 0 || x >= w || y >= h {
                0.0
            } else {
                f64::from(self.blueness[(y * w + x) as usize])
            }
        };
        let top = at(x0, y0) * (1.0 - tx) + at(x0 + 1, y0) * tx;
        let bottom = at(x0, y0 + 1) * (1.0 - tx) + at(x0 + 1, y0 + 1) * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// One refinement pass: sub-pixel edge points, line fits, new corners, worst edge RMS.
    fn refine(&self, corners: &[Point2<f64>; 4]) -> Result<([Point2<f64>; 4], f64), NotDetected> {
        let center = Point2::from(corners.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / 4.0);
        let mut lines = [Line {
            normal: Vector2::zeros(),
            offset: 0.0,
        }; 4];
        let mut worst_rms: f64 = 0.0;
        let steps = (2.0 * PROFILE_HALF_PX / PROFILE_STEP_PX).round() as usize;
        for k in 0..4 {
            let (a, b) = (corners[k], corners[(k + 1) % 4]);
            let len = (b - a).norm();
            if len < 4.0 {
                return Err(NotDetected::BadShape);
            }
            let t = (b - a) / len;
            let mut n = Vector2::new(-t.y, t.x);
            if n.dot(&(center - a)) < 0.0 {
                n = -n;
            }
            let mut fit = LineFit::default();
            let first = (len * EDGE_END_MARGIN).ceil();
            let last = len * (1.0 - EDGE_END_MARGIN);
            let mut along = first;
            while along <= last {
                let base = a + t * along;
                let inside_level = (0..3)
                    .map(|i| {
                        self.sample(&(base + n * (PROFILE_HALF_PX - PROFILE_STEP_PX * i as f64)))
                    })
                    .sum::<f64>()
                    / 3.0;
                along += 1.0;
                if inside_level < self.params.min_blueness {
                    continue;
                }
                // For a step from 0 (outside, s < s0) to 1 (inside): integral = HALF - s0.
                let mut integral = 0.0;
                for i in 0..=steps {
                    let s = -PROFILE_HALF_PX + PROFILE_STEP_PX * i as f64;
                    let c = (self.sample(&(base + n * s)) / inside_level).clamp(0.0, 1.0);
                    let weight = if i == 0 || i == steps { 0.5 } else { 1.0 };
                    integral += weight * c * PROFILE_STEP_PX;
                }
                let edge = base + n * (PROFILE_HALF_PX - integral);
                match &self.lens {
                    None => fit.add(edge),
                    Some(lens) => fit.add(lens.to_ideal(&edge).ok_or(NotDetected::BadShape)?),
                }
            }
            let (line, rms) = fit.line().ok_or(NotDetected::BadShape)?;
            worst_rms = worst_rms.max(rms);
            lines[k] = line;
        }
        let mut out = *corners;
        for k in 0..4 {
            // Corner k lies between edge k-1 (ending at k) and edge k (starting at k).
            let corner = lines[(k + 3) % 4]
                .intersect(&lines[k])
                .ok_or(NotDetected::BadShape)?;
            out[k] = match &self.lens {
                None => corner,
                Some(lens) => lens.from_ideal(&corner).ok_or(NotDetected::BadShape)?,
            };
        }
        Ok((out, worst_rms))
    }
}

/// Shoelace area (absolute) of a quadrilateral.
fn polygon_area(p: &[Point2<f64>; 4]) -> f64 {
    let mut twice = 0.0;
    for k in 0..4 {
        let (a, b) = (p[k], p[(k + 1) % 4]);
        twice += a.x * b.y - b.x * a.y;
    }
    (twice / 2.0).abs()
}

/// Clockwise on screen (y down), starting with the corner nearest the top-left direction.
fn canonical_order(p: [Point2<f64>; 4]) -> Corners {
    let c = Point2::from(p.iter().fold(Vector2::zeros(), |a, q| a + q.coords) / 4.0);
    let mut with_angle = p.map(|q| ((q.y - c.y).atan2(q.x - c.x), q));
    with_angle.sort_by(|a, b| a.0.total_cmp(&b.0));
    let top_left = -3.0 * std::f64::consts::FRAC_PI_4;
    let angular_distance = |a: f64| {
        let d = (a - top_left).rem_euclid(std::f64::consts::TAU);
        d.min(std::f64::consts::TAU - d)
    };
    let first = (0..4)
        .min_by(|&i, &j| {
            angular_distance(with_angle[i].0).total_cmp(&angular_distance(with_angle[j].0))
        })
        .unwrap_or(0);
    Corners(std::array::from_fn(|i| with_angle[(first + i) % 4].1))
}

/// Andrew's monotone chain; `points` is sorted in place, `hull` receives the hull (CCW).
fn convex_hull(points: &mut [Point2<f64>], hull: &mut Vec<Point2<f64>>) {
    hull.clear();
    points.sort_unstable_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    let cross = |o: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>| {
        (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
    };
    for p in points.iter() {
        while hull.len() >= 2 && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(*p);
    }
    let lower_len = hull.len() + 1;
    for p in points.iter().rev().skip(1) {
        while hull.len() >= lower_len
            && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0
        {
            hull.pop();
        }
        hull.push(*p);
    }
    hull.pop();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_of_a_square_grid_is_its_corners() {
        let mut pts: Vec<Point2<f64>> = (0..5)
            .flat_map(|i| (0..5).map(move |j| Point2::new(i as f64, j as f64)))
            .collect();
        let mut hull = Vec::new();
        convex_hull(&mut pts, &mut hull);
        assert_eq!(hull.len(), 4);
    }

    #[test]
    fn matching_recovers_a_cyclic_shift() {
        let a = Corners([
            Point2::new(0.0, 0.0),
            Point2::new(10.0, 0.0),
            Point2::new(10.0, 10.0),
            Point2::new(0.0, 10.0),
        ]);
        let shifted = Corners([a.0[2], a.0[3], a.0[0], a.0[1]]);
        assert_eq!(shifted.matched_to(&a), a);
    }

    #[test]
    fn canonical_order_starts_top_left_clockwise() {
        let c = canonical_order([
            Point2::new(10.0, 10.0),
            Point2::new(0.0, 0.0),
            Point2::new(0.0, 10.0),
            Point2::new(10.0, 0.0),
        ]);
        assert_eq!(c.0[0], Point2::new(0.0, 0.0));
        assert_eq!(c.0[1], Point2::new(10.0, 0.0));
        assert_eq!(c.0[2], Point2::new(10.0, 10.0));
        assert_eq!(c.0[3], Point2::new(0.0, 10.0));
    }
}
