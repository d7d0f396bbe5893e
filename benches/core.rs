//! Core benchmarks at 224x224 (criterion, one thread): render, features + SAD, the IBVS law, and
//! one controller iteration of the lockstep loop per method (Table 2's iteration time without
//! the simulated camera; DLBVS alone is the baseline HVS is compared with in the same run).
//! Targets (issue 2): render <= 5 ms, features + SAD <= 0.3 ms, IBVS law <= 20 us; (issue 4): HVS
//! controller iteration below DLBVS's.

use std::hint::black_box;
use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use hvs::config::Config;
use hvs::core::features::{FeatureDetector, FeatureParams};
use hvs::core::ibvs::Ibvs;
use hvs::core::kinematics::{Tdcr, TendonMm};
use hvs::core::lens::LensCamera;
use hvs::core::render::{Light, Renderer};
use hvs::core::sad::sad;

fn setup() -> (Config, Tdcr, LensCamera, Renderer, Light) {
    let cfg = Config::load_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config"))
        .expect("rt-config loads");
    let robot = Tdcr::from(&cfg.robot);
    let camera = cfg.camera.lens();
    let renderer = cfg.renderer();
    let light = Light::from(&cfg.scene.light);
    (cfg, robot, camera, renderer, light)
}

fn benches(c: &mut Criterion) {
    let (cfg, robot, camera, mut renderer, light) = setup();
    let q = TendonMm::new(1.2, -0.8);
    let mut frame = vec![0u8; renderer.frame_len()];
    let mut target = vec![0u8; renderer.frame_len()];
    renderer.render(&robot.camera_pose(&TendonMm::zeros()), &light, &mut target);

    c.bench_function("render_224x224", |b| {
        let pose = robot.camera_pose(&q);
        b.iter(|| renderer.render(black_box(&pose), &light, black_box(&mut frame)))
    });
    c.bench_function("render_224x224_bent_-10_9", |b| {
        let pose = robot.camera_pose(&TendonMm::new(-10.0, 9.0));
        let mut bent = vec![0u8; renderer.frame_len()];
        b.iter(|| renderer.render(black_box(&pose), &light, black_box(&mut bent)))
    });

    // The same view through the calibrated wide-angle lens (rt-config/lenses/): rays from the
    // lens's table, edges supersampled through its inverse.
    let mut lens_cfg = cfg.clone();
    lens_cfg.camera = hvs::config::CameraConfig::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config/lenses/camera-wide-110.toml"),
    )
    .expect("the lens camera loads");
    let mut lens_renderer = lens_cfg.renderer();
    c.bench_function("render_224x224_lens_wide_110", |b| {
        let pose = robot.camera_pose(&q);
        b.iter(|| lens_renderer.render(black_box(&pose), &light, black_box(&mut frame)))
    });

    renderer.render(&robot.camera_pose(&q), &light, &mut frame);
    let mut detector = FeatureDetector::new(
        FeatureParams::from(&cfg.controller.features),
        camera.width_px,
        camera.height_px,
    );
    c.bench_function("sad_224x224", |b| {
        b.iter(|| sad(black_box(&target), black_box(&frame)))
    });
    c.bench_function("features_224x224", |b| {
        b.iter(|| detector.detect(black_box(&frame)))
    });
    c.bench_function("features_plus_sad_224x224", |b| {
        b.iter(|| {
            let s = sad(black_box(&target), black_box(&frame));
            let d = detector.detect(black_box(&frame));
            black_box((s, d))
        })
    });

    let current = detector.detect(&frame).expect("block visible");
    let desired = detector.detect(&target).expect("block visible");
    let ibvs = Ibvs::new((&cfg.controller.ibvs).into(), camera);
    c.bench_function("ibvs_law", |b| {
        b.iter(|| {
            ibvs.step(
                &robot,
                black_box(&q),
                black_box(&current),
                black_box(&desired),
            )
        })
    });
}

/// One controller iteration (SAD, features, estimator(s), arbiter) on a freshly captured frame
/// near the target, where Algorithm 1 hands HVS to IBVS; the capture is not timed.
fn controller_iteration(c: &mut Criterion) {
    use hvs::config::{Method, Scenario};
    use hvs::sim::lockstep::Lockstep;
    use hvs::sim::runs::{RunKind, RunSpec};
    let file =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config/scenarios/scenario2-table2.toml");
    let scenario = Scenario::load(&file).expect("scenario loads");
    let spec = RunSpec {
        index: 0,
        kind: RunKind::Fixed,
        start_q_mm: TendonMm::new(1.2, -0.8),
        target_q_mm: TendonMm::zeros(),
    };
    for method in [Method::Hvs, Method::Dlbvs] {
        let mut sim = Lockstep::new(&scenario, method).expect("simulator builds");
        c.bench_function(&format!("controller_iteration_{}", method.name()), |b| {
            b.iter_custom(|iters| {
                let mut total = std::time::Duration::ZERO;
                for _ in 0..iters {
                    let mut run = sim.start(&spec).expect("target view has features");
                    run.capture().expect("a raw frame");
                    let t0 = std::time::Instant::now();
                    black_box(run.control());
                    total += t0.elapsed();
                }
                total
            })
        });
    }
}

criterion_group!(core, benches, controller_iteration);
criterion_main!(core);
