//! `hvs model-check`: the DLBVS model through tract against the exporter's references.

use std::path::PathBuf;

use anyhow::{bail, Result};

/// Check a DLBVS model: load it through tract, run the exporter's reference pairs, compare
/// with onnxruntime and torch, and compare the pre-processing. Fails above the tolerance.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model card (JSON) next to the ONNX file.
    #[arg(long, default_value = "models/dlbvs.json")]
    pub card: PathBuf,
    /// Largest allowed |tract - onnxruntime|.
    #[arg(long, default_value_t = 1e-4)]
    pub tolerance: f32,
}

pub fn run(args: Args) -> Result<()> {
    let Args { card, tolerance } = args;
    let card = card.as_path();
    let c = hvs::io::model::load_card(card)?;
    let mut model = hvs::io::model::load(card, c.image_width_px, c.image_height_px)?;
    let p = hvs::io::model::check_parity(&mut model)?;
    println!(
        "{}: {} reference pairs; max |tract - onnxruntime| = {:.3e}, max |tract - torch| = {:.3e}, \
max |pre-processing difference| = {:.3e}",
        model.onnx_path.display(),
        p.pairs,
        p.max_diff_onnxruntime,
        p.max_diff_torch,
        p.max_diff_input
    );
    if p.pairs == 0 || p.max_diff_onnxruntime > tolerance || p.max_diff_input > 1e-6 {
        bail!("parity check failed (tolerance {tolerance:e}, pre-processing 1e-6)");
    }
    Ok(())
}
