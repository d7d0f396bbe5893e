//! Noise-aware servoing in the lockstep simulator: under white actuator noise of sigma 0.1 mm
//! (three times the paper's) with the paper's occlusions and impacts, HVS with the noise band
//! ends within the 0.05 mm tolerance where the constant gain chases the noise, on the same
//! seeded runs; far from the target both take exactly the same steps. The full measurement
//! (4 + 30 starts) is `hvs sim --scenario rt-config/scenarios/noise-robustness.toml`.

use crate::common;

use hvs::config::{Method, Scenario};
use hvs::sim::runs::RunResult;
use hvs::sim::sweep;

/// Scenario 1's four starts and `random` of the scenario's seeded random starts, HVS.
fn runs(band: bool, random: u32) -> Vec<RunResult> {
    let mut scenario = Scenario::load(&common::scenario("noise-robustness.toml")).unwrap();
    sweep::resize(&mut scenario, Some(random), None).unwrap();
    let hybrid = &mut scenario.config.controller.hybrid;
    assert!(hybrid.noise_band.is_some(), "controller.toml has the band");
    if !band {
        hybrid.noise_band = None;
    }
    sweep::sweep(&scenario, &[Method::Hvs], 2, &|| {}).unwrap()
}

fn finals(rs: &[RunResult]) -> Vec<f64> {
    rs.iter().map(|r| r.metrics.final_q_error_mm).collect()
}

#[test]
fn the_noise_band_ends_within_the_tolerance_where_the_constant_gain_chases_the_noise() {
    let band = runs(true, 4);
    let plain = runs(false, 4);
    assert_eq!(band.len(), 8);
    let done = |rs: &[RunResult]| rs.iter().filter(|r| r.metrics.task_completed).count();
    assert_eq!(done(&band), 8, "with the band: finals {:?}", finals(&band));
    assert!(
        done(&plain) <= 5,
        "the control: the constant gain should miss some; finals {:?}",
        finals(&plain)
    );
    for (b, p) in band.iter().zip(&plain) {
        assert_eq!(b.spec, p.spec);
        // Far from the target the band does not touch a step: the same setpoints, bit for bit,
        // until the error first comes within 1.5 mm.
        let near = p
            .rows
            .iter()
            .position(|r| r.q_rest_mm.iter().all(|v| v.abs() < 1.5))
            .expect("the run comes near the target");
        assert!(near > 5, "run {}: near at once", p.spec.index);
        for (rb, rp) in b.rows[..near].iter().zip(&p.rows[..near]) {
            assert_eq!(
                rb.q_mm, rp.q_mm,
                "run {} iteration {}",
                p.spec.index, rp.iteration
            );
        }
    }
}
