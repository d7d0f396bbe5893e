//! Calibration views: a planar chessboard seen through a lens, with the ground truth a
//! calibration is checked against (`hvs render --chessboard`, the reference of
//! `hvs camera calibrate`'s tests).
//!
//! The board frame has x along a row of inner corners, y along a column, z into the board; the
//! inner corner (i, j) is at `(i s, j s, 0)` (OpenCV's object points). Around the squares lies a
//! white margin one square wide (detectors need it), beyond it a grey background. Each pixel's
//! corners are unprojected through the lens and intersected with the board's plane; a pixel whose
//! corners all fall in one square takes its level, one across an edge is supersampled with the
//! board coordinates interpolated between its corners.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};

use crate::core::lens::LensCamera;

/// Grey levels (linear, 0..1) of the printed board and the room behind it.
const BLACK: f64 = 0.08;
const WHITE: f64 = 0.92;
const BACKGROUND: f64 = 0.45;
/// Sub-samples per side of a pixel that straddles an edge of the board.
const EDGE_SAMPLES: usize = 4;

/// A chessboard of `cols x rows` inner corners and `square_mm` squares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chessboard {
    pub cols: u32,
    pub rows: u32,
    pub square_mm: f64,
}

/// Where a board point lies: in square (col, row) (-1 and cols / rows are the outer ones), in
/// the white margin, or off the board.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cell {
    Square(i64, i64),
    Margin,
    Off,
}

impl Chessboard {
    /// The inner corners in the board frame (mm), row after row (OpenCV's object points).
    pub fn corners_mm(&self) -> Vec<Point3<f64>> {
        (0..self.rows)
            .flat_map(|j| {
                (0..self.cols).map(move |i| {
                    Point3::new(
                        f64::from(i) * self.square_mm,
                        f64::from(j) * self.square_mm,
                        0.0,
                    )
                })
            })
            .collect()
    }

    /// The board's outline (its margin's outer corners) in the board frame (mm).
    pub fn outline_mm(&self) -> [Point3<f64>; 4] {
        let s = self.square_mm;
        let (x0, y0) = (-2.0 * s, -2.0 * s);
        let (x1, y1) = (f64::from(self.cols + 1) * s, f64::from(self.rows + 1) * s);
        [
            Point3::new(x0, y0, 0.0),
            Point3::new(x1, y0, 0.0),
            Point3::new(x1, y1, 0.0),
            Point3::new(x0, y1, 0.0),
        ]
    }

    fn cell(&self, b: Vector2<f64>) -> Cell {
        let (i, j) = (
            (b.x / self.square_mm).floor(),
            (b.y / self.square_mm).floor(),
        );
        let (cols, rows) = (f64::from(self.cols), f64::from(self.rows));
        if !(i.is_finite() && j.is_finite()) {
            return Cell::Off;
        }
        if (-1.0..=cols - 1.0).contains(&i) && (-1.0..=rows - 1.0).contains(&j) {
            Cell::Square(i as i64, j as i64)
        } else if (-2.0..=cols).contains(&i) && (-2.0..=rows).contains(&j) {
            Cell::Margin
        } else {
            Cell::Off
        }
    }

    /// The board's level at a cell; the square left of and above the first inner corner is
    /// black.
    fn level(cell: Cell) -> f64 {
        match cell {
            Cell::Square(i, j) if (i + j).rem_euclid(2) == 0 => BLACK,
            Cell::Square(..) | Cell::Margin => WHITE,
            Cell::Off => BACKGROUND,
        }
    }
}

/// Where the ray through pixel point `p` meets the board at `pose` (board-to-camera), in board
/// coordinates; `near` starts the lens's inverse. None outside the lens model or off the plane's
/// front.
fn board_point(
    camera: &LensCamera,
    pose: &Isometry3<f64>,
    p: &Point2<f64>,
    near: Option<Vector2<f64>>,
) -> Option<(Vector2<f64>, Vector2<f64>)> {
    let n = match near {
        Some(n) => camera.unproject_near(p, n)?,
        None => camera.unproject(p)?,
    };
    let ray = Vector3::new(n.x, n.y, 1.0);
    let normal = pose.rotation * Vector3::z();
    let t = pose.translation.vector;
    let s = normal.dot(&t) / normal.dot(&ray);
    if !(s.is_finite() && s > 0.0) {
        return None;
    }
    let b = pose.inverse_transform_point(&Point3::from(ray * s));
    Some((Vector2::new(b.x, b.y), n))
}

/// Renders the board at `pose` (board-to-camera, mm) through `camera` into `gray` (one byte per
/// pixel, row-major, `width_px x height_px`).
pub fn render(board: &Chessboard, camera: &LensCamera, pose: &Isometry3<f64>, gray: &mut [u8]) {
    let (w, h) = (camera.width_px as usize, camera.height_px as usize);
    assert_eq!(gray.len(), w * h, "image buffer size");
    // Board coordinates of the pixel corners of the row above and below (None: no ray there).
    let corner_row = |gy: usize, out: &mut Vec<Option<Vector2<f64>>>| {
        out.clear();
        let mut near = None;
        for gx in 0..=w {
            let hit = board_point(camera, pose, &Point2::new(gx as f64, gy as f64), near);
            near = hit.map(|(_, n)| n);
            out.push(hit.map(|(b, _)| b));
        }
    };
    let (mut above, mut below) = (Vec::with_capacity(w + 1), Vec::with_capacity(w + 1));
    corner_row(0, &mut above);
    for row in 0..h {
        corner_row(row + 1, &mut below);
        for col in 0..w {
            let quad = [above[col], above[col + 1], below[col], below[col + 1]];
            gray[row * w + col] = to_byte(pixel_level(board, quad));
        }
        std::mem::swap(&mut above, &mut below);
    }
}

/// The mean level over a pixel whose corners are at `quad` (top-left, top-right, bottom-left,
/// bottom-right) on the board.
fn pixel_level(board: &Chessboard, quad: [Option<Vector2<f64>>; 4]) -> f64 {
    let [Some(a), Some(b), Some(c), Some(d)] = quad else {
        return BACKGROUND;
    };
    let cells = [a, b, c, d].map(|p| board.cell(p));
    if cells.iter().all(|&k| k == cells[0]) && cells[0] != Cell::Margin {
        return Chessboard::level(cells[0]);
    }
    let n = EDGE_SAMPLES;
    let mut sum = 0.0;
    for sy in 0..n {
        let v = (sy as f64 + 0.5) / n as f64;
        for sx in 0..n {
            let u = (sx as f64 + 0.5) / n as f64;
            let p = a * ((1.0 - u) * (1.0 - v))
                + b * (u * (1.0 - v))
                + c * ((1.0 - u) * v)
                + d * (u * v);
            sum += Chessboard::level(board.cell(p));
        }
    }
    sum / (n * n) as f64
}

fn to_byte(level: f64) -> u8 {
    (level * 255.0).round().clamp(0.0, 255.0) as u8
}

/// Gaussian blur of a grey image (separable, truncated at 3 sigma, edges clamped), in place;
/// `scratch` holds one copy of the image.
pub fn gaussian_blur(gray: &mut [u8], width_px: usize, sigma_px: f64, scratch: &mut Vec<f32>) {
    super::appearance::blur(gray, width_px, 1, sigma_px, scratch);
}

/// How the views of a calibration set are drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewSpread {
    /// The board's width as a fraction of the image's, lowest and highest.
    pub board_fraction: [f64; 2],
    /// Largest tilt about the board's x and y axes, and turn about its normal (degrees).
    pub max_tilt_deg: f64,
    pub max_turn_deg: f64,
    /// Every inner corner this far inside the image (a fraction of its smaller side).
    pub margin_fraction: f64,
}

/// `count` seeded board poses (board-to-camera) spread over the image, each with the whole board
/// in view, its centre `fx board_width / (fraction width)` from the camera along the ray through
/// a uniformly drawn pixel; None when no such pose is found (a board too large for the image).
pub fn view_poses(
    board: &Chessboard,
    camera: &LensCamera,
    spread: &ViewSpread,
    count: usize,
    seed: u64,
) -> Option<Vec<Isometry3<f64>>> {
    const TRIES_PER_VIEW: usize = 2000;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    let margin = spread.margin_fraction * w.min(h);
    let corners = board.corners_mm();
    let outline = board.outline_mm();
    let board_w = f64::from(board.cols + 3) * board.square_mm;
    let centre = Vector3::new(
        f64::from(board.cols - 1) * board.square_mm / 2.0,
        f64::from(board.rows - 1) * board.square_mm / 2.0,
        0.0,
    );
    let mut poses = Vec::with_capacity(count);
    while poses.len() < count {
        let mut found = None;
        for _ in 0..TRIES_PER_VIEW {
            let fraction = rng.gen_range(spread.board_fraction[0]..=spread.board_fraction[1]);
            let depth = camera.intrinsics.fx_px * board_w / (fraction * w);
            let aim = Point2::new(rng.gen_range(0.0..w), rng.gen_range(0.0..h));
            let Some(n) = camera.unproject(&aim) else {
                continue;
            };
            let tilt = spread.max_tilt_deg.to_radians();
            let turn = spread.max_turn_deg.to_radians();
            // The board faces the camera along its ray, then tilts: a board tilted from the
            // optical axis instead is seen edge-on at the image's edge (55 degrees out).
            let ray = Vector3::new(n.x, n.y, 1.0);
            let facing = UnitQuaternion::rotation_between(&Vector3::z(), &ray)?;
            let rotation = facing
                * UnitQuaternion::from_euler_angles(
                    rng.gen_range(-tilt..=tilt),
                    rng.gen_range(-tilt..=tilt),
                    rng.gen_range(-turn..=turn),
                );
            let at = ray.normalize() * depth;
            let pose = Isometry3::from_parts(Translation3::from(at - rotation * centre), rotation);
            let inside = |p: &Point3<f64>, m: f64| {
                let c = pose.transform_point(p);
                camera.project(&c).is_some_and(|px| {
                    px.x >= m
                        && px.y >= m
                        && px.x <= w - m
                        && px.y <= h - m
                        && camera.unproject(&px).is_some()
                })
            };
            if corners.iter().all(|p| inside(p, margin)) && outline.iter().all(|p| inside(p, 0.0)) {
                found = Some(pose);
                break;
            }
        }
        poses.push(found?);
    }
    Some(poses)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::lens::{Distortion, Intrinsics};

    fn lens() -> LensCamera {
        LensCamera {
            width_px: 320,
            height_px: 240,
            intrinsics: Intrinsics::from_opencv(160.0, 160.5, 159.5, 119.5),
            distortion: Distortion::PlumbBob([-0.3, 0.08, 0.0, 0.0, -0.006]),
        }
    }

    const BOARD: Chessboard = Chessboard {
        cols: 7,
        rows: 5,
        square_mm: 20.0,
    };

    #[test]
    fn the_squares_alternate_and_the_margin_is_white() {
        let s = BOARD.square_mm;
        let at = |x: f64, y: f64| Chessboard::level(BOARD.cell(Vector2::new(x * s, y * s)));
        assert_eq!(at(-0.5, -0.5), BLACK);
        assert_eq!(at(0.5, -0.5), WHITE);
        assert_eq!(at(0.5, 0.5), BLACK);
        assert_eq!(at(-1.5, 2.0), WHITE, "margin");
        assert_eq!(at(-2.5, 2.0), BACKGROUND);
        assert_eq!(BOARD.corners_mm().len(), 35);
        assert_eq!(BOARD.corners_mm()[8], Point3::new(20.0, 20.0, 0.0));
    }

    #[test]
    fn a_rendered_corner_sits_where_the_lens_projects_it() {
        let cam = lens();
        let spread = ViewSpread {
            board_fraction: [0.5, 0.6],
            max_tilt_deg: 30.0,
            max_turn_deg: 15.0,
            margin_fraction: 0.05,
        };
        let poses = view_poses(&BOARD, &cam, &spread, 3, 7).expect("poses");
        let mut gray = vec![0u8; cam.pixel_count()];
        for pose in &poses {
            render(&BOARD, &cam, pose, &mut gray);
            // Around each inner corner the four squares alternate: the pixels a few pixels
            // diagonally away from the projected corner are dark, light, dark, light.
            for p in BOARD.corners_mm() {
                let c = cam.project(&pose.transform_point(&p)).unwrap();
                let level = |dx: f64, dy: f64| {
                    let q = pose
                        .transform_point(&(p + Vector3::new(dx, dy, 0.0) * 0.3 * BOARD.square_mm));
                    let px = cam.project(&q).unwrap();
                    gray[px.y as usize * 320 + px.x as usize]
                };
                let (pp, mm) = (i32::from(level(1.0, 1.0)), i32::from(level(-1.0, -1.0)));
                let (pm, mp) = (i32::from(level(1.0, -1.0)), i32::from(level(-1.0, 1.0)));
                assert!(
                    (pp - mm).abs() < 40 && (pm - mp).abs() < 40,
                    "corner at {c}"
                );
                assert!((pp - pm).abs() > 120, "corner at {c}: {pp} {pm}");
            }
        }
        // The same seed draws the same views.
        assert_eq!(view_poses(&BOARD, &cam, &spread, 3, 7).unwrap(), poses);
    }

    #[test]
    fn blur_keeps_a_flat_image_and_spreads_an_edge() {
        let mut scratch = Vec::new();
        let mut flat = vec![100u8; 64];
        gaussian_blur(&mut flat, 8, 1.0, &mut scratch);
        assert!(flat.iter().all(|&v| v == 100));
        let mut edge: Vec<u8> = (0..64).map(|i| if i % 8 < 4 { 0 } else { 200 }).collect();
        gaussian_blur(&mut edge, 8, 1.0, &mut scratch);
        assert!(
            edge[3] > 0 && edge[3] < 100 && edge[4] > 100 && edge[4] < 200,
            "{:?}",
            &edge[..8]
        );
    }
}
