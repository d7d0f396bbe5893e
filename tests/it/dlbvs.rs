//! The committed DLBVS model through tract: start-up checks (missing, corrupt, wrong-size model
//! fail with a clear error), parity with the exporter's references, and DLBVS alone in the
//! lockstep simulator.

use crate::common;

use std::path::{Path, PathBuf};

use hvs::config::{Method, Scenario};
use hvs::core::dlbvs::DlbvsError;
use hvs::core::hybrid::MethodId;
use hvs::io::model::{self, LoadedModel, ModelError};
use hvs::sim::lockstep::Lockstep;
use hvs::sim::runs as sim;

fn card() -> PathBuf {
    common::repo().join("models/dlbvs.json")
}

/// A copy of the committed card and model in a temporary folder, the card edited by `edit`.
fn copy_model(tag: &str, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let dir = common::tmpdir(tag);
    let mut value: serde_json::Value = serde_json::from_slice(&common::read(&card())).unwrap();
    let onnx = value["onnx"].as_str().unwrap().to_string();
    std::fs::copy(common::repo().join("models").join(&onnx), dir.join(&onnx)).unwrap();
    edit(&mut value);
    let path = dir.join("dlbvs.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&value).unwrap()).unwrap();
    path
}

fn load(path: &Path) -> Result<LoadedModel, ModelError> {
    model::load(path, 224, 224)
}

#[test]
fn committed_model_matches_the_exporter_references() {
    let mut model = load(&card()).expect("committed model loads");
    let p = model::check_parity(&mut model).unwrap();
    println!("{p:?}");
    assert!(p.pairs >= 3);
    assert!(p.max_diff_onnxruntime <= 1e-4, "{p:?}");
    assert!(p.max_diff_torch <= 1e-4, "{p:?}");
    assert!(
        p.max_diff_input <= 1e-6,
        "pre-processing differs from training: {p:?}"
    );
}

#[test]
fn inference_is_deterministic() {
    let mut model = load(&card()).unwrap().model;
    let a: Vec<u8> = (0..224 * 224 * 3).map(|i| (i * 7 % 251) as u8).collect();
    let b: Vec<u8> = (0..224 * 224 * 3).map(|i| (i * 13 % 253) as u8).collect();
    let first = model.infer(&a, &b).unwrap();
    assert_eq!(first, model.infer(&a, &b).unwrap());
    assert!(first.iter().all(|v| v.is_finite()));
}

/// The model keeps the pre-processed target between frames; switching targets back and forth
/// gives exactly what a fresh model gives for each pair.
#[test]
fn a_cached_target_gives_the_same_output_as_a_fresh_model() {
    let mut model = load(&card()).unwrap().model;
    let img = |k: usize| -> Vec<u8> { (0..224 * 224 * 3).map(|i| ((i * k) % 251) as u8).collect() };
    let (t1, t2, c1, c2) = (img(7), img(11), img(13), img(17));
    let fresh = |t: &[u8], c: &[u8]| load(&card()).unwrap().model.infer(t, c).unwrap();
    for (t, c) in [(&t1, &c1), (&t1, &c2), (&t2, &c2), (&t1, &c1), (&t2, &c1)] {
        assert_eq!(model.infer(t, c).unwrap(), fresh(t, c));
    }
}

/// A `zero_at_target` card: every output is the network's output minus its output for
/// (target, target), computed once per target, so (target, target) gives exactly zero; with
/// targets switched back and forth, each pair gives what a fresh model gives.
#[test]
fn a_zero_at_target_model_is_exactly_zero_where_the_images_agree() {
    let zero_card = copy_model("zero-at-target", |v| v["zero_at_target"] = true.into());
    let raw_card = copy_model("raw-output", |v| v["zero_at_target"] = false.into());
    let mut raw = load(&raw_card).unwrap().model;
    let mut zero = load(&zero_card).unwrap().model;
    assert!(zero.spec.zero_at_target && !raw.spec.zero_at_target);
    let img = |k: usize| -> Vec<u8> { (0..224 * 224 * 3).map(|i| ((i * k) % 251) as u8).collect() };
    let (t1, t2, c1) = (img(7), img(11), img(13));
    for (t, c) in [(&t1, &c1), (&t2, &c1), (&t1, &t1), (&t2, &t2), (&t1, &c1)] {
        let (r, r0) = (raw.infer(t, c).unwrap(), raw.infer(t, t).unwrap());
        assert_ne!(r0, [0.0, 0.0], "the raw network is not zero at the target");
        let z = zero.infer(t, c).unwrap();
        assert_eq!(z, [r[0] - r0[0], r[1] - r0[1]]);
        let fresh = load(&zero_card).unwrap().model.infer(t, c).unwrap();
        assert_eq!(z, fresh);
    }
    assert_eq!(zero.infer(&t2, &t2).unwrap(), [0.0, 0.0]);
}

/// Setting the target ahead (start-up) computes what the first frame would otherwise compute:
/// the outputs are those of a model that saw the target only with the frame; a target image of
/// the wrong size is refused and the loaded target stays in use.
#[test]
fn a_target_set_ahead_gives_the_same_outputs() {
    let zero_card = copy_model("zero-at-target-ahead", |v| {
        v["zero_at_target"] = true.into()
    });
    let img = |k: usize| -> Vec<u8> { (0..224 * 224 * 3).map(|i| ((i * k) % 251) as u8).collect() };
    let (t1, t2, c1) = (img(7), img(11), img(13));
    let mut ahead = load(&zero_card).unwrap().model;
    ahead.set_target(&t1).unwrap();
    let err = ahead.set_target(&t2[..100]).unwrap_err();
    assert!(
        matches!(err, DlbvsError::ImageSize { got: 100, .. }),
        "{err}"
    );
    let lazy = load(&zero_card).unwrap().model.infer(&t1, &c1).unwrap();
    assert_eq!(ahead.infer(&t1, &c1).unwrap(), lazy);
    ahead.set_target(&t2).unwrap();
    let lazy2 = load(&zero_card).unwrap().model.infer(&t2, &c1).unwrap();
    assert_eq!(ahead.infer(&t2, &c1).unwrap(), lazy2);
    assert_eq!(ahead.infer(&t2, &t2).unwrap(), [0.0, 0.0]);
}

/// `hvs bench dlbvs` runs tract and onnxruntime interleaved on the committed model (a few runs:
/// this checks the two work together, not their speed).
#[test]
fn the_inference_bench_interleaves_tract_and_onnxruntime() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["bench", "dlbvs", "--runs", "5", "--card"])
        .arg(card())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("5 runs interleaved with onnxruntime's"),
        "{text}"
    );
    assert!(
        text.contains("onnxruntime 1.") && text.contains("ratio tract / onnxruntime"),
        "{text}"
    );
}

#[test]
fn missing_model_fails_at_start_up() {
    let path = copy_model("missing-onnx", |v| v["onnx"] = "nowhere.onnx".into());
    let err = load(&path).unwrap_err();
    assert!(matches!(err, ModelError::Onnx { .. }));
    assert!(err.to_string().contains("nowhere.onnx"), "{err}");
    let err = load(Path::new("/nonexistent/dlbvs.json")).unwrap_err();
    assert!(err.to_string().contains("/nonexistent/dlbvs.json"), "{err}");
}

#[test]
fn corrupt_model_fails_at_start_up() {
    let path = copy_model("corrupt", |_| {});
    let onnx = path.parent().unwrap().join("dlbvs.onnx");
    let mut bytes = common::read(&onnx);
    bytes.truncate(bytes.len() / 3);
    std::fs::write(&onnx, bytes).unwrap();
    let err = load(&path).unwrap_err();
    assert!(matches!(err, ModelError::Onnx { .. }), "{err}");
    assert!(err.to_string().contains("dlbvs.onnx"), "{err}");
}

#[test]
fn wrong_shape_fails_at_start_up() {
    // A card for another image size: refused before tract runs.
    let path = copy_model("size", |v| v["image_width_px"] = 448.into());
    let err = load(&path).unwrap_err();
    assert!(matches!(err, ModelError::ImageSize { .. }), "{err}");
    // A card whose input size does not match the network: tract refuses the fixed shape.
    let path = copy_model("shape", |v| v["downsample"] = 1.into());
    let err = load(&path).unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::Onnx { .. }
                | ModelError::Run {
                    source: DlbvsError::OutputShape { .. },
                    ..
                }
        ),
        "{err}"
    );
    // A nonsense normalisation is refused with the field named.
    let path = copy_model("std", |v| v["std"] = 0.0.into());
    assert!(load(&path).unwrap_err().to_string().contains("std"));
    // A reduction that does not divide the size it reduces: the field, its value and the size.
    let path = copy_model("s2d", |v| v["space_to_depth"] = 3.into());
    let err = load(&path).unwrap_err().to_string();
    assert!(
        err.contains("`space_to_depth` = 3") && err.contains("112x112"),
        "{err}"
    );
    let path = copy_model("downsample-zero", |v| v["downsample"] = 0.into());
    let err = load(&path).unwrap_err().to_string();
    assert!(
        err.contains("`downsample` = 0") && err.contains("224x224"),
        "{err}"
    );
}

/// DLBVS alone from every start of `file`, a short version of it (`iterations` of its 300:
/// DLBVS alone is within the tolerance by iteration 35 from Scenario 1's starts, `hvs sim`
/// runs the full scenario), ends within `tolerance_mm` and applies nothing but DLBVS.
fn assert_scenario_reaches(file: &str, iterations: u32, tolerance_mm: f64) {
    let mut scenario = Scenario::load(&common::scenario(file)).unwrap();
    assert!(iterations <= scenario.spec.iterations);
    scenario.spec.iterations = iterations;
    let mut lockstep = Lockstep::new(&scenario, Method::Dlbvs).unwrap();
    for spec in sim::run_specs(&scenario) {
        let result = sim::run(&mut lockstep, &scenario, &spec, |_| {}).unwrap();
        let best = result
            .rows
            .iter()
            .map(|r| (nalgebra::Vector2::from(r.q_mm) - spec.target_q_mm).amax())
            .fold(f64::INFINITY, f64::min)
            .min(result.metrics.final_q_error_mm);
        println!(
            "{file} start {:?} target {:?}: final {:.3} mm, best {best:.3} mm",
            spec.start_q_mm, spec.target_q_mm, result.metrics.final_q_error_mm
        );
        assert!(
            result.metrics.final_q_error_mm <= tolerance_mm,
            "{file}: start {:?} -> target {:?}: |q - q*|_inf = {} mm after {} iterations",
            spec.start_q_mm,
            spec.target_q_mm,
            result.metrics.final_q_error_mm,
            scenario.spec.iterations
        );
        assert!(result
            .rows
            .iter()
            .all(|r| r.applied == Some(MethodId::Dlbvs) || r.detail.starts_with("dlbvs")));
    }
}

#[test]
fn dlbvs_alone_reaches_the_target_from_the_scenario1_starts() {
    assert_scenario_reaches("dlbvs-scenario1.toml", 100, 0.5);
}

#[test]
fn dlbvs_alone_reaches_the_target_through_the_occlusion() {
    // The occlusion covers iterations 50-80: 70 iterations after it.
    assert_scenario_reaches("dlbvs-occlusion.toml", 150, 0.5);
}

#[test]
fn dlbvs_alone_reaches_10_random_targets() {
    assert_scenario_reaches("dlbvs-random-targets.toml", 120, 0.5);
}
