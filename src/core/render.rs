//! Deterministic software renderer of the servoing scene (DESIGN.md "Camera and scene").
//!
//! The robot hangs from the ceiling of a textured room; the target plane (the room's floor) lies
//! `target_distance_mm` beyond the tip of the straight robot and carries the blue square block
//! whose top-face corners are the IBVS features, plus grey-ish props that cast shadows. One ray
//! per pixel centre; pixels whose surface or shadow state differs from a neighbour's are
//! re-rendered with an n x n supersampling grid (anti-aliasing where it matters, at edges).
//! Blue is reserved for the block: every other albedo satisfies `B <= (R + G) / 2`.

use nalgebra::{Isometry3, Point3, Vector3};

use crate::core::camera::PinholeCamera;
use crate::core::num::floor_i64;

/// Albedo of the block's top face (the feature surface).
const BLOCK_TOP_ALBEDO: [f64; 3] = [0.16, 0.27, 0.82];
/// Albedo of the block's sides (neutral, so only the top face segments as blue).
const BLOCK_SIDE_ALBEDO: [f64; 3] = [0.45, 0.45, 0.45];
/// Offset along a shadow ray that keeps it off its own surface (mm).
const SHADOW_EPS_MM: f64 = 1e-6;
/// Marks a shadowed sample in the surface id.
const SHADOW_BIT: u16 = 0x8000;

/// Room faces (ids 0..6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RoomFace {
    WallNegX = 0,
    WallPosX = 1,
    WallNegY = 2,
    WallPosY = 3,
    Ceiling = 4,
    Floor = 5,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Material {
    Block,
    Prop([f64; 3]),
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct SceneBox {
    min: Vector3<f64>,
    max: Vector3<f64>,
    material: Material,
}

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

/// Margin of the culling rectangles (px or mm), far above rounding error.
const CULL_PAD: f64 = 1e-3;

/// Axis-aligned rectangle used for culling.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Rect {
    min: (f64, f64),
    max: (f64, f64),
}

impl Rect {
    const EMPTY: Rect = Rect {
        min: (f64::INFINITY, f64::INFINITY),
        max: (f64::NEG_INFINITY, f64::NEG_INFINITY),
    };
    const EVERYWHERE: Rect = Rect {
        min: (f64::NEG_INFINITY, f64::NEG_INFINITY),
        max: (f64::INFINITY, f64::INFINITY),
    };

    fn grow(&mut self, x: f64, y: f64) {
        self.min = (self.min.0.min(x), self.min.1.min(y));
        self.max = (self.max.0.max(x), self.max.1.max(y));
    }

    fn padded(self, pad: f64) -> Rect {
        Rect {
            min: (self.min.0 - pad, self.min.1 - pad),
            max: (self.max.0 + pad, self.max.1 + pad),
        }
    }

    #[inline]
    fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.min.0 && x <= self.max.0 && y >= self.min.1 && y <= self.max.1
    }
}

/// Exact per-frame culling: a box can only be hit by rays through its projected image
/// rectangle, and can only shadow floor points inside its shadow's rectangle on the floor
/// (the convex hull of its corners projected from the light). Boxes reaching behind the camera
/// or above the light are never culled.
#[derive(Debug, Clone, PartialEq)]
struct FrameCull {
    screen: Vec<Rect>,
    floor_shadow: Vec<Rect>,
    /// Union of `floor_shadow`.
    floor_shadow_any: Rect,
}

impl FrameCull {
    /// Bit i set when box i's image rectangle overlaps image rows [y0, y1].
    fn row_mask(&self, y0: f64, y1: f64) -> u32 {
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
    floor_z_mm: f64,
    room_half_mm: f64,
    boxes: Vec<SceneBox>,
    noise: Noise,
    edge_supersampling: u32,
    block_size_mm: f64,
    block_top_z_mm: f64,
    /// Smallest z of any box (the top of the tallest one).
    boxes_top_z_mm: f64,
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
    fn intersect(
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
    fn in_shadow(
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
    fn cull(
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
    fn albedo(&self, id: u16, p: &Vector3<f64>) -> [f64; 3] {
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
    fn shade(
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
fn slab(o: &Vector3<f64>, inv: &Vector3<f64>, b: &SceneBox) -> Option<(f64, usize, f64)> {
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
fn slab_range(o: &Vector3<f64>, inv: &Vector3<f64>, b: &SceneBox) -> Option<(f64, f64)> {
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

// ---------------------------------------------------------------------------------------------
// Procedural textures (band-limited value noise, deterministic per seed)

fn hash2(ix: i64, iy: i64, seed: u64) -> f64 {
    let mut h = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 32;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Side of the lattice table of the value noise (the noise tiles with this period in cells).
const NOISE_LATTICE: usize = 256;

/// Lattice values of the value noise, hashed once from the texture seed (a table lookup per
/// lattice point keeps the per-ray texture cost low).
#[derive(Debug, Clone, PartialEq)]
struct Noise {
    lattice: Vec<f32>,
}

impl Noise {
    fn new(seed: u64) -> Self {
        let n = NOISE_LATTICE as i64;
        let lattice = (0..n * n)
            .map(|i| hash2(i % n, i / n, seed) as f32)
            .collect();
        Self { lattice }
    }

    #[inline(always)]
    fn at(&self, ix: i64, iy: i64) -> f64 {
        let mask = NOISE_LATTICE as i64 - 1;
        f64::from(self.lattice[((iy & mask) as usize) * NOISE_LATTICE + (ix & mask) as usize])
    }

    /// Smooth value noise in [0, 1); `layer` decorrelates independent uses of the one table.
    #[inline(always)]
    fn value(&self, x: f64, y: f64, layer: u32) -> f64 {
        let (x, y) = (x + 37.0 * f64::from(layer), y + 91.0 * f64::from(layer));
        let (ix, iy) = (floor_i64(x), floor_i64(y));
        let (fx, fy) = (ix as f64, iy as f64);
        let (tx, ty) = (x - fx, y - fy);
        let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
        let a = self.at(ix, iy);
        let b = self.at(ix + 1, iy);
        let c = self.at(ix, iy + 1);
        let d = self.at(ix + 1, iy + 1);
        let top = a + (b - a) * sx;
        let bottom = c + (d - c) * sx;
        top + (bottom - top) * sy
    }

    /// Two octaves of value noise in [0, 1).
    #[inline]
    fn fbm(&self, x: f64, y: f64, layer: u32) -> f64 {
        (2.0 * self.value(x, y, layer) + self.value(2.0 * x + 17.3, 2.0 * y - 5.1, layer + 1)) / 3.0
    }
}

fn mix(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn smoothstep(edge0: f64, edge1: f64, x: f64) -> f64 {
    let t = ((x - edge0) / (edge1 - edge0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Warm palette with `B <= (R + G) / 2` everywhere (convex combinations keep it).
const WARM: [[f64; 3]; 4] = [
    [0.85, 0.35, 0.25],
    [0.90, 0.75, 0.30],
    [0.35, 0.70, 0.35],
    [0.75, 0.50, 0.60],
];

fn palette(t: f64, colors: &[[f64; 3]; 4]) -> [f64; 3] {
    let x = t.clamp(0.0, 0.999_999) * 3.0;
    let i = x as usize; // x >= 0: truncation is floor
    mix(colors[i], colors[i + 1], x - i as f64)
}

/// Target plane: neutral grey texture near the block (so block edges mix with zero-blueness
/// surroundings), colourful patches further out that make far views distinct.
fn floor_texture(noise: &Noise, x: f64, y: f64) -> [f64; 3] {
    let g = 0.40
        + 0.25 * noise.value(x / 11.0, y / 11.0, 6)
        + 0.17 * noise.value(x / 37.0, y / 37.0, 8);
    let grey = [g, g, g];
    let r = (x * x + y * y).sqrt();
    let m = 0.85 * smoothstep(70.0, 130.0, r);
    if m <= 0.0 {
        return grey;
    }
    let hue = noise.value(x / 90.0 + 3.7, y / 90.0 - 1.3, 9);
    let colour = palette(hue, &WARM).map(|c| c * (0.7 + 0.6 * g));
    mix(grey, colour, m)
}

/// Each wall its own palette and stripe direction, so strongly bent views are distinct.
fn wall_texture(noise: &Noise, a: f64, z: f64, wall: u32) -> [f64; 3] {
    const WALLS: [[[f64; 3]; 2]; 4] = [
        [[0.80, 0.45, 0.35], [0.55, 0.30, 0.25]],
        [[0.45, 0.70, 0.40], [0.30, 0.45, 0.25]],
        [[0.85, 0.80, 0.45], [0.55, 0.50, 0.30]],
        [[0.70, 0.55, 0.60], [0.45, 0.35, 0.40]],
    ];
    let [light, dark] = WALLS[wall as usize];
    let n = noise.fbm(a / 60.0, z / 60.0, 10 + 2 * wall);
    // Smooth triangle-wave stripes (no libm call per sample).
    let phase = a * (0.003 + 0.001 * f64::from(wall)) + 0.13 * f64::from(wall);
    let tri = 1.0 - (2.0 * (phase - floor_i64(phase) as f64) - 1.0).abs();
    let stripes = smoothstep(0.0, 1.0, tri);
    mix(dark, light, (0.6 * n + 0.4 * stripes).clamp(0.0, 1.0))
}

// ---------------------------------------------------------------------------------------------
// The renderer

/// Renders RGB8 frames of a scene through a camera; owns its scratch buffer, so rendering
/// allocates nothing after construction.
#[derive(Debug, Clone)]
pub struct Renderer {
    scene: Scene,
    camera: PinholeCamera,
    ids: Vec<u16>,
    cull: FrameCull,
}

impl Renderer {
    pub fn new(scene: Scene, camera: PinholeCamera) -> Self {
        let ids = vec![0; camera.pixel_count()];
        let n = scene.boxes.len();
        let cull = FrameCull {
            screen: Vec::with_capacity(n),
            floor_shadow: Vec::with_capacity(n),
            floor_shadow_any: Rect::EMPTY,
        };
        Self {
            scene,
            camera,
            ids,
            cull,
        }
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn camera(&self) -> &PinholeCamera {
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
            .cull(&self.camera, camera_pose, light, &mut self.cull);
        // Ray directions step linearly across the image: d(x, y) = R [(x - cx)/f, (y - cy)/f, 1].
        let step_x = rot * Vector3::new(1.0 / self.camera.f_px, 0.0, 0.0);
        for row in 0..h {
            let row_start = rot * self.camera.ray_direction(0.5, row as f64 + 0.5);
            let row_boxes = self.cull.row_mask(row as f64, row as f64 + 1.0);
            for col in 0..w {
                let (x, y) = (col as f64 + 0.5, row as f64 + 0.5);
                let ray = row_start + step_x * col as f64;
                let (id, c) = self
                    .scene
                    .shade(&origin, &ray, (x, y), row_boxes, light, &self.cull);
                self.ids[row * w + col] = id;
                write_rgb(&mut rgb[(row * w + col) * 3..], c);
            }
        }
        // Supersample every pixel whose surface (or shadow state) differs from a 4-neighbour's.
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
                        let ray = rot * self.camera.ray_direction(x, y);
                        let (_, c) =
                            self.scene
                                .shade(&origin, &ray, (x, y), row_boxes, light, &self.cull);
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
pub fn apply_occluders(camera: &PinholeCamera, rgb: &mut [u8], occluders: &[Occluder]) {
    let (w, h) = (camera.width_px, camera.height_px);
    for o in occluders {
        let x1 = (o.x_px + o.width_px).min(w);
        let y1 = (o.y_px + o.height_px).min(h);
        for row in o.y_px.min(h)..y1 {
            let start = (row * w + o.x_px.min(w)) as usize * 3;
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
