//! Fail-safe behaviour between real processes: the actuator side holds and flags a stale command
//! when `control` dies, and a new `control` takes over the command board and resumes servoing;
//! a restarted capture's frames (a new epoch, sequence numbers from 1) are servoed on.

use crate::common;

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use hvs::runtime::ports::{self, PlantStateMsg};

/// A child process killed when the test ends, however it ends.
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn hvs(instance: &str, args: &[&str]) -> Guard {
    Guard(
        Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args(args)
            .args(["--instance", instance, "--config"])
            .arg(common::config_dir().join("rt.toml"))
            .spawn()
            .unwrap(),
    )
}

/// Waits up to `within` for a plant state that satisfies `done`; returns it.
fn plant_until(
    sub: &ports::Sub<PlantStateMsg>,
    within: Duration,
    mut done: impl FnMut(&PlantStateMsg) -> bool,
) -> Option<PlantStateMsg> {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        while let Some(s) = sub.receive().unwrap() {
            let s = *s.payload();
            if done(&s) {
                return Some(s);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    None
}

fn inf_norm(q: [f64; 2]) -> f64 {
    q[0].abs().max(q[1].abs())
}

/// The DLBVS runtime of `instance` started by hand (plant, capture, infer, control), the plant
/// state subscribed; returns once control servoes (the plant left Scenario 2's start).
struct Servoing {
    sub: ports::Sub<PlantStateMsg>,
    plant: Guard,
    capture: Guard,
    _infer: Guard,
    control: Guard,
    /// The plant state when servoing was seen.
    moving: PlantStateMsg,
    _node: ports::Instance,
}

fn servoing(instance: &str) -> Servoing {
    let (node, _) = ports::Instance::join(instance, 1).unwrap();
    let sub = node.subscriber(ports::topic::PLANT).unwrap();
    let plant = hvs(instance, &["plant"]);
    let capture = hvs(instance, &["capture"]);
    let infer = hvs(instance, &["infer", "--method", "dlbvs"]);
    let control = hvs(instance, &["control", "--method", "dlbvs"]);
    // Scenario 2's start is (10, -8) mm: on its way to q* = 0.
    let moving = plant_until(&sub, Duration::from_secs(30), |s| {
        inf_norm(s.q_rest_mm) < 9.0
    })
    .expect("control servoes");
    Servoing {
        sub,
        plant,
        capture,
        _infer: infer,
        control,
        moving,
        _node: node,
    }
}

#[test]
fn control_killed_the_plant_holds_and_a_new_control_takes_over_and_completes() {
    let instance = format!("test-failsafe-{}", std::process::id());
    let mut run = servoing(&instance);
    let (sub, moving) = (&run.sub, run.moving);
    assert_eq!(moving.command_stale, 0);
    run.control.0.kill().unwrap();
    let t_kill = Instant::now();
    let _ = run.control.0.wait();
    // rt.toml: command_max_age_ms = 50; the plant flags it at the first cycle past that.
    let stale = plant_until(sub, Duration::from_secs(2), |s| s.command_stale == 1)
        .expect("the plant flags the stale command");
    let flagged_after = t_kill.elapsed();
    assert!(
        flagged_after < Duration::from_millis(500),
        "{flagged_after:?}"
    );
    // One stale event more than before the kill (a busy machine may have stalled control past
    // the age once already while servoing: the plant then held, as it should).
    assert_eq!(stale.stale_events, moving.stale_events + 1);
    // Held: the setpoint no longer moves (the servo lag settles on it).
    std::thread::sleep(Duration::from_millis(300));
    let settled = plant_until(sub, Duration::from_secs(1), |_| true).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let later = plant_until(sub, Duration::from_secs(1), |_| true).unwrap();
    assert_eq!(later.command_stale, 1);
    let drift = inf_norm([
        later.q_rest_mm[0] - settled.q_rest_mm[0],
        later.q_rest_mm[1] - settled.q_rest_mm[1],
    ]);
    assert!(drift < 1e-3, "held: drift {drift} mm");
    assert!(
        inf_norm(later.q_rest_mm) > 0.5,
        "still far from q*: {later:?}"
    );
    // A new control takes over the board (the plant still holds it open) and finishes the task.
    let _control2 = hvs(&instance, &["control", "--method", "dlbvs"]);
    plant_until(sub, Duration::from_secs(10), |s| s.command_stale == 0)
        .expect("fresh commands again");
    let done = plant_until(sub, Duration::from_secs(30), |s| {
        inf_norm(s.q_rest_mm) < 0.05
    });
    assert!(done.is_some(), "the new control completes the task");
}

/// The processes through a capture restart (the exact ordering rules are unit-tested in
/// `core::control`: there a bogus sequence number or a restart would otherwise block every
/// later frame; here the old code would only have lost as many frames as the first run sent).
#[test]
fn a_restarted_capture_starts_a_new_epoch_and_servoing_completes() {
    let instance = format!("test-epoch-{}", std::process::id());
    let mut run = servoing(&instance);
    let sub = &run.sub;
    // The camera dies and comes back: its sequence numbers start at 1 again, far below the
    // ones the estimator and control have seen.
    run.capture.0.kill().unwrap();
    let _ = run.capture.0.wait();
    std::thread::sleep(Duration::from_millis(300));
    let stopped = plant_until(sub, Duration::from_secs(1), |_| true).unwrap();
    assert!(
        inf_norm(stopped.q_rest_mm) > 0.5,
        "not done yet: {stopped:?}"
    );
    let _capture2 = hvs(&instance, &["capture"]);
    let done = plant_until(sub, Duration::from_secs(30), |s| {
        inf_norm(s.q_rest_mm) < 0.05
    });
    assert!(
        done.is_some(),
        "servoing completes with the new capture run"
    );
}

#[test]
fn a_stalled_plant_trips_the_guard_before_the_setpoint_runs_away_and_servoing_resumes() {
    use hvs::runtime::ports::CommandReader;
    let instance = format!("test-stall-{}", std::process::id());
    let run = servoing(&instance);
    let (sub, plant, stalled, node) = (&run.sub, &run.plant, run.moving, &run._node);
    let board = CommandReader::open(node).unwrap();
    // The plant freezes: the camera keeps rendering its last pose with fresh stamps, so every
    // frame asks for the same step again; without the guard the setpoint would run to the limit.
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(plant.0.id() as i32, libc::SIGSTOP) };
    // Where the robot froze: the newest state it published (servoing went on between `moving`
    // and the stop, by millimetres on a loaded machine); `moving` if none came since.
    let frozen = plant_until(sub, Duration::from_millis(200), |_| true).unwrap_or(stalled);
    std::thread::sleep(Duration::from_secs(2));
    let q = board.read().q_mm;
    // rt.toml: max_tracking_error_mm = 2, max_actuator_state_age_ms = 100.
    let ran = inf_norm([q[0] - frozen.q_servo_mm[0], q[1] - frozen.q_servo_mm[1]]);
    assert!(
        ran < 2.0 + 1.0,
        "the command ran {ran} mm past the frozen robot"
    );
    // SAFETY: as above.
    unsafe { libc::kill(plant.0.id() as i32, libc::SIGCONT) };
    let done = plant_until(sub, Duration::from_secs(30), |s| {
        inf_norm(s.q_rest_mm) < 0.05
    });
    assert!(done.is_some(), "servoing resumes and completes");
}
