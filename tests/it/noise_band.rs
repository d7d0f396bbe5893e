//! Noise-aware servoing in the lockstep simulator: under white actuator noise of sigma 0.1 mm
//! (three times the paper's) with the paper's occlusions and impacts, HVS with the noise band
//! ends within the 0.05 mm tolerance where the constant gain chases the noise, on the same
//! seeded runs; far from the target both take exactly the same steps. The full measurement
//! (4 + 30 starts) is `hvs sim --scenario rt-config/scenarios/noise-robustness.toml`; the
//! handover's cases (issue 34) are `rt-config/scenarios/noise-aware/`.

use crate::common;

use hvs::config::{Method, Scenario};
use hvs::core::hybrid::{Arbiter, ArbiterConfig, Estimate, MethodId};
use hvs::core::kinematics::TendonMm;
use hvs::sim::runs::RunResult;
use hvs::sim::sweep;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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

/// One handover under actuator noise, through the arbiter as shipped (controller.toml's
/// `[hybrid]`): a two-tendon robot seen through white noise of `sigma_mm` per frame; IBVS
/// (gain 0.35) servoes from 2 mm away, a knock of about 3 mm lands at frame 150, and
/// `after_knock` frames later the block is occluded to the end (frame 260), where DLBVS (gain
/// 0.15) sees the robot with the network's error `bias_mm` on the occluded view; steps are
/// capped at 0.5 mm. Returns the
/// final rest error |q - q*|inf (mm).
fn handover_final_mm(
    cfg: ArbiterConfig,
    seed: u64,
    sigma_mm: f64,
    after_knock: u64,
    bias_mm: [f64; 2],
) -> f64 {
    const PERIOD_NS: u64 = 33_333_333;
    const KNOCK_AT: u64 = 150;
    const END: u64 = 260;
    let knock = TendonMm::new(1.2, 2.75);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut gauss = || -> f64 {
        let (a, b): (f64, f64) = (1.0 - rng.gen::<f64>(), rng.gen());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    };
    let mut arbiter = Arbiter::new(cfg);
    let mut setpoint = TendonMm::new(2.0, -1.5);
    let rest = |s: TendonMm, k: u64| if k >= KNOCK_AT { s + knock } else { s };
    for k in 1..=END {
        let t_ns = k * PERIOD_NS;
        let seen = rest(setpoint, k) + TendonMm::new(sigma_mm * gauss(), sigma_mm * gauss());
        let occluded = k >= KNOCK_AT + after_knock;
        let (method, gain, bias) = if occluded {
            (MethodId::Dlbvs, 0.15, bias_mm)
        } else {
            (MethodId::Ibvs, 0.35, [0.0; 2])
        };
        let unit = [bias[0] - seen[0], bias[1] - seen[1]];
        // Each method's step law caps its step (as `max_step_mm` does the estimators').
        let cap = (0.5 / (gain * unit[0].abs().max(unit[1].abs()))).min(1.0);
        let e = Estimate {
            method,
            epoch: 1,
            frame_seq: k,
            t_capture_ns: t_ns,
            t_published_ns: t_ns,
            t_received_ns: t_ns,
            t_done_ns: t_ns,
            unit_step_mm: unit,
            dq_mm: unit.map(|v| gain * cap * v),
            sad: if occluded { 0.2 } else { 0.01 },
            features_found: !occluded,
            valid: true,
        };
        let (ibvs, dlbvs) = if occluded {
            (None, Some(&e))
        } else {
            (Some(&e), None)
        };
        let d = arbiter.decide(t_ns + 1_000_000, &setpoint, ibvs, dlbvs);
        assert_eq!(d.applied.map(|a| a.method), Some(method), "frame {k}");
        setpoint = d.q_mm;
    }
    rest(setpoint, END).amax()
}

/// The shipped arbiter, with its handover's noise gate at `offset_sigmas`.
fn shipped_arbiter(offset_sigmas: Option<f64>) -> ArbiterConfig {
    let scenario = Scenario::load(&common::scenario("noise-robustness.toml")).unwrap();
    let mut cfg = scenario.config.arbiter_config(Method::Hvs);
    let h = cfg
        .handover
        .as_mut()
        .expect("controller.toml has the handover");
    assert!(h.offset_sigmas > 0.0, "controller.toml gates the offset");
    if let Some(k) = offset_sigmas {
        h.offset_sigmas = k;
    }
    cfg
}

#[test]
fn a_handover_under_noise_does_not_hold_one_frames_noise_through_the_occlusion() {
    let within = |cfg: ArbiterConfig, after_knock: u64| {
        (0..40)
            .filter(|&seed| handover_final_mm(cfg, seed, 0.1, after_knock, [0.0; 2]) < 0.05)
            .count()
    };
    // Occluded 20 frames and 3 frames after the knock (noise-hvs-occluded-to-end and
    // noise-hvs-knock-then-occlusion): DLBVS goes on averaging the noise.
    for after_knock in [20, 3] {
        let gated = within(shipped_arbiter(None), after_knock);
        let taken = within(shipped_arbiter(Some(0.0)), after_knock);
        assert!(
            gated >= 38,
            "{after_knock} frames: {gated}/40 within 0.05 mm"
        );
        // The control: every disagreement up to max_offset_mm taken as the network's.
        assert!(
            taken + 6 <= gated,
            "{after_knock} frames: {taken}/40 with every offset taken, {gated}/40 gated"
        );
    }
}

#[test]
fn without_noise_the_handover_still_removes_the_networks_error_on_the_occluded_view() {
    // The network 0.2 mm off on the occluded view, camera-like noise of 0.002 mm: the offset is
    // far outside the noise, taken, and the pose IBVS reached is held.
    let cfg = shipped_arbiter(None);
    for seed in 0..5 {
        let held = handover_final_mm(cfg, seed, 0.002, 60, [0.2, -0.15]);
        assert!(held < 0.01, "seed {seed}: {held} mm");
    }
    let mut off = cfg;
    off.handover = None;
    let followed = handover_final_mm(off, 0, 0.002, 60, [0.2, -0.15]);
    assert!(
        followed > 0.1,
        "without the handover DLBVS follows its error: {followed} mm"
    );
}
