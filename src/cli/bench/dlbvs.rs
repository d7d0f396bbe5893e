//! `hvs bench dlbvs`: DLBVS inference latency per frame, tract against onnxruntime on the same
//! ONNX file in the same run (one thread each).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use hvs::io::model;
use hvs::io::report::percentile;

/// DLBVS inference latency: tract p50/p99 per frame vs onnxruntime (1 thread each).
#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, default_value = "models/dlbvs.json")]
    pub card: PathBuf,
    #[arg(long, default_value_t = 1000)]
    pub runs: usize,
    /// Python interpreter that has onnxruntime.
    #[arg(long, default_value = "python3")]
    pub python: String,
}

pub fn run(args: Args) -> Result<()> {
    let Args { card, runs, python } = args;
    let (card_path, python) = (card.as_path(), python.as_str());
    let card = model::load_card(card_path)?;
    let mut loaded = model::load(card_path, card.image_width_px, card.image_height_px)?;
    let model = &mut loaded.model;
    let n = (card.image_width_px * card.image_height_px * 3) as usize;
    let a: Vec<u8> = (0..n).map(|i| (i * 7 % 251) as u8).collect();
    let b: Vec<u8> = (0..n).map(|i| (i * 13 % 253) as u8).collect();
    for _ in 0..50 {
        model.infer(&a, &b)?;
    }
    let mut pre_us = Vec::with_capacity(runs);
    let mut t_us = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = std::time::Instant::now();
        model.load_input(&a, &b)?;
        let t1 = std::time::Instant::now();
        std::hint::black_box(model.run_loaded()?);
        pre_us.push((t1 - t0).as_secs_f64() * 1e6);
        t_us.push(t1.elapsed().as_secs_f64() * 1e6);
    }
    t_us.sort_by(f64::total_cmp);
    pre_us.sort_by(f64::total_cmp);
    let (p50, p99) = (percentile(&t_us, 50.0), percentile(&t_us, 99.0));
    println!(
        "pre-processing (the current 224x224 image -> input tensor; the target stays cached), {runs} runs: p50 {:.0} us, p99 {:.0} us",
        percentile(&pre_us, 50.0),
        percentile(&pre_us, 99.0)
    );
    println!(
        "tract 0.23 (inference only), {runs} runs: p50 {:.0} us, p99 {:.0} us, max {:.0} us",
        p50,
        p99,
        t_us.last().copied().unwrap_or(f64::NAN)
    );
    let shape = card.spec().input_shape().map(|v| v.to_string()).join(",");
    let out = std::process::Command::new(python)
        .args(["-m", "hvs_tools.bench_ort", "--onnx"])
        .arg(std::fs::canonicalize(&loaded.onnx_path)?)
        .args(["--shape", &shape, "--runs", &runs.to_string()])
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools"))
        .output()
        .with_context(|| format!("running {python} -m hvs_tools.bench_ort"))?;
    if !out.status.success() {
        bail!(
            "onnxruntime baseline failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let ort: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let (o50, o99) = (
        ort["p50_us"].as_f64().unwrap_or(f64::NAN),
        ort["p99_us"].as_f64().unwrap_or(f64::NAN),
    );
    println!(
        "{} (inference only), {runs} runs: p50 {o50:.0} us, p99 {o99:.0} us",
        ort["runtime"].as_str().unwrap_or("onnxruntime")
    );
    println!(
        "ratio tract / onnxruntime: p50 {:.2}x, p99 {:.2}x",
        p50 / o50,
        p99 / o99
    );
    Ok(())
}
