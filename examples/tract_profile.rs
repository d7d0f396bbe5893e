//! Per-operator time of an ONNX model in tract (one thread), for choosing network layers that
//! tract runs well. `cargo run --release --example tract_profile -- MODEL.onnx [RUNS] [SHAPE]`;
//! input SHAPE float32 (comma-separated, default 1,6,112,112; a card's space-to-depth models
//! take 1,96,28,28).
use std::collections::BTreeMap;
use std::time::Instant;
use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).expect("usage: tract_profile MODEL.onnx [RUNS]");
    let runs: usize = args
        .get(2)
        .map_or(300, |s| s.parse().expect("RUNS: a count"));
    let shape: Vec<usize> = args
        .get(3)
        .map_or("1,6,112,112", String::as_str)
        .split(',')
        .map(|v| v.parse().expect("SHAPE: comma-separated sizes"))
        .collect();
    let plan = tract_onnx::onnx()
        .model_for_path(path)?
        .with_input_fact(0, f32::fact(&shape).into())?
        .into_optimized()?
        .into_runnable()?;
    let mut state = TypedSimpleState::new(&plan)?;
    let input: TValue = Tensor::zero::<f32>(&shape)?.into();
    for _ in 0..30 {
        state.run(tvec!(input.clone()))?;
    }
    let mut per_node: BTreeMap<usize, (String, f64)> = BTreeMap::new();
    let t0 = Instant::now();
    for _ in 0..runs {
        state.run_plan_with_eval(tvec!(input.clone()), |ctx, st, node, inputs| {
            let t = Instant::now();
            let out = tract_onnx::tract_core::plan::eval(ctx, st, node, inputs);
            let e = per_node
                .entry(node.id)
                .or_insert_with(|| (format!("{} {}", node.op().name(), node.name), 0.0));
            e.1 += t.elapsed().as_secs_f64();
            out
        })?;
    }
    let total = t0.elapsed().as_secs_f64() / runs as f64 * 1e6;
    let mut rows: Vec<_> = per_node.into_values().collect();
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("{path}: {total:.0} us per run ({runs} runs)");
    for (name, s) in rows.iter().take(25) {
        println!("{:8.1} us  {name}", s / runs as f64 * 1e6);
    }
    Ok(())
}
