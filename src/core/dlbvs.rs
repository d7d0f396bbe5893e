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
//! Inference ([`DlbvsModel`]) runs the committed ONNX model through tract: loaded, shape-checked
//! and optimised once at start-up, with one preallocated input tensor reused every frame.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;
use tract_onnx::prelude::*;

use crate::core::kinematics::TendonMm;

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

/// Input normalisation and geometry of a model (from its model card, `models/*.json`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct ModelCard {
    pub onnx: String,
    /// Image size the pre-processing expects (the camera's).
    pub image_width_px: u32,
    pub image_height_px: u32,
    /// Box-average reduction factor before the network.
    pub downsample: u32,
    pub mean: f32,
    pub std: f32,
    pub label_k_per_m: f64,
    pub opset: u32,
    /// Parity references written by the exporter (`NAME-reference/reference.json`).
    #[serde(default)]
    pub reference: Option<String>,
}

impl ModelCard {
    pub fn input_width(&self) -> usize {
        (self.image_width_px / self.downsample) as usize
    }
    pub fn input_height(&self) -> usize {
        (self.image_height_px / self.downsample) as usize
    }
    /// NCHW shape of the network input.
    pub fn input_shape(&self) -> [usize; 4] {
        [1, 6, self.input_height(), self.input_width()]
    }
}

/// Writes one image's 3 normalised, box-reduced channels into `out` (`3 x h x w`, CHW).
pub fn preprocess_into(rgb: &[u8], card: &ModelCard, out: &mut [f32]) {
    let (w, h) = (card.image_width_px as usize, card.image_height_px as usize);
    let f = card.downsample as usize;
    let (ow, oh) = (w / f, h / f);
    assert_eq!(rgb.len(), w * h * 3, "image size");
    assert_eq!(out.len(), 3 * ow * oh, "tensor size");
    let scale = 1.0 / (255.0 * (f * f) as f32);
    for oy in 0..oh {
        for ox in 0..ow {
            let mut acc = [0u32; 3];
            for dy in 0..f {
                let row = (oy * f + dy) * w;
                for dx in 0..f {
                    let p = (row + ox * f + dx) * 3;
                    for c in 0..3 {
                        acc[c] += u32::from(rgb[p + c]);
                    }
                }
            }
            for c in 0..3 {
                let v = acc[c] as f32 * scale;
                out[c * ow * oh + oy * ow + ox] = (v - card.mean) / card.std;
            }
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DlbvsError {
    #[error("{path}: cannot read model card: {source}")]
    CardIo {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid model card: {message}")]
    Card { path: PathBuf, message: String },
    #[error(
        "{path}: model card is for {card_w}x{card_h} images, the camera gives {cam_w}x{cam_h}"
    )]
    ImageSize {
        path: PathBuf,
        card_w: u32,
        card_h: u32,
        cam_w: u32,
        cam_h: u32,
    },
    #[error("{path}: cannot load ONNX model: {message}")]
    Model { path: PathBuf, message: String },
    #[error("{path}: model output has shape {shape:?}, expected [1, 2]")]
    OutputShape { path: PathBuf, shape: Vec<usize> },
    #[error("inference failed: {0}")]
    Inference(String),
}

/// The DLBVS network, ready to run.
pub struct DlbvsModel {
    pub card: ModelCard,
    pub path: PathBuf,
    /// One reused execution state (tract: spawn once, run many).
    state: TypedSimpleState,
    input: Arc<Tensor>,
    /// The target image whose pre-processed planes the input tensor holds.
    loaded_target: Vec<u8>,
}

impl std::fmt::Debug for DlbvsModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DlbvsModel")
            .field("card", &self.card)
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

/// Reads a model card (JSON) and checks its numbers.
pub fn load_card(card_path: &Path) -> Result<ModelCard, DlbvsError> {
    let text = std::fs::read_to_string(card_path).map_err(|source| DlbvsError::CardIo {
        path: card_path.to_path_buf(),
        source,
    })?;
    let card: ModelCard = serde_json::from_str(&text).map_err(|e| DlbvsError::Card {
        path: card_path.to_path_buf(),
        message: e.to_string(),
    })?;
    let bad = |message: String| DlbvsError::Card {
        path: card_path.to_path_buf(),
        message,
    };
    if card.downsample == 0
        || !card.image_width_px.is_multiple_of(card.downsample)
        || !card.image_height_px.is_multiple_of(card.downsample)
    {
        return Err(bad(format!(
            "field `downsample` = {} must divide the image size {}x{}",
            card.downsample, card.image_width_px, card.image_height_px
        )));
    }
    if !(card.std.is_finite() && card.std > 0.0 && card.mean.is_finite()) {
        return Err(bad(format!(
            "fields `mean` = {}, `std` = {}: need finite values and std > 0",
            card.mean, card.std
        )));
    }
    if !(card.label_k_per_m.is_finite() && card.label_k_per_m > 0.0) {
        return Err(bad(format!(
            "field `label_k_per_m` = {} must be > 0",
            card.label_k_per_m
        )));
    }
    Ok(card)
}

impl DlbvsModel {
    /// Loads the model card `card_path` and the ONNX file it names (relative to the card),
    /// checks it against the camera image size, fixes the input shape and optimises once.
    pub fn load(
        card_path: &Path,
        image_width_px: u32,
        image_height_px: u32,
    ) -> Result<Self, DlbvsError> {
        let card = load_card(card_path)?;
        if card.image_width_px != image_width_px || card.image_height_px != image_height_px {
            return Err(DlbvsError::ImageSize {
                path: card_path.to_path_buf(),
                card_w: card.image_width_px,
                card_h: card.image_height_px,
                cam_w: image_width_px,
                cam_h: image_height_px,
            });
        }
        let path = card_path
            .parent()
            .unwrap_or(Path::new("."))
            .join(&card.onnx);
        let model_err = |e: TractError| DlbvsError::Model {
            path: path.clone(),
            message: format!("{e:#}"),
        };
        let shape = card.input_shape();
        let plan = tract_onnx::onnx()
            .model_for_path(&path)
            .map_err(model_err)?
            .with_input_fact(0, f32::fact(shape).into())
            .map_err(model_err)?
            .into_optimized()
            .map_err(model_err)?
            .into_runnable()
            .map_err(model_err)?;
        let state = plan.spawn().map_err(model_err)?;
        let input = Arc::new(Tensor::zero::<f32>(&shape).map_err(model_err)?);
        let mut model = Self {
            card,
            path: path.clone(),
            state,
            input,
            loaded_target: Vec::new(),
        };
        // One dry run proves the output shape before anything relies on it.
        let out = model.run_input().map_err(|e| DlbvsError::Model {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if out.shape() != [1, 2] {
            return Err(DlbvsError::OutputShape {
                path,
                shape: out.shape().to_vec(),
            });
        }
        Ok(model)
    }

    fn run_input(&mut self) -> Result<Tensor, DlbvsError> {
        let mut out = self
            .state
            .run(tvec![TValue::from_const(self.input.clone())])
            .map_err(|e| DlbvsError::Inference(format!("{e:#}")))?;
        Ok(out.remove(0).into_tensor())
    }

    /// The raw network output (mapped labels) for a target and a current RGB8 image.
    pub fn infer(&mut self, target_rgb: &[u8], current_rgb: &[u8]) -> Result<[f32; 2], DlbvsError> {
        self.load_input(target_rgb, current_rgb)?;
        self.run_loaded()
    }

    /// Pre-processes a target and a current image into the preallocated input tensor.
    pub fn load_input(&mut self, target_rgb: &[u8], current_rgb: &[u8]) -> Result<(), DlbvsError> {
        let plane = 3 * self.card.input_width() * self.card.input_height();
        let tensor = Arc::get_mut(&mut self.input)
            .ok_or_else(|| DlbvsError::Inference("input tensor still shared".into()))?;
        let mut view = tensor
            .try_as_plain_ram_mut()
            .map_err(|e| DlbvsError::Inference(e.to_string()))?;
        let data = view
            .as_slice_mut::<f32>()
            .map_err(|e| DlbvsError::Inference(e.to_string()))?;
        let (t, c) = data.split_at_mut(plane);
        // The target rarely changes (once per run): its planes stay in the tensor until it does.
        if self.loaded_target != target_rgb {
            preprocess_into(target_rgb, &self.card, t);
            self.loaded_target.clear();
            self.loaded_target.extend_from_slice(target_rgb);
        }
        preprocess_into(current_rgb, &self.card, c);
        Ok(())
    }

    /// Runs the network on the loaded input tensor.
    pub fn run_loaded(&mut self) -> Result<[f32; 2], DlbvsError> {
        let out = self.run_input()?;
        let view = out
            .try_as_plain_ram()
            .map_err(|e| DlbvsError::Inference(e.to_string()))?;
        let v = view
            .as_slice::<f32>()
            .map_err(|e| DlbvsError::Inference(e.to_string()))?;
        Ok([v[0], v[1]])
    }

    /// The estimated tendon error q - q* (mm); `None` for a non-finite or out-of-range output.
    pub fn estimate_error_mm(
        &mut self,
        target_rgb: &[u8],
        current_rgb: &[u8],
    ) -> Result<Option<TendonMm>, DlbvsError> {
        let out = self.infer(target_rgb, current_rgb)?;
        Ok(unlabel_mm(out, self.card.label_k_per_m))
    }
}

/// `reference.json` of the exporter.
#[derive(Debug, Clone, Deserialize)]
struct Reference {
    pairs: Vec<ReferencePair>,
    input_f32: String,
    input_shape: Vec<usize>,
}

#[derive(Debug, Clone, Deserialize)]
struct ReferencePair {
    target_png: String,
    current_png: String,
    torch: [f32; 2],
    onnxruntime: [f32; 2],
}

/// Result of [`check_parity`].
#[derive(Debug, Clone, PartialEq)]
pub struct Parity {
    pub pairs: usize,
    /// Largest |tract - onnxruntime| over all pairs and outputs.
    pub max_diff_onnxruntime: f32,
    /// Largest |tract - torch|.
    pub max_diff_torch: f32,
    /// Largest |Rust pre-processing - Python pre-processing| on the stored input tensor.
    pub max_diff_input: f32,
}

fn read_png(path: &Path) -> Result<Vec<u8>, DlbvsError> {
    let img = image::open(path).map_err(|e| DlbvsError::Card {
        path: path.to_path_buf(),
        message: format!("cannot read reference image: {e}"),
    })?;
    Ok(img.to_rgb8().into_raw())
}

/// Runs the model on the exporter's reference pairs and compares outputs and pre-processing.
pub fn check_parity(model: &mut DlbvsModel, card_path: &Path) -> Result<Parity, DlbvsError> {
    let dir = card_path.parent().unwrap_or(Path::new("."));
    let ref_rel = model
        .card
        .reference
        .clone()
        .ok_or_else(|| DlbvsError::Card {
            path: card_path.to_path_buf(),
            message: "field `reference` is missing: no parity references".into(),
        })?;
    let ref_path = dir.join(ref_rel);
    let ref_dir = ref_path.parent().unwrap_or(dir).to_path_buf();
    let text = std::fs::read_to_string(&ref_path).map_err(|source| DlbvsError::CardIo {
        path: ref_path.clone(),
        source,
    })?;
    let reference: Reference = serde_json::from_str(&text).map_err(|e| DlbvsError::Card {
        path: ref_path.clone(),
        message: e.to_string(),
    })?;
    let mut parity = Parity {
        pairs: reference.pairs.len(),
        max_diff_onnxruntime: 0.0,
        max_diff_torch: 0.0,
        max_diff_input: 0.0,
    };
    for (j, pair) in reference.pairs.iter().enumerate() {
        let target = read_png(&ref_dir.join(&pair.target_png))?;
        let current = read_png(&ref_dir.join(&pair.current_png))?;
        let out = model.infer(&target, &current)?;
        for (k, v) in out.iter().enumerate() {
            parity.max_diff_onnxruntime = parity
                .max_diff_onnxruntime
                .max((v - pair.onnxruntime[k]).abs());
            parity.max_diff_torch = parity.max_diff_torch.max((v - pair.torch[k]).abs());
        }
        if j == 0 {
            let raw_path = ref_dir.join(&reference.input_f32);
            let raw = std::fs::read(&raw_path).map_err(|source| DlbvsError::CardIo {
                path: raw_path.clone(),
                source,
            })?;
            let expected: Vec<f32> = raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let shape = model.card.input_shape();
            if reference.input_shape != shape || expected.len() != shape.iter().product::<usize>() {
                return Err(DlbvsError::Card {
                    path: raw_path,
                    message: format!(
                        "reference input has shape {:?} ({} values), the model takes {shape:?}",
                        reference.input_shape,
                        expected.len()
                    ),
                });
            }
            let plane = expected.len() / 2;
            let mut mine = vec![0f32; expected.len()];
            preprocess_into(&target, &model.card, &mut mine[..plane]);
            preprocess_into(&current, &model.card, &mut mine[plane..]);
            parity.max_diff_input = mine
                .iter()
                .zip(&expected)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
        }
    }
    Ok(parity)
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
        let card = ModelCard {
            onnx: String::new(),
            image_width_px: 4,
            image_height_px: 2,
            downsample: 2,
            mean: 0.5,
            std: 0.25,
            label_k_per_m: 10.0,
            opset: 17,
            reference: None,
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
}
