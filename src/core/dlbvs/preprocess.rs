//! DLBVS's pre-processing row by row of the output (module documentation of `core::dlbvs`):
//! the `f` image rows of an output row are summed down their columns, the columns across each
//! `f x f` box into the box's destination row, and each destination row normalised straight into
//! its place in the network's input layout (CHW, or space-to-depth) with the reference's own
//! expression, in the same order of operations: the tensor is the reference's to the last bit
//! (tested against it), and each step is a loop over contiguous memory the compiler vectorises.

use super::ModelSpec;

/// The pre-processing of one model's images, its buffers allocated once.
#[derive(Debug, Clone)]
pub struct Preprocess {
    spec: ModelSpec,
    /// `1 / (255 f^2)`, as the reference scales a box's sum.
    scale: f32,
    /// Column sums of an output row's image rows (`columns[x * 3 + c]`).
    columns: Vec<u32>,
    /// An output row's box sums by destination row: `rows[(c s + rx) sw + cx]` is channel `c` of
    /// box `cx s + rx` (`s` the space-to-depth factor, `sw` the cells per row).
    rows: Vec<u32>,
}

impl Preprocess {
    pub fn new(spec: &ModelSpec) -> Self {
        let f = spec.downsample as usize;
        Self {
            spec: *spec,
            scale: 1.0 / (255.0 * (f * f) as f32),
            columns: vec![0; 3 * spec.image_width_px as usize],
            rows: vec![0; 3 * (spec.image_width_px / spec.downsample) as usize],
        }
    }

    /// Writes one image's 3 normalised, box-reduced channels into `out` (`3 x h x w` values in
    /// the layout of [`ModelSpec::space_to_depth`]).
    pub fn run(&mut self, rgb: &[u8], out: &mut [f32]) {
        let (f, s) = (
            self.spec.downsample as usize,
            self.spec.space_to_depth as usize,
        );
        // The usual factors as constants, so that the pass is compiled for each (its box loops
        // unrolled, its divisions shifts); any other with the same code.
        match (f, s) {
            (2, 2) => self.run_rows(rgb, out, 2, 2),
            (2, 1) => self.run_rows(rgb, out, 2, 1),
            (1, 1) => self.run_rows(rgb, out, 1, 1),
            _ => self.run_rows(rgb, out, f, s),
        }
    }

    #[inline(always)]
    fn run_rows(&mut self, rgb: &[u8], out: &mut [f32], f: usize, s: usize) {
        let spec = &self.spec;
        let (w, h) = (spec.image_width_px as usize, spec.image_height_px as usize);
        let (ow, oh) = (w / f, h / f);
        assert_eq!(rgb.len(), w * h * 3, "image size");
        assert_eq!(out.len(), 3 * ow * oh, "tensor size");
        let (sw, sh) = (ow / s, oh / s);
        let plane = sw * sh;
        let row_bytes = w * 3;
        let (scale, mean, std) = (self.scale, spec.mean, spec.std);
        let columns = &mut self.columns[..row_bytes];
        let rows = &mut self.rows[..3 * ow];
        for oy in 0..oh {
            // Down the box's image rows.
            columns.fill(0);
            for row in rgb[oy * f * row_bytes..][..f * row_bytes].chunks_exact(row_bytes) {
                for (col, &v) in columns.iter_mut().zip(row) {
                    *col += u32::from(v);
                }
            }
            // Across each box, into its destination row.
            for (ox, cols) in columns.chunks_exact(3 * f).enumerate() {
                let (cx, rx) = (ox / s, ox % s);
                let mut acc = [0u32; 3];
                for px in cols.chunks_exact(3) {
                    acc[0] += px[0];
                    acc[1] += px[1];
                    acc[2] += px[2];
                }
                for (c, sum) in acc.into_iter().enumerate() {
                    rows[(c * s + rx) * sw + cx] = sum;
                }
            }
            // Value (c, oy, ox) goes to channel c s^2 + (oy mod s) s + (ox mod s), cell
            // (oy / s, ox / s): torch's pixel_unshuffle order.
            let (cy, ry) = (oy / s, oy % s);
            for (k, sums) in rows.chunks_exact(sw).enumerate() {
                let (c, rx) = (k / s, k % s);
                let start = ((c * s + ry) * s + rx) * plane + cy * sw;
                for (v, &sum) in out[start..][..sw].iter_mut().zip(sums) {
                    *v = (sum as f32 * scale - mean) / std;
                }
            }
        }
    }
}

/// The pre-processing as first written (and as tools/hvs_tools/data.py does it): per output
/// value, the box average scaled and normalised, placed by its computed index. The oracle of
/// [`Preprocess::run`]'s test and the baseline of `hvs bench dlbvs`.
pub fn reference_into(rgb: &[u8], spec: &ModelSpec, out: &mut [f32]) {
    let (w, h) = (spec.image_width_px as usize, spec.image_height_px as usize);
    let f = spec.downsample as usize;
    let (ow, oh) = (w / f, h / f);
    let s = spec.space_to_depth as usize;
    let (sw, sh) = (ow / s, oh / s);
    let at = |c: usize, oy: usize, ox: usize| {
        ((c * s + oy % s) * s + ox % s) * sw * sh + (oy / s) * sw + ox / s
    };
    let scale = 1.0 / (255.0 * (f * f) as f32);
    for oy in 0..oh {
        for ox in 0..ow {
            let mut acc = [0u32; 3];
            for dy in 0..f {
                for dx in 0..f {
                    let p = ((oy * f + dy) * w + ox * f + dx) * 3;
                    for c in 0..3 {
                        acc[c] += u32::from(rgb[p + c]);
                    }
                }
            }
            for c in 0..3 {
                let v = acc[c] as f32 * scale;
                out[at(c, oy, ox)] = (v - spec.mean) / spec.std;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_tensor_is_the_references_to_the_last_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for (w, h, f, s) in [
            (224, 224, 2, 2),
            (224, 224, 2, 1),
            (12, 8, 1, 2),
            (24, 16, 4, 1),
            (18, 12, 3, 2),
        ] {
            let spec = ModelSpec {
                image_width_px: w,
                image_height_px: h,
                downsample: f,
                mean: 0.4517,
                std: 0.2291,
                label_k_per_m: 10.0,
                zero_at_target: true,
                space_to_depth: s,
            };
            let n = (w * h * 3) as usize;
            let mut pre = Preprocess::new(&spec);
            for _ in 0..3 {
                let rgb: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
                let len = n / (f * f) as usize;
                let (mut a, mut b) = (vec![f32::NAN; len], vec![f32::NAN; len]);
                reference_into(&rgb, &spec, &mut a);
                pre.run(&rgb, &mut b);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a), bits(&b), "{w}x{h} f {f} s {s}");
            }
        }
    }
}
