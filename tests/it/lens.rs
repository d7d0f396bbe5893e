//! The lockstep simulator through a calibrated wide-angle lens (rt-config/lenses/, barrel
//! k1 = -0.3): the renderer draws what the lens shows, IBVS undistorts the corners, and HVS
//! completes Scenario 1 through it.

use crate::common;

use hvs::config::{CameraConfig, Config, Method, Scenario};
use hvs::core::hybrid::MethodId;
use hvs::core::kinematics::TendonMm;
use hvs::sim::lockstep::Lockstep;
use hvs::sim::runs as sim;

fn lens_config() -> Config {
    let mut cfg = Config::load_dir(&common::config_dir()).unwrap();
    cfg.camera =
        CameraConfig::load(&common::config_dir().join("lenses/camera-wide-110.toml")).unwrap();
    cfg
}

#[test]
fn the_renderer_draws_the_block_where_the_lens_projects_it() {
    let mut w = common::World::from_config(&lens_config());
    let pinhole = w.camera.ideal();
    let (mut lens_matters, mut worst) = (0.0f64, 0.0f64);
    for q in [(0.0, 0.0), (1.5, -1.0), (-2.0, 2.5)] {
        let q = TendonMm::new(q.0, q.1);
        w.render(&q);
        let found = w.detector.detect(&w.rgb).expect("the block is in view");
        let found = found.matched_to(&hvs::core::features::Corners(w.true_corners(&q).unwrap()));
        let pose = w.robot.camera_pose(&q);
        let world = w.renderer.scene().block_corners_mm();
        for (p, f) in world.iter().zip(found.0.iter()) {
            let p_cam = pose.inverse_transform_point(p);
            let truth = w.camera.project(&p_cam).unwrap();
            // The detector fits each edge's line to its points undistorted: the barrel bends the
            // edges (straight lines fitted to the pixels themselves miss by 1.5 px here).
            worst = worst.max((f - truth).norm());
            // The ideal pinhole of the same intrinsics would put it elsewhere; IBVS's undistorted
            // corner is where that pinhole sees it.
            let ideal = pinhole.project(&p_cam).unwrap();
            lens_matters = lens_matters.max((ideal - truth).norm());
            let undistorted = w.camera.to_ideal(&truth).unwrap();
            assert!((undistorted - ideal).norm() < 1e-9);
        }
    }
    println!(
        "detected corners within {worst:.3} px of the lens's projection; \
         the distortion moves them up to {lens_matters:.2} px"
    );
    assert!(
        worst < 1.2,
        "a detected corner {worst} px from the lens's projection"
    );
    assert!(
        lens_matters > 3.0 * worst,
        "the distortion moves a corner by {lens_matters} px"
    );
}

#[test]
fn ibvs_and_hvs_through_the_lens_complete_from_scenario1s_starts() {
    let scenario = Scenario::load(&common::scenario("lens-scenario1.toml")).unwrap();
    assert!(!scenario.config.camera.lens().is_ideal_pinhole());
    // Two opposite quadrants here and two basin starts below; all four quadrants and the 20
    // basin starts are `hvs sim --scenario rt-config/scenarios/lens-*.toml` (docs/measurements.md).
    let mut lockstep = Lockstep::new(&scenario, Method::Hvs).unwrap();
    for spec in sim::run_specs(&scenario).iter().step_by(2) {
        let r = sim::run(&mut lockstep, &scenario, spec, |_| {}).unwrap();
        assert!(
            r.metrics.task_completed,
            "{:?}: {:?}",
            spec.start_q_mm, r.metrics
        );
        let m: Vec<_> = r.segments().iter().map(|s| s.0).collect();
        assert_eq!(
            m,
            [Some(MethodId::Dlbvs), Some(MethodId::Ibvs)],
            "{:?}",
            spec.start_q_mm
        );
    }
    // IBVS alone from inside its basin, with the lens model, to 0.01 mm.
    let basin = Scenario::load(&common::scenario("lens-ibvs-basin.toml")).unwrap();
    let mut ibvs = Lockstep::new(&basin, Method::Ibvs).unwrap();
    for spec in sim::run_specs(&basin).iter().take(2) {
        let r = sim::run(&mut ibvs, &basin, spec, |_| {}).unwrap();
        assert!(
            r.metrics.task_completed,
            "{:?}: {:?}",
            spec.start_q_mm, r.metrics
        );
        assert!(r.metrics.final_q_error_mm < 0.01, "{:?}", r.metrics);
    }
}

#[test]
fn the_committed_network_is_for_the_default_camera_and_names_a_lens_it_is_not_for() {
    let card = hvs::io::model::load_card(&common::repo().join("models/dlbvs.json")).unwrap();
    let pinhole = Config::load_dir(&common::config_dir())
        .unwrap()
        .camera
        .lens();
    assert_eq!(card.camera_mismatch(&pinhole), None);
    let why = card.camera_mismatch(&lens_config().camera.lens()).unwrap();
    assert!(why.contains("fx_px") && why.contains("plumb_bob"), "{why}");
    // The network trained through the lens is that lens's.
    let lens_card = hvs::io::model::load_card(&common::repo().join("models/dlbvs-wide-110.json"));
    assert_eq!(
        lens_card
            .unwrap()
            .camera_mismatch(&lens_config().camera.lens()),
        None
    );
    let unrecorded = hvs::io::model::ModelCard {
        camera: None,
        ..card
    };
    assert!(unrecorded
        .camera_mismatch(&pinhole)
        .unwrap()
        .contains("no camera"));
}
