//! Deterministic software renderer of the servoing scene (DESIGN.md "Camera and scene").
//!
//! The robot hangs from the ceiling of a textured room; the target plane (the room's floor) lies
//! `target_distance_mm` beyond the tip of the straight robot and carries the blue square block
//! whose top-face corners are the IBVS features, plus grey-ish props that cast shadows. One ray
//! per pixel centre; pixels whose surface or shadow state differs from a neighbour's are
//! re-rendered with an n x n supersampling grid (anti-aliasing where it matters, at edges).
//! Blue is reserved for the block: every other albedo satisfies `B <= (R + G) / 2`.

use nalgebra::{Isometry3, Point2, Rotation3, Vector2, Vector3};

use crate::core::camera::PinholeCamera;
use crate::core::lens::LensCamera;

pub mod appearance;
pub mod chessboard;
mod scene;
mod texture;

pub use self::scene::{Prop, Scene, SceneParams};

use self::scene::{FrameCull, Rect, SHADOW_BIT};

/// The light of one frame (position, diffuse intensity, ambient level).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    pub position_mm: Vector3<f64>,
    pub intensity: f64,
    pub ambient: f64,
}

/// Lights switched to another level within an inclusive iteration range: the light alternates
/// every `period_iterations / 2` iterations, starting switched (Scenario 3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightSwitch {
    pub from_iteration: u32,
    pub to_iteration: u32,
    /// Full on/off cycle in iterations (>= 2).
    pub period_iterations: u32,
    /// Point-light intensity and ambient level while switched.
    pub intensity: f64,
    pub ambient: f64,
}

/// The light at `iteration` (1-based) under a schedule of light switches (Scenario 3): inside a
/// change's range the light is switched for the first half of each period and normal for the
/// second; the first change whose range contains the iteration wins.
pub fn light_at(base: &Light, changes: &[LightSwitch], iteration: u32) -> Light {
    for c in changes {
        if (c.from_iteration..=c.to_iteration).contains(&iteration) {
            let phase = (iteration - c.from_iteration) % c.period_iterations;
            if phase < c.period_iterations / 2 {
                return Light {
                    intensity: c.intensity,
                    ambient: c.ambient,
                    ..*base
                };
            }
            return *base;
        }
    }
    *base
}

/// A black image-space rectangle (pixels, top-left origin).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Occluder {
    pub x_px: u32,
    pub y_px: u32,
    pub width_px: u32,
    pub height_px: u32,
}

/// Where the ray of each pixel goes.
#[derive(Debug, Clone)]
enum Rays {
    /// An ideal pinhole: rays step linearly across the image.
    Pinhole,
    /// A lens: each pixel centre's undistorted normalised ray (None outside the lens's model),
    /// computed once; other sample points are unprojected as they come.
    Lens(Vec<Option<Vector2<f64>>>),
}

/// Surface id of a pixel whose ray the lens model cannot give (rendered black).
const OUTSIDE_LENS: u16 = SHADOW_BIT - 1;

/// Renders RGB8 frames of a scene through a camera; owns its scratch buffers, so rendering
/// allocates nothing after construction.
#[derive(Debug, Clone)]
pub struct Renderer {
    scene: Scene,
    camera: LensCamera,
    /// The camera's ideal pinhole: culling works in its image.
    ideal: PinholeCamera,
    rays: Rays,
    ids: Vec<u16>,
    cull: FrameCull,
}

impl Renderer {
    /// The renderer of `scene` through `camera`; each pixel's ray is traced through its lens
    /// (unproject), an ideal pinhole's by linear steps.
    pub fn new(scene: Scene, camera: LensCamera) -> Self {
        let ids = vec![0; camera.pixel_count()];
        let n = scene.boxes.len();
        let cull = FrameCull {
            screen: Vec::with_capacity(n),
            floor_shadow: Vec::with_capacity(n),
            floor_shadow_any: Rect::EMPTY,
        };
        let rays = if camera.is_ideal_pinhole() {
            Rays::Pinhole
        } else {
            let w = camera.width_px as usize;
            Rays::Lens(
                (0..camera.pixel_count())
                    .map(|i| {
                        let centre = Point2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                        camera.unproject(&centre)
                    })
                    .collect(),
            )
        };
        Self {
            scene,
            ideal: camera.ideal(),
            camera,
            rays,
            ids,
            cull,
        }
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn camera(&self) -> &LensCamera {
        &self.camera
    }

    /// Bytes of one RGB8 frame.
    pub fn frame_len(&self) -> usize {
        self.camera.pixel_count() * 3
    }

    /// Renders the view of a camera at `camera_pose` (camera-to-base) into `rgb`
    /// (row-major RGB8, `frame_len()` bytes).
    pub fn render(&mut self, camera_pose: &Isometry3<f64>, light: &Light, rgb: &mut [u8]) {
        assert_eq!(rgb.len(), self.frame_len(), "frame buffer size");
        let (w, h) = (
            self.camera.width_px as usize,
            self.camera.height_px as usize,
        );
        let origin = camera_pose.translation.vector;
        let rot = camera_pose.rotation.to_rotation_matrix();
        self.scene
            .cull(&self.ideal, camera_pose, light, &mut self.cull);
        // Through an ideal pinhole ray directions step linearly across the image:
        // d(x, y) = R [(x - cx)/f, (y - cy)/f, 1].
        let step_x = rot * Vector3::new(1.0 / self.ideal.f_px, 0.0, 0.0);
        for row in 0..h {
            let row_start = rot * self.ideal.ray_direction(0.5, row as f64 + 0.5);
            let row_boxes = self.cull.row_mask(row as f64, row as f64 + 1.0);
            for col in 0..w {
                let i = row * w + col;
                let (ray, sample, boxes) = match &self.rays {
                    Rays::Pinhole => (
                        row_start + step_x * col as f64,
                        (col as f64 + 0.5, row as f64 + 0.5),
                        row_boxes,
                    ),
                    Rays::Lens(table) => match table[i] {
                        Some(n) => self.lens_ray(&rot, n),
                        None => {
                            self.ids[i] = OUTSIDE_LENS;
                            write_rgb(&mut rgb[i * 3..], [0.0; 3]);
                            continue;
                        }
                    },
                };
                let (id, c) = self
                    .scene
                    .shade(&origin, &ray, sample, boxes, light, &self.cull);
                self.ids[i] = id;
                write_rgb(&mut rgb[i * 3..], c);
            }
        }
        self.supersample_edges(&origin, &rot, light, rgb);
    }

    /// Re-renders every pixel whose surface (or shadow state) differs from a 4-neighbour's with
    /// an n x n grid of rays.
    fn supersample_edges(
        &self,
        origin: &Vector3<f64>,
        rot: &Rotation3<f64>,
        light: &Light,
        rgb: &mut [u8],
    ) {
        let (w, h) = (
            self.camera.width_px as usize,
            self.camera.height_px as usize,
        );
        let n = self.scene.edge_supersampling.max(1) as usize;
        if n == 1 {
            return;
        }
        let inv_n = 1.0 / n as f64;
        for row in 0..h {
            let row_boxes = self.cull.row_mask(row as f64, row as f64 + 1.0);
            for col in 0..w {
                let id = self.ids[row * w + col];
                let edge = (col + 1 < w && self.ids[row * w + col + 1] != id)
                    || (row + 1 < h && self.ids[(row + 1) * w + col] != id)
                    || (col > 0 && self.ids[row * w + col - 1] != id)
                    || (row > 0 && self.ids[(row - 1) * w + col] != id);
                if !edge {
                    continue;
                }
                let mut acc = [0.0; 3];
                for sy in 0..n {
                    for sx in 0..n {
                        let x = col as f64 + (sx as f64 + 0.5) * inv_n;
                        let y = row as f64 + (sy as f64 + 0.5) * inv_n;
                        let traced = match self.rays {
                            Rays::Pinhole => {
                                Some((rot * self.ideal.ray_direction(x, y), (x, y), row_boxes))
                            }
                            // Started at the pixel centre's ray (outside the lens model:
                            // at the distorted point itself).
                            Rays::Lens(ref table) => {
                                let near = table[row * w + col];
                                let p = Point2::new(x, y);
                                match near {
                                    Some(n) => self.camera.unproject_near(&p, n),
                                    None => self.camera.unproject(&p),
                                }
                                .map(|n| self.lens_ray(rot, n))
                            }
                        };
                        // A sample outside the lens's model adds black.
                        let Some((ray, sample, boxes)) = traced else {
                            continue;
                        };
                        let (_, c) = self
                            .scene
                            .shade(origin, &ray, sample, boxes, light, &self.cull);
                        for k in 0..3 {
                            acc[k] += to_display(c[k]);
                        }
                    }
                }
                let px = &mut rgb[(row * w + col) * 3..(row * w + col) * 3 + 3];
                for k in 0..3 {
                    px[k] = (acc[k] * inv_n * inv_n + 0.5) as u8;
                }
            }
        }
    }

    /// The world ray of the undistorted normalised point `n`, where it meets the ideal
    /// pinhole's image (culling's coordinates) and the boxes whose image holds that row.
    fn lens_ray(&self, rot: &Rotation3<f64>, n: Vector2<f64>) -> (Vector3<f64>, (f64, f64), u32) {
        let p = &self.ideal;
        let sample = (p.cx_px + p.f_px * n.x, p.cy_px + p.f_px * n.y);
        let boxes = self.cull.row_mask(sample.1, sample.1);
        (rot * Vector3::new(n.x, n.y, 1.0), sample, boxes)
    }
}

/// Linear shaded value (1.0 = white) to an 8-bit level, clamped.
fn to_display(v: f64) -> f64 {
    (v * 255.0).clamp(0.0, 255.0)
}

fn write_rgb(px: &mut [u8], c: [f64; 3]) {
    for k in 0..3 {
        // to_display is in [0, 255]: adding 0.5 and truncating rounds.
        px[k] = (to_display(c[k]) + 0.5) as u8;
    }
}

/// Blacks out the occluders (clipped to the image).
pub fn apply_occluders(camera: &LensCamera, rgb: &mut [u8], occluders: &[Occluder]) {
    let (w, h) = (camera.width_px, camera.height_px);
    for o in occluders {
        let x1 = o.x_px.saturating_add(o.width_px).min(w);
        let y1 = o.y_px.saturating_add(o.height_px).min(h);
        let x0 = o.x_px.min(x1);
        for row in o.y_px.min(h)..y1 {
            let start = (row * w + x0) as usize * 3;
            let end = (row * w + x1) as usize * 3;
            rgb[start..end].fill(0);
        }
    }
}

/// Adds camera sensor noise: zero-mean, standard deviation `sigma_dn` (digital numbers, 0..255)
/// per channel, clamped to 0..=255. Each value uses the Irwin-Hall sum of four 16-bit uniforms
/// from one 64-bit draw, `(u1 + u2 + u3 + u4 - 2) * sqrt(3)`, a close and cheap normal
/// approximation (tails end at 3.5 sigma).
pub fn add_sensor_noise(rgb: &mut [u8], sigma_dn: f64, rng: &mut impl rand::RngCore) {
    if sigma_dn <= 0.0 {
        return;
    }
    let scale = sigma_dn * 3f64.sqrt() / 65536.0;
    for v in rgb.iter_mut() {
        let bits = rng.next_u64();
        let sum: u64 = (0..4).map(|k| (bits >> (16 * k)) & 0xffff).sum();
        let n = (sum as f64 - 2.0 * 65535.0) * scale;
        *v = (f64::from(*v) + n).round().clamp(0.0, 255.0) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::kinematics::{Tdcr, TendonMm};

    fn setup() -> (Renderer, Tdcr, Light) {
        use crate::testutil;
        (testutil::renderer(), testutil::robot(), testutil::light())
    }

    #[test]
    fn rendering_is_deterministic() {
        let (mut r, robot, light) = setup();
        let pose = robot.camera_pose(&TendonMm::new(1.3, -0.7));
        let mut a = vec![0; r.frame_len()];
        let mut b = vec![1; r.frame_len()];
        r.render(&pose, &light, &mut a);
        r.render(&pose, &light, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn only_the_block_is_blue() {
        // Far views never contain the block; no pixel there may look blue to the detector.
        let (mut r, robot, light) = setup();
        let mut rgb = vec![0; r.frame_len()];
        for q in [(-10.0, 9.0), (10.0, -8.0), (13.0, 0.0), (0.0, -13.5)] {
            r.render(
                &robot.camera_pose(&TendonMm::new(q.0, q.1)),
                &light,
                &mut rgb,
            );
            let max_blueness = rgb
                .chunks(3)
                .map(|p| f64::from(p[2]) - 0.5 * (f64::from(p[0]) + f64::from(p[1])))
                .fold(f64::MIN, f64::max);
            assert!(max_blueness < 8.0, "q {q:?}: blueness {max_blueness}");
        }
    }

    #[test]
    fn every_bent_view_sees_content() {
        // |q| <= 15 mm: no view may be flat (the room surrounds the robot).
        let (mut r, robot, light) = setup();
        let mut rgb = vec![0; r.frame_len()];
        for q in [(15.0, 0.0), (-10.6, 10.6), (0.0, -15.0), (-10.0, 9.0)] {
            r.render(
                &robot.camera_pose(&TendonMm::new(q.0, q.1)),
                &light,
                &mut rgb,
            );
            let mean = rgb.iter().map(|&v| f64::from(v)).sum::<f64>() / rgb.len() as f64;
            let var = rgb
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / rgb.len() as f64;
            assert!(var.sqrt() > 10.0, "q {q:?}: contrast {}", var.sqrt());
        }
    }

    #[test]
    fn occluders_black_out_their_rectangle() {
        let (mut r, robot, light) = setup();
        let mut rgb = vec![0; r.frame_len()];
        r.render(&robot.camera_pose(&TendonMm::zeros()), &light, &mut rgb);
        let cam = *r.camera();
        let o = Occluder {
            x_px: 200,
            y_px: 10,
            width_px: 40,
            height_px: 5,
        };
        apply_occluders(&cam, &mut rgb, &[o]);
        let w = cam.width_px as usize;
        for row in 0..cam.height_px as usize {
            for col in 0..w {
                let inside = (200..224).contains(&col) && (10..15).contains(&row);
                let px = &rgb[(row * w + col) * 3..(row * w + col) * 3 + 3];
                if inside {
                    assert_eq!(px, [0, 0, 0]);
                } else {
                    assert_ne!(px, [0, 0, 0], "pixel ({col}, {row})");
                }
            }
        }
        // Rectangles that reach past u32 or start outside the image are clipped, never a panic.
        let before = rgb.clone();
        let huge = Occluder {
            x_px: u32::MAX - 1,
            y_px: 3,
            width_px: u32::MAX,
            height_px: u32::MAX,
        };
        apply_occluders(&cam, &mut rgb, &[huge]);
        assert_eq!(rgb, before, "starts right of the image: nothing");
        let corner = Occluder {
            x_px: 220,
            y_px: 220,
            width_px: u32::MAX,
            height_px: u32::MAX,
        };
        apply_occluders(&cam, &mut rgb, &[corner]);
        assert_eq!(&rgb[(223 * w + 223) * 3..], [0, 0, 0]);
    }

    #[test]
    fn shadows_follow_the_light() {
        let (mut r, robot, light) = setup();
        let pose = robot.camera_pose(&TendonMm::zeros());
        let mut a = vec![0; r.frame_len()];
        let mut b = vec![0; r.frame_len()];
        r.render(&pose, &light, &mut a);
        let moved = Light {
            position_mm: light.position_mm + Vector3::new(-300.0, 250.0, 100.0),
            ..light
        };
        r.render(&pose, &moved, &mut b);
        assert_ne!(a, b);
        let off = Light {
            intensity: 0.0,
            ..light
        };
        r.render(&pose, &off, &mut b);
        let mean = |v: &[u8]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
        assert!(mean(&b) < 0.6 * mean(&a), "light off must darken the frame");
    }

    #[test]
    fn light_schedule_switches_for_half_of_each_period() {
        let base = Light {
            position_mm: Vector3::new(0.0, 0.0, 100.0),
            intensity: 0.8,
            ambient: 0.35,
        };
        let off = LightSwitch {
            from_iteration: 10,
            to_iteration: 17,
            period_iterations: 4,
            intensity: 0.0,
            ambient: 0.1,
        };
        let switched: Vec<bool> = (8..=19)
            .map(|k| light_at(&base, &[off], k).intensity == 0.0)
            .collect();
        let expect = [
            false, false, true, true, false, false, true, true, false, false, false, false,
        ];
        assert_eq!(switched, expect);
        assert_eq!(light_at(&base, &[off], 10).ambient, 0.1);
        assert_eq!(light_at(&base, &[off], 10).position_mm, base.position_mm);
    }

    #[test]
    fn sensor_noise_has_the_configured_spread() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut rgb = vec![128u8; 200_000];
        add_sensor_noise(&mut rgb, 3.0, &mut rng);
        let n = rgb.len() as f64;
        let mean = rgb.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = rgb
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!((mean - 128.0).abs() < 0.05, "mean {mean}");
        // Rounding to integers adds 1/12 to the variance.
        assert!((var - 9.0 - 1.0 / 12.0).abs() < 0.3, "var {var}");
        let mut clean = vec![7u8; 16];
        add_sensor_noise(&mut clean, 0.0, &mut rng);
        assert_eq!(clean, vec![7u8; 16]);
    }
}
