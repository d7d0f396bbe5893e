//! Real iceoryx2 services between real processes: `hvs capture` renders into shared memory, this
//! test process reads the frames in place.

mod common;

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use hvs::ipc::{self, Frame, PlantStateMsg};
use hvs::kinematics::TendonMm;

fn spawn_capture(instance: &str, frames: Option<u64>) -> Child {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_hvs"));
    cmd.args(["capture", "--instance", instance, "--config"])
        .arg(common::config_dir().join("rt.toml"));
    if let Some(n) = frames {
        cmd.args(["--frames", &n.to_string()]);
    }
    cmd.spawn().unwrap()
}

fn wait_exit(child: &mut Child, within: Duration) -> Option<std::process::ExitStatus> {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if let Some(status) = child.try_wait().unwrap() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

#[test]
fn capture_renders_the_plant_pose_into_shared_memory_read_in_place() {
    let instance = format!("test-capture-{}", std::process::id());
    let (node, _) = ipc::node().unwrap();
    let plant =
        ipc::latest_only::<PlantStateMsg>(&node, &ipc::service_name(&instance, "plant")).unwrap();
    let plant_pub = plant.publisher_builder().create().unwrap();
    let frames = ipc::latest_only::<Frame>(&node, &ipc::service_name(&instance, "frames")).unwrap();
    let sub = frames.subscriber_builder().create().unwrap();
    let q1 = [1.2, -0.8];
    plant_pub
        .send_copy(PlantStateMsg { t_ns: 0, q_mm: q1 })
        .unwrap();

    let mut child = spawn_capture(&instance, Some(90));
    let mut world = common::World::new();
    let (mut last_seq, mut checked, mut moved) = (0u64, 0usize, false);
    let q2 = [-0.5, 0.7];
    let mut q_now = q1;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) && !(moved && checked >= 3) {
        // Like the plant process, publish the pose continuously.
        plant_pub
            .send_copy(PlantStateMsg {
                t_ns: 0,
                q_mm: q_now,
            })
            .unwrap();
        let Some(sample) = sub.receive().unwrap() else {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        };
        let frame: &Frame = sample.payload();
        assert!(frame.seq > last_seq, "frames arrive in order, each once");
        last_seq = frame.seq;
        // Zero-copy: the payload we read lies in a shared mapping (iceoryx2's segment).
        let mapping = ipc::shared_mapping_of(frame as *const Frame as usize)
            .expect("payload is in a shared mapping");
        assert!(
            mapping.contains("iox2") || mapping.starts_with("/dev/shm"),
            "{mapping}"
        );
        // The pixels are the renderer's view at the pose in the header, bit for bit.
        world.render(&TendonMm::from(frame.q_mm));
        assert_eq!(frame.rgb(), &world.rgb[..], "frame {}", frame.seq);
        if frame.q_mm == q1 && checked < 3 {
            checked += 1;
            if checked == 3 {
                q_now = q2;
            }
        }
        if frame.q_mm == q2 {
            moved = true;
        }
    }
    assert!(
        checked >= 3 && moved,
        "frames at q1: {checked}, followed q2: {moved}"
    );
    let status = wait_exit(&mut child, Duration::from_secs(20)).expect("capture stops");
    assert!(status.success());
}

#[test]
fn capture_exits_cleanly_on_sigterm_within_one_second() {
    let instance = format!("test-sigterm-{}", std::process::id());
    let (node, _) = ipc::node().unwrap();
    let frames = ipc::latest_only::<Frame>(&node, &ipc::service_name(&instance, "frames")).unwrap();
    let sub = frames.subscriber_builder().create().unwrap();
    let mut child = spawn_capture(&instance, None);
    let t0 = Instant::now();
    while sub.receive().unwrap().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no frame from capture"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    // SAFETY: plain kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let status = wait_exit(&mut child, Duration::from_secs(1)).expect("exits within 1 s");
    assert!(status.success(), "{status:?}");
}
