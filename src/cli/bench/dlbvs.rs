//! `hvs bench dlbvs`: DLBVS inference latency per frame, tract against onnxruntime on the same
//! ONNX file in the same run (one thread each), interleaved run by run: onnxruntime serves one
//! run per request (`tools/hvs_tools/bench_ort.py --serve`), so a stall of the VM lands on both
//! series alike instead of on whichever block happened to run then.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Stdio};

use anyhow::{bail, Context, Result};

use hvs::core::dlbvs::{preprocess_reference_into, ModelSpec, Preprocess};
use hvs::io::model;
use hvs::io::report::percentile;

/// DLBVS inference latency: tract p50/p99 per frame vs onnxruntime (1 thread each),
/// interleaved run by run.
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

/// The onnxruntime server: one inference per request, its time in microseconds back.
struct Ort {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    runtime: String,
}

impl Ort {
    fn start(python: &str, onnx: &Path, shape: &str) -> Result<Self> {
        let mut child = std::process::Command::new(python)
            .args(["-m", "hvs_tools.bench_ort", "--serve", "--onnx"])
            .arg(std::fs::canonicalize(onnx)?)
            .args(["--shape", shape])
            .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools"))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("running {python} -m hvs_tools.bench_ort --serve"))?;
        let stdin = child.stdin.take().context("onnxruntime's stdin")?;
        let mut stdout = BufReader::new(child.stdout.take().context("onnxruntime's stdout")?);
        let mut ready = String::new();
        stdout.read_line(&mut ready)?;
        let ready: serde_json::Value = serde_json::from_str(&ready)
            .with_context(|| format!("onnxruntime baseline did not start: {ready:?}"))?;
        Ok(Self {
            runtime: ready["runtime"]
                .as_str()
                .unwrap_or("onnxruntime")
                .to_string(),
            child,
            stdin,
            stdout,
        })
    }

    /// One onnxruntime inference, timed by the server (us).
    fn run_once(&mut self) -> Result<f64> {
        writeln!(self.stdin, "run")?;
        self.stdin.flush()?;
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("the onnxruntime baseline ended early");
        }
        line.trim()
            .parse()
            .with_context(|| format!("onnxruntime baseline answered {line:?}"))
    }

    fn finish(self) -> Result<()> {
        let Self {
            mut child, stdin, ..
        } = self;
        drop(stdin);
        let status = child.wait()?;
        if !status.success() {
            bail!("onnxruntime baseline exited with {status}");
        }
        Ok(())
    }
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

pub fn run(args: Args) -> Result<()> {
    let Args { card, runs, python } = args;
    if runs == 0 {
        bail!("--runs 0: at least one run");
    }
    let card_path = card.as_path();
    let card = model::load_card(card_path)?;
    let mut loaded = model::load(card_path, card.image_width_px, card.image_height_px)?;
    let shape = card.spec().input_shape().map(|v| v.to_string()).join(",");
    let mut ort = Ort::start(&python, &loaded.onnx_path, &shape)?;
    let model = &mut loaded.model;
    let n = (card.image_width_px * card.image_height_px * 3) as usize;
    let a: Vec<u8> = (0..n).map(|i| (i * 7 % 251) as u8).collect();
    let b: Vec<u8> = (0..n).map(|i| (i * 13 % 253) as u8).collect();
    for _ in 0..50 {
        model.infer(&a, &b)?;
    }
    let (mut pre_us, mut t_us, mut o_us) = (
        Vec::with_capacity(runs),
        Vec::with_capacity(runs),
        Vec::with_capacity(runs),
    );
    for k in 0..runs {
        // Alternate which goes first, so neither always follows the other's cache traffic.
        if k % 2 == 1 {
            o_us.push(ort.run_once()?);
        }
        let t0 = std::time::Instant::now();
        model.load_input(&a, &b)?;
        let t1 = std::time::Instant::now();
        std::hint::black_box(model.run_loaded()?);
        pre_us.push((t1 - t0).as_secs_f64() * 1e6);
        t_us.push(t1.elapsed().as_secs_f64() * 1e6);
        if k % 2 == 0 {
            o_us.push(ort.run_once()?);
        }
    }
    let runtime = ort.runtime.clone();
    ort.finish()?;
    let (one_pass_us, reference_us) = preprocessing_us(&card.spec(), &b, runs)?;
    let (pre_us, t_us, o_us) = (sorted(pre_us), sorted(t_us), sorted(o_us));
    let (p50, p99) = (percentile(&t_us, 50.0), percentile(&t_us, 99.0));
    let (o50, o99) = (percentile(&o_us, 50.0), percentile(&o_us, 99.0));
    println!(
        "pre-processing (the current 224x224 image -> input tensor; the target stays cached), {runs} runs: p50 {:.0} us, p99 {:.0} us",
        percentile(&pre_us, 50.0),
        percentile(&pre_us, 99.0)
    );
    println!(
        "tract 0.23 (inference only), {runs} runs interleaved with onnxruntime's: p50 {p50:.0} us, p99 {p99:.0} us, max {:.0} us",
        t_us[t_us.len() - 1]
    );
    println!(
        "{runtime} (inference only), {runs} runs: p50 {o50:.0} us, p99 {o99:.0} us, max {:.0} us",
        o_us[o_us.len() - 1]
    );
    println!(
        "ratio tract / onnxruntime: p50 {:.2}x, p99 {:.2}x",
        p50 / o50,
        p99 / o99
    );
    let (r50, c50) = (
        percentile(&reference_us, 50.0),
        percentile(&one_pass_us, 50.0),
    );
    println!(
        "pre-processing alone, {runs} runs interleaved: one pass p50 {c50:.0} us, p99 {:.0} us; the first-written per-value pass p50 {r50:.0} us, p99 {:.0} us ({:.2}x); tensors identical to the bit",
        percentile(&one_pass_us, 99.0),
        percentile(&reference_us, 99.0),
        c50 / r50
    );
    Ok(())
}

/// One image's pre-processing, the one pass ([`Preprocess`]) against the first-written
/// per-value pass in the same run, alternating which goes first; checks they agree to the bit.
fn preprocessing_us(spec: &ModelSpec, rgb: &[u8], runs: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let mut pre = Preprocess::new(spec);
    let len = spec.input_shape().iter().product::<usize>() / 2;
    let (mut a, mut b) = (vec![0f32; len], vec![0f32; len]);
    let times = super::interleaved_us(
        runs,
        || pre.run(std::hint::black_box(rgb), &mut a),
        || preprocess_reference_into(std::hint::black_box(rgb), spec, &mut b),
    );
    if a.iter().zip(&b).any(|(x, y)| x.to_bits() != y.to_bits()) {
        bail!("the one-pass pre-processing differs from the reference");
    }
    Ok(times)
}
