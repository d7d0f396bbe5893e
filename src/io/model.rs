//! DLBVS model files: the model card (`models/*.json`), the ONNX network it names, and the
//! exporter's parity references. Loading reads the files, fixes the input shape and lets tract
//! optimise the network once; the core's [`DlbvsModel`] then runs it.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use tract_onnx::prelude::*;

use crate::config::Config;
use crate::core::dlbvs::{preprocess_into, DlbvsError, DlbvsModel, ModelSpec};
use crate::core::estimators::Estimators;
use crate::core::lens::{CameraRecord, LensCamera};

/// A model card (`models/dlbvs.json`, written by `tools/hvs_tools/export.py`).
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
    /// The estimate is `net(target, current) - net(target, target)` (trained that way): zero
    /// where the images agree. Absent in older cards: the network's output as it is.
    #[serde(default)]
    pub zero_at_target: bool,
    /// Space-to-depth factor of the ONNX input (done by the pre-processing); absent in older
    /// cards: 1, plain NCHW.
    #[serde(default = "one")]
    pub space_to_depth: u32,
    /// The camera the training images came through (from the dataset's meta.json); absent in
    /// cards made before lenses.
    #[serde(default)]
    pub camera: Option<CameraRecord>,
}

impl ModelCard {
    /// Why this network may not suit `camera` (another lens, or none recorded), or None.
    pub fn camera_mismatch(&self, camera: &LensCamera) -> Option<String> {
        match &self.camera {
            None => Some("the card records no camera (made before cards recorded one)".into()),
            Some(trained) => trained
                .difference(&CameraRecord::of(camera))
                .map(|d| format!("trained for another camera: {d} (card vs camera.toml)")),
        }
    }
}

fn one() -> u32 {
    1
}

impl ModelCard {
    /// The numbers the core needs.
    pub fn spec(&self) -> ModelSpec {
        ModelSpec {
            image_width_px: self.image_width_px,
            image_height_px: self.image_height_px,
            downsample: self.downsample,
            mean: self.mean,
            std: self.std,
            label_k_per_m: self.label_k_per_m,
            zero_at_target: self.zero_at_target,
            space_to_depth: self.space_to_depth,
        }
    }
}

/// A model file could not be used; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: cannot read")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a valid model card or reference file")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {message}")]
    Field { path: PathBuf, message: String },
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
    #[error("{path}: cannot load the ONNX model")]
    Onnx {
        path: PathBuf,
        #[source]
        source: TractError,
    },
    #[error("{path}: the model does not run")]
    Run {
        path: PathBuf,
        #[source]
        source: DlbvsError,
    },
    #[error("{path}: cannot read the reference image")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
}

fn read(path: &Path) -> Result<Vec<u8>, ModelError> {
    std::fs::read(path).map_err(|source| ModelError::Read {
        path: path.to_path_buf(),
        source,
    })
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ModelError> {
    serde_json::from_slice(&read(path)?).map_err(|source| ModelError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a model card (JSON) and checks its numbers.
pub fn load_card(card_path: &Path) -> Result<ModelCard, ModelError> {
    let card: ModelCard = read_json(card_path)?;
    let bad = |message: String| ModelError::Field {
        path: card_path.to_path_buf(),
        message,
    };
    // Each reduction (`downsample`, then `space_to_depth`) must divide the size it reduces.
    let (mut w, mut h) = (card.image_width_px, card.image_height_px);
    for (field, factor, of) in [
        ("downsample", card.downsample, "the image size"),
        (
            "space_to_depth",
            card.space_to_depth,
            "the network's input size",
        ),
    ] {
        if factor == 0 || !w.is_multiple_of(factor) || !h.is_multiple_of(factor) {
            return Err(bad(format!(
                "field `{field}` = {factor} must divide {of} {w}x{h}"
            )));
        }
        (w, h) = (w / factor, h / factor);
    }
    let max = crate::core::dlbvs::preprocess::MAX_DOWNSAMPLE;
    if card.downsample > max {
        return Err(bad(format!(
            "field `downsample` = {}: at most {max} (its box sums are 16-bit)",
            card.downsample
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

/// A loaded model and the card it came from.
#[derive(Debug)]
pub struct LoadedModel {
    pub card: ModelCard,
    pub card_path: PathBuf,
    /// The ONNX file the card names.
    pub onnx_path: PathBuf,
    pub model: DlbvsModel,
}

/// Loads the model card `card_path` and the ONNX file it names (relative to the card), checks
/// it against the camera image size, fixes the input shape and optimises once.
pub fn load(
    card_path: &Path,
    image_width_px: u32,
    image_height_px: u32,
) -> Result<LoadedModel, ModelError> {
    let card = load_card(card_path)?;
    if card.image_width_px != image_width_px || card.image_height_px != image_height_px {
        return Err(ModelError::ImageSize {
            path: card_path.to_path_buf(),
            card_w: card.image_width_px,
            card_h: card.image_height_px,
            cam_w: image_width_px,
            cam_h: image_height_px,
        });
    }
    let onnx_path = card_path
        .parent()
        .unwrap_or(Path::new("."))
        .join(&card.onnx);
    let onnx_err = |source| ModelError::Onnx {
        path: onnx_path.clone(),
        source,
    };
    let spec = card.spec();
    let plan = tract_onnx::onnx()
        .model_for_path(&onnx_path)
        .and_then(|m| m.with_input_fact(0, f32::fact(spec.input_shape()).into()))
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .map_err(onnx_err)?;
    let model = DlbvsModel::new(plan, spec).map_err(|source| ModelError::Run {
        path: onnx_path.clone(),
        source,
    })?;
    Ok(LoadedModel {
        card,
        card_path: card_path.to_path_buf(),
        onnx_path,
        model,
    })
}

/// The estimators of `cfg`; the DLBVS model named in `controller.toml` is loaded (and
/// optimised) once when `with_dlbvs`.
pub fn load_estimators(cfg: &Config, with_dlbvs: bool) -> Result<Estimators, ModelError> {
    let params = cfg.estimator_params();
    let dlbvs = if with_dlbvs {
        let card = cfg.dir.join(&cfg.controller.dlbvs.model_card);
        let loaded = load(&card, params.camera.width_px, params.camera.height_px)?;
        // A network through another lens still runs (a what-if, or a lens close enough): warned
        // with the difference, as the held-out error in the card is not this camera's.
        if let Some(why) = loaded.card.camera_mismatch(&cfg.camera.lens()) {
            tracing::warn!("{}: {why}", card.display());
        }
        Some(loaded.model)
    } else {
        None
    };
    Ok(Estimators::new(params, dlbvs))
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

fn read_png(path: &Path) -> Result<Vec<u8>, ModelError> {
    let img = image::open(path).map_err(|source| ModelError::Image {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(img.to_rgb8().into_raw())
}

/// Largest |Rust pre-processing - Python's| of a pair against the exporter's stored tensor.
fn input_parity(
    spec: &ModelSpec,
    raw_path: &Path,
    reference: &Reference,
    target: &[u8],
    current: &[u8],
) -> Result<f32, ModelError> {
    let expected: Vec<f32> = read(raw_path)?
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let shape = spec.input_shape();
    if reference.input_shape != shape || expected.len() != shape.iter().product::<usize>() {
        return Err(ModelError::Field {
            path: raw_path.to_path_buf(),
            message: format!(
                "reference input has shape {:?} ({} values), the model takes {shape:?}",
                reference.input_shape,
                expected.len()
            ),
        });
    }
    let plane = expected.len() / 2;
    let mut mine = vec![0f32; expected.len()];
    preprocess_into(target, spec, &mut mine[..plane]);
    preprocess_into(current, spec, &mut mine[plane..]);
    Ok(mine
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max))
}

/// Runs the model on the exporter's reference pairs and compares outputs and pre-processing.
pub fn check_parity(m: &mut LoadedModel) -> Result<Parity, ModelError> {
    let dir = m.card_path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let ref_rel = m.card.reference.clone().ok_or_else(|| ModelError::Field {
        path: m.card_path.clone(),
        message: "field `reference` is missing: no parity references".into(),
    })?;
    let ref_path = dir.join(ref_rel);
    let ref_dir = ref_path.parent().unwrap_or(&dir).to_path_buf();
    let reference: Reference = read_json(&ref_path)?;
    let mut parity = Parity {
        pairs: reference.pairs.len(),
        max_diff_onnxruntime: 0.0,
        max_diff_torch: 0.0,
        max_diff_input: 0.0,
    };
    for (j, pair) in reference.pairs.iter().enumerate() {
        let target = read_png(&ref_dir.join(&pair.target_png))?;
        let current = read_png(&ref_dir.join(&pair.current_png))?;
        let out = m
            .model
            .infer(&target, &current)
            .map_err(|source| ModelError::Run {
                path: m.onnx_path.clone(),
                source,
            })?;
        for (k, v) in out.iter().enumerate() {
            parity.max_diff_onnxruntime = parity
                .max_diff_onnxruntime
                .max((v - pair.onnxruntime[k]).abs());
            parity.max_diff_torch = parity.max_diff_torch.max((v - pair.torch[k]).abs());
        }
        if j == 0 {
            let raw_path = ref_dir.join(&reference.input_f32);
            parity.max_diff_input =
                input_parity(&m.model.spec, &raw_path, &reference, &target, &current)?;
        }
    }
    Ok(parity)
}
