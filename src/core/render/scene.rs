//! The world of the renderer: the room, the target plane with the blue block and the props
//! (base frame, mm), ray/box intersection and per-frame culling.

use nalgebra::{Isometry3, Point3, Vector3};

use super::texture::{floor_texture, wall_texture, Noise};
use super::Light;
use crate::core::camera::PinholeCamera;

/// Albedo of the block's top face (the feature surface).
pub(super) const BLOCK_TOP_ALBEDO: [f64; 3] = [0.16, 0.27, 0.82];
/// Albedo of the block's sides (neutral, so only the top face segments as blue).
pub(super) const BLOCK_SIDE_ALBEDO: [f64; 3] = [0.45, 0.45, 0.45];
/// Offset along a shadow ray that keeps it off its own surface (mm).
pub(super) const SHADOW_EPS_MM: f64 = 1e-6;
/// Marks a shadowed sample in the surface id.
pub(super) const SHADOW_BIT: u16 = 0x8000;

/// Room faces (ids 0..6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum RoomFace {
    WallNegX = 0,
    WallPosX = 1,
    WallNegY = 2,
    WallPosY = 3,
    Ceiling = 4,
    Floor = 5,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Material {
    Block,
    Prop([f64; 3]),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct SceneBox {
    pub(super) min: Vector3<f64>,
    pub(super) max: Vector3<f64>,
    pub(super) material: Material,
}

/// Margin of the culling rectangles (px or mm), far above rounding error.
pub(super) const CULL_PAD: f64 = 1e-3;

/// Axis-aligned rectangle used for culling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Rect {
    pub(super) min: (f64, f64),
    pub(super) max: (f64, f64),
}

impl Rect {
    pub(super) const EMPTY: Rect = Rect {
        min: (f64::INFINITY, f64::INFINITY),
        max: (f64::NEG_INFINITY, f64::NEG_INFINITY),
    };
    const EVERYWHERE: Rect = Rect {
        min: (f64::NEG_INFINITY, f64::NEG_INFINITY),
        max: (f64::INFINITY, f64::INFINITY),
    };

    pub(super) fn grow(&mut self, x: f64, y: f64) {
        self.min = (self.min.0.min(x), self.min.1.min(y));
        self.max = (self.max.0.max(x), self.max.1.max(y));
    }

    pub(super) fn padded(self, pad: f64) -> Rect {
        Rect {
            min: (self.min.0 - pad, self.min.1 - pad),
            max: (self.max.0 + pad, self.max.1 + pad),
        }
    }

    #[inline]
    pub(super) fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.min.0 && x <= self.max.0 && y >= self.min.1 && y <= self.max.1
    }
}

/// Exact per-frame culling: a box can only be hit by rays through its projected image
/// rectangle, and can only shadow floor points inside its shadow's rectangle on the floor
/// (the convex hull of its corners projected from the light). Boxes reaching behind the camera
/// or above the light are never culled.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct FrameCull {
    pub(super) screen: Vec<Rect>,
    pub(super) floor_shadow: Vec<Rect>,
    /// Union of `floor_shadow`.
    pub(super) floor_shadow_any: Rect,
}

impl FrameCull {
    /// Bit i set when box i's image rectangle overlaps image rows [y0, y1].
    pub(super) fn row_mask(&self, y0: f64, y1: f64) -> u32 {
        self.screen
            .iter()
            .enumerate()
            .filter(|(_, r)| r.max.1 >= y0 && r.min.1 <= y1)
            .fold(0, |m, (i, _)| m | (1 << i))
    }
}

/// Geometry and textures of the world (base frame, mm).
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub(super) floor_z_mm: f64,
    pub(super) room_half_mm: f64,
    pub(super) boxes: Vec<SceneBox>,
    pub(super) noise: Noise,
    pub(super) edge_supersampling: u32,
    pub(super) block_size_mm: f64,
    pub(super) block_top_z_mm: f64,
    /// Smallest z of any box (the top of the tallest one).
    pub(super) boxes_top_z_mm: f64,
}

/// The geometry of the scene (DESIGN.md "Camera and scene").
#[derive(Debug, Clone, PartialEq)]
pub struct SceneParams {
    /// Distance of the target plane beyond the tip of the straight robot.
    pub target_distance_mm: f64,
    /// Edge and height of the blue square block (its top-face corners are the IBVS features).
    pub block_size_mm: f64,
    pub block_height_mm: f64,
    /// Walls stand this far from the robot axis; the ceiling is at the robot base.
    pub room_half_width_mm: f64,
    /// Seed of the procedural textures.
    pub texture_seed: u64,
    /// Supersampling grid (n x n rays) on pixels that straddle an edge.
    pub edge_supersampling: u32,
    /// Grey boxes on the target plane.
    pub props: Vec<Prop>,
}

/// An axis-aligned box standing on the target plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prop {
    pub center_mm: [f64; 2],
    pub size_mm: [f64; 3],
    /// Albedo, each channel 0..1 (blue may not dominate: blue is reserved for the block).
    pub color: [f64; 3],
}

impl Scene {
    /// Builds the scene for a robot of backbone length `robot_length_mm`.
    pub fn new(cfg: &SceneParams, robot_length_mm: f64) -> Self {
        let floor_z_mm = robot_length_mm + cfg.target_distance_mm;
        let half = cfg.block_size_mm / 2.0;
        let block_top_z_mm = floor_z_mm - cfg.block_height_mm;
        let mut boxes = vec![SceneBox {
            min: Vector3::new(-half, -half, block_top_z_mm),
            max: Vector3::new(half, half, floor_z_mm),
            material: Material::Block,
        }];
        boxes.extend(cfg.props.iter().map(|p| {
            let [cx, cy] = p.center_mm;
            let [sx, sy, sz] = p.size_mm;
            SceneBox {
                min: Vector3::new(cx - sx / 2.0, cy - sy / 2.0, floor_z_mm - sz),
                max: Vector3::new(cx + sx / 2.0, cy + sy / 2.0, floor_z_mm),
                material: Material::Prop(p.color),
            }
        }));
        let boxes_top_z_mm = boxes.iter().map(|b| b.min.z).fold(f64::INFINITY, f64::min);
        Self {
            boxes_top_z_mm,
            floor_z_mm,
            room_half_mm: cfg.room_half_width_mm,
            boxes,
            noise: Noise::new(cfg.texture_seed),
            edge_supersampling: cfg.edge_supersampling,
            block_size_mm: cfg.block_size_mm,
            block_top_z_mm,
        }
    }

    /// The four top-face corners of the blue block in the base frame, counter-clockwise
    /// seen from the base (the IBVS feature points).
    pub fn block_corners_mm(&self) -> [Point3<f64>; 4] {
        let h = self.block_size_mm / 2.0;
        let z = self.block_top_z_mm;
        [
            Point3::new(-h, -h, z),
            Point3::new(h, -h, z),
            Point3::new(h, h, z),
            Point3::new(-h, h, z),
        ]
    }

    /// Nearest surface hit by the ray (origin inside the room): (t, surface id, normal).
    pub(super) fn intersect(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        sample_px: (f64, f64),
        row_boxes: u32,
        cull: &FrameCull,
    ) -> (f64, u16, Vector3<f64>) {
        // The room is an axis-aligned box the ray starts inside: leave through the nearest face.
        let w = self.room_half_mm;
        let inv = d.map(|v| 1.0 / v);
        let mut best_t = f64::INFINITY;
        let mut best_id = RoomFace::Floor as u16;
        let mut best_n = Vector3::new(0.0, 0.0, -1.0);
        let bounds = [
            (-w, w, RoomFace::WallNegX, RoomFace::WallPosX),
            (-w, w, RoomFace::WallNegY, RoomFace::WallPosY),
            (0.0, self.floor_z_mm, RoomFace::Ceiling, RoomFace::Floor),
        ];
        for (axis, (lo, hi, face_lo, face_hi)) in bounds.into_iter().enumerate() {
            let (t, face, sign) = if d[axis] > 0.0 {
                ((hi - o[axis]) * inv[axis], face_hi, -1.0)
            } else if d[axis] < 0.0 {
                ((lo - o[axis]) * inv[axis], face_lo, 1.0)
            } else {
                continue;
            };
            if t < best_t {
                best_t = t;
                best_id = face as u16;
                best_n = Vector3::zeros();
                best_n[axis] = sign;
            }
        }
        // Only boxes whose image rectangle covers this row, then this column.
        let mut candidates = row_boxes;
        while candidates != 0 {
            let i = candidates.trailing_zeros() as usize;
            candidates &= candidates - 1;
            let r = &cull.screen[i];
            if sample_px.0 < r.min.0 || sample_px.0 > r.max.0 {
                continue;
            }
            if let Some((t, axis, sign)) = slab(o, &inv, &self.boxes[i]) {
                if t > 0.0 && t < best_t {
                    best_t = t;
                    best_id = 6 + (i as u16) * 6 + (axis as u16) * 2 + u16::from(sign > 0.0);
                    best_n = Vector3::zeros();
                    best_n[axis] = sign;
                }
            }
        }
        (best_t, best_id, best_n)
    }

    /// True when a box blocks the segment from `p` to the light.
    pub(super) fn in_shadow(
        &self,
        p: &Vector3<f64>,
        on_floor: bool,
        light: &Vector3<f64>,
        cull: &FrameCull,
    ) -> bool {
        // The inverse direction (three divisions) is computed only if some box survives culling.
        if on_floor && !cull.floor_shadow_any.contains(p.x, p.y) {
            return false;
        }
        // Every box lies between z = boxes_top_z_mm and the floor: a segment to the light that
        // stays above that band cannot be blocked.
        if p.z.max(light.z) < self.boxes_top_z_mm {
            return false;
        }
        let mut inv: Option<Vector3<f64>> = None;
        self.boxes
            .iter()
            .zip(&cull.floor_shadow)
            .any(|(b, shadow)| {
                if on_floor && !shadow.contains(p.x, p.y) {
                    return false;
                }
                let inv = *inv.get_or_insert_with(|| (light - p).map(|v| 1.0 / v));
                slab_range(p, &inv, b)
                    .is_some_and(|(t0, t1)| t1 > SHADOW_EPS_MM && t0 < 1.0 && t0 <= t1)
            })
    }

    /// Per-frame culling rectangles of every box (see [`FrameCull`]).
    pub(super) fn cull(
        &self,
        camera: &PinholeCamera,
        pose: &Isometry3<f64>,
        light: &Light,
        out: &mut FrameCull,
    ) {
        out.screen.clear();
        out.floor_shadow.clear();
        out.floor_shadow_any = Rect::EMPTY;
        for b in &self.boxes {
            let corner = |k: usize| {
                Vector3::new(
                    if k & 1 == 0 { b.min.x } else { b.max.x },
                    if k & 2 == 0 { b.min.y } else { b.max.y },
                    if k & 4 == 0 { b.min.z } else { b.max.z },
                )
            };
            let mut screen = Rect::EMPTY;
            for k in 0..8 {
                match camera.project(&pose.inverse_transform_point(&Point3::from(corner(k)))) {
                    Some(px) => screen.grow(px.x, px.y),
                    None => {
                        screen = Rect::EVERYWHERE;
                        break;
                    }
                }
            }
            out.screen.push(screen.padded(CULL_PAD));
            // Shadow of the box on the floor plane: the corners projected from the light.
            let l = light.position_mm;
            let mut shadow = Rect::EMPTY;
            for k in 0..8 {
                let c = corner(k);
                if c.z >= self.floor_z_mm - 1e-9 {
                    shadow.grow(c.x, c.y);
                } else if l.z < c.z - 1e-9 {
                    let s = (self.floor_z_mm - l.z) / (c.z - l.z);
                    shadow.grow(l.x + (c.x - l.x) * s, l.y + (c.y - l.y) * s);
                } else {
                    shadow = Rect::EVERYWHERE;
                    break;
                }
            }
            let shadow = shadow.padded(CULL_PAD);
            out.floor_shadow_any.grow(shadow.min.0, shadow.min.1);
            out.floor_shadow_any.grow(shadow.max.0, shadow.max.1);
            out.floor_shadow.push(shadow);
        }
    }

    /// Albedo of a surface point.
    pub(super) fn albedo(&self, id: u16, p: &Vector3<f64>) -> [f64; 3] {
        let noise = &self.noise;
        if id >= 6 {
            let index = usize::from((id - 6) / 6);
            let face = (id - 6) % 6;
            return match self.boxes[index].material {
                // Faces 4/5 are the z slabs; the top face (towards the camera) has normal -z.
                Material::Block if face == 4 => BLOCK_TOP_ALBEDO,
                Material::Block => BLOCK_SIDE_ALBEDO,
                Material::Prop(c) => {
                    let n = 0.85 + 0.3 * noise.value(p.x / 9.0 + p.z / 7.0, p.y / 9.0, 2);
                    c.map(|v| v * n)
                }
            };
        }
        match id {
            x if x == RoomFace::Floor as u16 => floor_texture(noise, p.x, p.y),
            x if x == RoomFace::Ceiling as u16 => {
                let g = 0.35 + 0.3 * noise.fbm(p.x / 80.0, p.y / 80.0, 4);
                [g * 1.05, g, g * 0.9]
            }
            x if x == RoomFace::WallNegX as u16 => wall_texture(noise, p.y, p.z, 0),
            x if x == RoomFace::WallPosX as u16 => wall_texture(noise, p.y, p.z, 1),
            x if x == RoomFace::WallNegY as u16 => wall_texture(noise, p.x, p.z, 2),
            _ => wall_texture(noise, p.x, p.z, 3),
        }
    }

    /// Traces one camera ray: surface id (with shadow bit) and linear RGB.
    pub(super) fn shade(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        sample_px: (f64, f64),
        row_boxes: u32,
        light: &Light,
        cull: &FrameCull,
    ) -> (u16, [f64; 3]) {
        let (t, id, n) = self.intersect(o, d, sample_px, row_boxes, cull);
        let p = o + d * t;
        let albedo = self.albedo(id, &p);
        let to_light = light.position_mm - p;
        let lambert = n.dot(&to_light) / to_light.norm();
        let mut shade = light.ambient;
        let mut sid = id;
        if lambert > 0.0 && light.intensity > 0.0 {
            if self.in_shadow(&p, id == RoomFace::Floor as u16, &light.position_mm, cull) {
                sid |= SHADOW_BIT;
            } else {
                shade += light.intensity * lambert;
            }
        }
        (sid, albedo.map(|a| a * shade))
    }
}

/// Ray/box entry: (t, axis, outward normal sign of the entered face).
#[inline]
pub(super) fn slab(
    o: &Vector3<f64>,
    inv: &Vector3<f64>,
    b: &SceneBox,
) -> Option<(f64, usize, f64)> {
    let mut t_near = f64::NEG_INFINITY;
    let mut t_far = f64::INFINITY;
    let mut axis = 0;
    let mut sign = 0.0;
    for k in 0..3 {
        let t0 = (b.min[k] - o[k]) * inv[k];
        let t1 = (b.max[k] - o[k]) * inv[k];
        let (lo, hi, s) = if t0 < t1 {
            (t0, t1, -1.0)
        } else {
            (t1, t0, 1.0)
        };
        if lo > t_near {
            t_near = lo;
            axis = k;
            sign = s;
        }
        if hi < t_far {
            t_far = hi;
        }
    }
    (t_near <= t_far && t_far > 0.0).then_some((t_near, axis, sign))
}

/// Ray/box overlap interval.
#[inline]
pub(super) fn slab_range(o: &Vector3<f64>, inv: &Vector3<f64>, b: &SceneBox) -> Option<(f64, f64)> {
    let mut t_near = f64::NEG_INFINITY;
    let mut t_far = f64::INFINITY;
    for k in 0..3 {
        let t0 = (b.min[k] - o[k]) * inv[k];
        let t1 = (b.max[k] - o[k]) * inv[k];
        // Plain comparisons (no NaN handling needed: inv is never NaN) compile to minsd/maxsd.
        let (lo, hi) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
        if lo > t_near {
            t_near = lo;
        }
        if hi < t_far {
            t_far = hi;
        }
    }
    (t_near <= t_far).then_some((t_near, t_far))
}
