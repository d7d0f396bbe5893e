//! DLBVS's pre-processing row by row of the output (module documentation of `core::dlbvs`):
//! the `f` image rows of an output row are summed down their columns, then, one run of the
//! network's input layout (CHW, or space-to-depth) at a time, each `f x f` box's sum across
//! its columns is looked up in a table of the normalised values and stored in its place. The table
//! holds the reference's own expression for every possible box sum (`255 f^2 + 1` values), so
//! the tensor is the reference's to the last bit (tested against it) with no floating-point
//! work per pixel; the column pass is a loop over contiguous memory the compiler vectorises.

use super::ModelSpec;

/// The pre-processing of one model's images, its buffers allocated once.
#[derive(Debug, Clone)]
pub struct Preprocess {
    spec: ModelSpec,
    /// Column sums of an output row's image rows (`columns[x * 3 + c]`).
    columns: Vec<u16>,
    /// The normalised value of every box sum: `table[sum]` is the reference's
    /// `(sum * (1 / (255 f^2)) - mean) / std`.
    table: Vec<f32>,
}

/// The largest box side whose sums fit the column buffer's `u16` (255 f^2 <= 65535).
pub const MAX_DOWNSAMPLE: u32 = 16;

impl Preprocess {
    /// The pre-processing of `spec`'s images; `spec.downsample` is at most [`MAX_DOWNSAMPLE`]
    /// (the model card refuses others).
    pub fn new(spec: &ModelSpec) -> Self {
        let f = spec.downsample as usize;
        assert!(spec.downsample <= MAX_DOWNSAMPLE, "downsample {f}");
        let scale = 1.0 / (255.0 * (f * f) as f32);
        let table = (0..=255 * f * f)
            .map(|sum| (sum as f32 * scale - spec.mean) / spec.std)
            .collect();
        Self {
            spec: *spec,
            columns: vec![0; 3 * spec.image_width_px as usize],
            table,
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
        let table = &self.table[..];
        let columns = &mut self.columns[..row_bytes];
        for oy in 0..oh {
            // Down the box's image rows.
            let image_rows = &rgb[oy * f * row_bytes..][..f * row_bytes];
            for (col, &v) in columns.iter_mut().zip(&image_rows[..row_bytes]) {
                *col = u16::from(v);
            }
            for row in image_rows[row_bytes..].chunks_exact(row_bytes) {
                for (col, &v) in columns.iter_mut().zip(row) {
                    *col += u16::from(v);
                }
            }
            // Value (c, oy, ox) goes to channel c s^2 + (oy mod s) s + (ox mod s), cell
            // (oy / s, ox / s): torch's pixel_unshuffle order. So this row's boxes `cx s + rx`
            // of channel `c` fill `sw` consecutive values of plane `(c s + ry) s + rx`, `cy`
            // rows of cells in: each such run is written in one sweep along the columns.
            let (cy, ry) = (oy / s, oy % s);
            for c in 0..3 {
                for rx in 0..s {
                    let start = ((c * s + ry) * s + rx) * plane + cy * sw;
                    let cells = columns.chunks_exact(3 * f * s);
                    for (v, cell) in out[start..][..sw].iter_mut().zip(cells) {
                        let px = &cell[rx * 3 * f..][..3 * f];
                        let mut sum = 0usize;
                        for dx in 0..f {
                            sum += usize::from(px[dx * 3 + c]);
                        }
                        *v = table[sum];
                    }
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
