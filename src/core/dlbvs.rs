//! Deep-learning-based visual servoing (paper Sec. 2.2): a CNN maps (target image I0, current
//! image I) to the mapped tendon error, eqs. (6)-(7): `dq* = f(I0, I)`, `dq = -alpha dq*`.
//!
//! Labels (paper eq. (11), DESIGN.md): `tanh(k (q - q*))` per tendon with q in metres. The
//! controller converts the network output back with `atanh` ([`unlabel_mm`]) so that alpha is a
//! plain fraction of the estimated tendon error (alpha = 1 would jump straight to the estimate);
//! over the workspace the labels stay within +-0.13, where atanh is within 0.6 % of the identity,
//! so this matches the paper's direct use of the output up to a constant factor.
//!
//! Pre-processing (identical to `tools/hvs_tools/data.py`, tested): each RGB8 image is reduced by
//! an exact `factor x factor` box average, scaled to [0, 1], normalised by (v - mean) / std, and
//! the target's three channels are stacked before the current image's: NCHW `[1, 6, h, w]`.
//!
//! Inference ([`DlbvsModel`]) runs a tract plan that was loaded, shape-checked and optimised
//! once elsewhere (`io::model` reads the ONNX file and the model card), with one preallocated
//! input tensor and one execution state reused every frame.

use std::sync::Arc;

use tract_onnx::prelude::*;

use crate::core::kinematics::TendonMm;

pub mod preprocess;

pub use preprocess::{reference_into as preprocess_reference_into, Preprocess};

/// Mapped label of the tendon error: `tanh(k (q - q*))`, q in metres (paper eq. (11)).
pub fn label(q_mm: &TendonMm, target_q_mm: &TendonMm, k_per_m: f64) -> [f64; 2] {
    let e = (q_mm - target_q_mm) * 1e-3;
    [(k_per_m * e.x).tanh(), (k_per_m * e.y).tanh()]
}

/// Inverse of [`label`]: the tendon error q - q* in mm. `None` if the output is not finite or
/// outside (-1, 1), where atanh is undefined.
pub fn unlabel_mm(output: [f32; 2], k_per_m: f64) -> Option<TendonMm> {
    let v = output.map(f64::from);
    if !v.iter().all(|x| x.is_finite() && x.abs() < 1.0) {
        return None;
    }
    Some(TendonMm::new(v[0].atanh(), v[1].atanh()) / k_per_m * 1e3)
}

/// The DLBVS law, eq. (7): `dq = -alpha dq*`.
pub fn control_law(error_mm: &TendonMm, alpha: f64) -> TendonMm {
    -alpha * error_mm
}

/// What the pre-processing and the label mapping need of a model (its card's numbers).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelSpec {
    /// Image size the pre-processing expects (the camera's).
    pub image_width_px: u32,
    pub image_height_px: u32,
    /// Box-average reduction factor before the network (divides both image sides).
    pub downsample: u32,
    /// Normalisation (v - mean) / std of the [0, 1] pixel values.
    pub mean: f32,
    pub std: f32,
    /// k of the label mapping tanh(k (q - q*)), q in metres.
    pub label_k_per_m: f64,
    /// Subtract the network's output for (target, target) from every estimate, so that the
    /// estimate is zero exactly where the current image agrees with the target.
    pub zero_at_target: bool,
    /// Space-to-depth factor `s` of the network input, done here rather than in the graph (tract
    /// runs the graph's 6-D transpose slowly): the input is `[1, 6 s^2, h / s, w / s]`, channel
    /// `c s^2 + (y mod s) s + (x mod s)` (torch's `pixel_unshuffle` order); 1 for plain NCHW.
    pub space_to_depth: u32,
}

impl ModelSpec {
    pub fn input_width(&self) -> usize {
        (self.image_width_px / self.downsample) as usize
    }
    pub fn input_height(&self) -> usize {
        (self.image_height_px / self.downsample) as usize
    }
    /// NCHW shape of the network input.
    pub fn input_shape(&self) -> [usize; 4] {
        let s = self.space_to_depth as usize;
        [
            1,
            6 * s * s,
            self.input_height() / s,
            self.input_width() / s,
        ]
    }
}

/// Writes one image's 3 normalised, box-reduced channels into `out` (`3 x h x w` values, CHW, or
/// the space-to-depth layout of [`ModelSpec::space_to_depth`]); builds its table each call
/// ([`DlbvsModel`] keeps one [`Preprocess`]).
pub fn preprocess_into(rgb: &[u8], spec: &ModelSpec, out: &mut [f32]) {
    Preprocess::new(spec).run(rgb, out);
}

/// Why the network could not run.
#[derive(Debug, thiserror::Error)]
pub enum DlbvsError {
    #[error("tract could not run the model")]
    Tract(#[source] TractError),
    #[error("model output has shape {shape:?}, expected [1, 2]")]
    OutputShape { shape: Vec<usize> },
    #[error("the input tensor is still shared with the execution state")]
    InputShared,
    #[error("images of {got} bytes, the model takes {want}")]
    ImageSize { got: usize, want: usize },
}

/// A tract plan optimised for a fixed input shape.
pub type Plan = Arc<TypedRunnableModel>;

/// The DLBVS network, ready to run.
pub struct DlbvsModel {
    pub spec: ModelSpec,
    preprocess: Preprocess,
    /// One reused execution state (tract: spawn once, run many).
    state: TypedSimpleState,
    input: Arc<Tensor>,
    /// The target image whose pre-processed planes the input tensor holds.
    loaded_target: Vec<u8>,
    /// The network's output for (target, target) when `spec.zero_at_target`, else zero:
    /// computed once per target and subtracted from every output.
    target_output: [f32; 2],
}

impl std::fmt::Debug for DlbvsModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DlbvsModel")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

impl DlbvsModel {
    /// Prepares `plan` (optimised for the input shape of `spec`) to run: one state, one zeroed
    /// input tensor, and one dry run that proves the output shape before anything relies on it.
    pub fn new(plan: Plan, spec: ModelSpec) -> Result<Self, DlbvsError> {
        let state = plan.spawn().map_err(DlbvsError::Tract)?;
        let input = Arc::new(Tensor::zero::<f32>(&spec.input_shape()).map_err(DlbvsError::Tract)?);
        let mut model = Self {
            preprocess: Preprocess::new(&spec),
            spec,
            state,
            input,
            loaded_target: Vec::new(),
            target_output: [0.0; 2],
        };
        let out = model.run_input()?;
        if out.shape() != [1, 2] {
            return Err(DlbvsError::OutputShape {
                shape: out.shape().to_vec(),
            });
        }
        Ok(model)
    }

    fn run_input(&mut self) -> Result<Tensor, DlbvsError> {
        let mut out = self
            .state
            .run(tvec![TValue::from_const(self.input.clone())])
            .map_err(DlbvsError::Tract)?;
        Ok(out.remove(0).into_tensor())
    }

    /// The network output (mapped labels, relative to the target's reference output for a
    /// `zero_at_target` model) for a target and a current RGB8 image.
    pub fn infer(&mut self, target_rgb: &[u8], current_rgb: &[u8]) -> Result<[f32; 2], DlbvsError> {
        self.load_input(target_rgb, current_rgb)?;
        self.run_loaded()
    }

    /// Pre-processes a target and a current image into the preallocated input tensor.
    pub fn load_input(&mut self, target_rgb: &[u8], current_rgb: &[u8]) -> Result<(), DlbvsError> {
        self.check_size(current_rgb)?;
        self.set_target(target_rgb)?;
        self.with_planes(|pre, _, current| pre.run(current_rgb, current))
    }

    /// Loads a new target's planes and, for a `zero_at_target` model, runs the network once on
    /// (target, target) for the reference every later output is taken relative to; nothing to do
    /// for the target already loaded. Called when the target is set, so that the first frame
    /// costs one run; [`Self::load_input`] calls it too (the target rarely changes: once a run).
    pub fn set_target(&mut self, target_rgb: &[u8]) -> Result<(), DlbvsError> {
        if self.loaded_target == target_rgb {
            return Ok(());
        }
        self.check_size(target_rgb)?;
        let zero = self.spec.zero_at_target;
        self.loaded_target.clear();
        self.target_output = [0.0; 2];
        self.with_planes(|pre, target, current| {
            pre.run(target_rgb, target);
            if zero {
                current.copy_from_slice(target);
            }
        })?;
        if zero {
            // On an error the target stays unloaded, so the next frame tries again.
            self.target_output = self.run_loaded()?;
        }
        self.loaded_target.extend_from_slice(target_rgb);
        Ok(())
    }

    fn check_size(&self, rgb: &[u8]) -> Result<(), DlbvsError> {
        let want = self.spec.image_width_px as usize * self.spec.image_height_px as usize * 3;
        match rgb.len() {
            got if got == want => Ok(()),
            got => Err(DlbvsError::ImageSize { got, want }),
        }
    }

    /// `f(pre-processing, target planes, current planes)` on the input tensor.
    fn with_planes(
        &mut self,
        f: impl FnOnce(&mut Preprocess, &mut [f32], &mut [f32]),
    ) -> Result<(), DlbvsError> {
        let plane = 3 * self.spec.input_width() * self.spec.input_height();
        // The state holds no reference to the input between runs: the tensor is ours alone.
        let tensor = Arc::get_mut(&mut self.input).ok_or(DlbvsError::InputShared)?;
        let mut view = tensor.try_as_plain_ram_mut().map_err(DlbvsError::Tract)?;
        let data = view.as_slice_mut::<f32>().map_err(DlbvsError::Tract)?;
        let (target, current) = data.split_at_mut(plane);
        f(&mut self.preprocess, target, current);
        Ok(())
    }

    /// Runs the network on the loaded input tensor (relative to the target's reference output
    /// for a `zero_at_target` model).
    pub fn run_loaded(&mut self) -> Result<[f32; 2], DlbvsError> {
        let out = self.run_input()?;
        let view = out.try_as_plain_ram().map_err(DlbvsError::Tract)?;
        let v = view.as_slice::<f32>().map_err(DlbvsError::Tract)?;
        Ok([v[0] - self.target_output[0], v[1] - self.target_output[1]])
    }

    /// The estimated tendon error q - q* (mm); `None` for a non-finite or out-of-range output.
    pub fn estimate_error_mm(
        &mut self,
        target_rgb: &[u8],
        current_rgb: &[u8],
    ) -> Result<Option<TendonMm>, DlbvsError> {
        let out = self.infer(target_rgb, current_rgb)?;
        Ok(unlabel_mm(out, self.spec.label_k_per_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_round_trips_and_matches_the_paper_scale() {
        let q = TendonMm::new(-10.0, 9.0);
        let l = label(&q, &TendonMm::zeros(), 10.0);
        assert!((l[0] - (-0.1f64).tanh()).abs() < 1e-15);
        let back = unlabel_mm([l[0] as f32, l[1] as f32], 10.0).unwrap();
        assert!((back - q).amax() < 1e-4);
        // |q| <= 13.5 mm keeps the labels within +-0.135.
        assert!(label(&TendonMm::new(13.5, 0.0), &TendonMm::zeros(), 10.0)[0] < 0.135);
        assert!(unlabel_mm([f32::NAN, 0.0], 10.0).is_none());
        assert!(unlabel_mm([1.0, 0.0], 10.0).is_none());
    }

    #[test]
    fn preprocessing_box_averages_and_normalises() {
        let card = ModelSpec {
            image_width_px: 4,
            image_height_px: 2,
            downsample: 2,
            mean: 0.5,
            std: 0.25,
            label_k_per_m: 10.0,
            zero_at_target: false,
            space_to_depth: 1,
        };
        // 4x2 image: left 2x2 block all 255 in red, right block 0; green/blue 51.
        let mut rgb = vec![0u8; 4 * 2 * 3];
        for y in 0..2 {
            for x in 0..4 {
                let p = (y * 4 + x) * 3;
                rgb[p] = if x < 2 { 255 } else { 0 };
                rgb[p + 1] = 51;
                rgb[p + 2] = 51;
            }
        }
        let mut out = vec![0f32; 3 * 2];
        preprocess_into(&rgb, &card, &mut out);
        assert_eq!(out[0], 2.0); // (1 - 0.5) / 0.25
        assert_eq!(out[1], -2.0);
        assert!((out[2] - (0.2 - 0.5) / 0.25).abs() < 1e-6);
    }

    /// Space-to-depth by 2 of an 8x4 image: each value moves to channel c*4 + (y%2)*2 + x%2,
    /// cell (y/2, x/2), as torch's pixel_unshuffle puts it (the exporter's reference input checks
    /// the same against torch).
    #[test]
    fn space_to_depth_moves_each_value_to_its_cell_channel() {
        let plain = ModelSpec {
            image_width_px: 8,
            image_height_px: 4,
            downsample: 1,
            mean: 0.0,
            std: 1.0,
            label_k_per_m: 10.0,
            zero_at_target: false,
            space_to_depth: 1,
        };
        let packed = ModelSpec {
            space_to_depth: 2,
            ..plain
        };
        assert_eq!(packed.input_shape(), [1, 24, 2, 4]);
        let rgb: Vec<u8> = (0..8 * 4 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let (mut a, mut b) = (vec![0f32; 96], vec![0f32; 96]);
        preprocess_into(&rgb, &plain, &mut a);
        preprocess_into(&rgb, &packed, &mut b);
        for c in 0..3 {
            for y in 0..4 {
                for x in 0..8 {
                    let ch = c * 4 + (y % 2) * 2 + x % 2;
                    assert_eq!(b[ch * 8 + (y / 2) * 4 + x / 2], a[c * 32 + y * 8 + x]);
                }
            }
        }
    }
}
