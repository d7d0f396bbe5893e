//! Procedural textures of the scene: band-limited value noise, deterministic per seed, and the
//! palettes of the floor and the walls (blue reserved for the block).

use crate::core::num::floor_i64;

pub(super) fn hash2(ix: i64, iy: i64, seed: u64) -> f64 {
    let mut h = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 32;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Side of the lattice table of the value noise (the noise tiles with this period in cells).
pub(super) const NOISE_LATTICE: usize = 256;

/// Lattice values of the value noise, hashed once from the texture seed (a table lookup per
/// lattice point keeps the per-ray texture cost low).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Noise {
    pub(super) lattice: Vec<f32>,
}

impl Noise {
    pub(super) fn new(seed: u64) -> Self {
        let n = NOISE_LATTICE as i64;
        let lattice = (0..n * n)
            .map(|i| hash2(i % n, i / n, seed) as f32)
            .collect();
        Self { lattice }
    }

    #[inline(always)]
    pub(super) fn at(&self, ix: i64, iy: i64) -> f64 {
        let mask = NOISE_LATTICE as i64 - 1;
        f64::from(self.lattice[((iy & mask) as usize) * NOISE_LATTICE + (ix & mask) as usize])
    }

    /// Smooth value noise in [0, 1); `layer` decorrelates independent uses of the one table.
    #[inline(always)]
    pub(super) fn value(&self, x: f64, y: f64, layer: u32) -> f64 {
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
    pub(super) fn fbm(&self, x: f64, y: f64, layer: u32) -> f64 {
        (2.0 * self.value(x, y, layer) + self.value(2.0 * x + 17.3, 2.0 * y - 5.1, layer + 1)) / 3.0
    }
}

pub(super) fn mix(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

pub(super) fn smoothstep(edge0: f64, edge1: f64, x: f64) -> f64 {
    let t = ((x - edge0) / (edge1 - edge0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Warm palette with `B <= (R + G) / 2` everywhere (convex combinations keep it).
pub(super) const WARM: [[f64; 3]; 4] = [
    [0.85, 0.35, 0.25],
    [0.90, 0.75, 0.30],
    [0.35, 0.70, 0.35],
    [0.75, 0.50, 0.60],
];

pub(super) fn palette(t: f64, colors: &[[f64; 3]; 4]) -> [f64; 3] {
    let x = t.clamp(0.0, 0.999_999) * 3.0;
    let i = x as usize; // x >= 0: truncation is floor
    mix(colors[i], colors[i + 1], x - i as f64)
}

/// Target plane: neutral grey texture near the block (so block edges mix with zero-blueness
/// surroundings), colourful patches further out that make far views distinct.
pub(super) fn floor_texture(noise: &Noise, x: f64, y: f64) -> [f64; 3] {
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
pub(super) fn wall_texture(noise: &Noise, a: f64, z: f64, wall: u32) -> [f64; 3] {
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
