//! Real iceoryx2 services between real processes: `hvs capture` renders into shared memory, this
//! test process reads the frames in place.

use crate::common;

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use hvs::core::kinematics::TendonMm;
use hvs::runtime::ports::{self, topic, Frame, PlantStateMsg};

/// `hvs capture` of `instance` with the shipped rt.toml; more arguments can follow.
fn capture_cmd(instance: &str) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_hvs"));
    cmd.args(["capture", "--instance", instance, "--config"])
        .arg(common::config_dir().join("rt.toml"));
    cmd
}

/// `hvs capture --replay FILE`, which must fail; its stderr.
fn replay_fails(instance: &str, file: &std::path::Path) -> String {
    let out = capture_cmd(instance)
        .arg("--replay")
        .arg(file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn spawn_capture(instance: &str, frames: Option<u64>) -> Child {
    let mut cmd = capture_cmd(instance);
    if let Some(n) = frames {
        cmd.args(["--frames", &n.to_string()]);
    }
    cmd.spawn().unwrap()
}

/// The test's side of `hvs capture` of its instance: it publishes the plant state (the pose to
/// render) and subscribes to the frames.
fn capture_peer(node: &ports::Instance) -> (ports::Pub<PlantStateMsg>, ports::Sub<Frame>) {
    (
        node.publisher(topic::PLANT).unwrap(),
        node.subscriber(topic::FRAMES).unwrap(),
    )
}

/// This test process on `instance`'s services.
fn join(instance: &str) -> ports::Instance {
    ports::Instance::join(instance, 1).unwrap().0
}

/// Tests that time things, or start many processes, run one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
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
    let _serial = serial();
    let instance = format!("test-capture-{}", std::process::id());
    let node = join(&instance);
    let (plant_pub, sub) = capture_peer(&node);
    let q1 = [1.2, -0.8];
    plant_pub
        .send(PlantStateMsg {
            t_ns: 0,
            q_mm: q1,
            q_rest_mm: q1,
            ..Default::default()
        })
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
            .send(PlantStateMsg {
                t_ns: 0,
                q_mm: q_now,
                q_rest_mm: q_now,
                ..Default::default()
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
        let mapping = ports::shared_mapping_of(frame as *const Frame as usize)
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
    let node = join(&instance);
    let sub = node.subscriber(topic::FRAMES).unwrap();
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

/// `hvs capture --record` then `hvs capture --replay`: the replayed stream carries the recorded
/// pixels and poses bit for bit, and a consumer blocked on the frames event is woken for each.
#[test]
fn a_recorded_stream_replays_bit_for_bit_and_wakes_the_consumer() {
    use hvs::io::frame_recording::FrameReplay;
    let _serial = serial();
    let instance = format!("test-replay-{}", std::process::id());
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("stream.hvsframes");
    let node = join(&instance);
    let (plant_pub, sub) = capture_peer(&node);
    let listener = node.listener(topic::FRAMES).unwrap();

    // Record 24 frames while the pose moves.
    let n = 24u64;
    let mut child = capture_cmd(&instance)
        .args(["--frames", &n.to_string(), "--record"])
        .arg(&file)
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(20), "recording stalls");
        let k = t0.elapsed().as_millis() as f64 / 1000.0;
        let q = [2.0 * k.sin(), -1.5 * k.cos()];
        plant_pub
            .send(PlantStateMsg {
                t_ns: 0,
                q_mm: q,
                q_rest_mm: q,
                ..Default::default()
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(child.wait().unwrap().success());
    drop(plant_pub);

    // The recording holds the renderer's view at each recorded pose.
    let mut recording = FrameReplay::open(&file).unwrap();
    assert_eq!(recording.frames(), n);
    let mut world = common::World::new();
    let mut recorded = Vec::new();
    let mut rgb = vec![0u8; recording.frame_bytes()];
    while let Some(f) = recording.next_into(&mut rgb).unwrap() {
        world.render(&TendonMm::from(f.q_mm));
        assert_eq!(rgb, world.rgb, "recorded frame {}", f.seq);
        recorded.push((f, rgb.clone()));
    }
    let distinct_poses = recorded
        .windows(2)
        .filter(|w| w[0].0.q_mm != w[1].0.q_mm)
        .count();
    assert!(distinct_poses > 10, "the pose moved during the recording");
    while sub.receive().unwrap().is_some() {} // the last live frame

    // Replay: woken by the event, compare every frame we get with the recording.
    let mut child = capture_cmd(&instance)
        .arg("--replay")
        .arg(&file)
        .spawn()
        .unwrap();
    let (mut got, mut last_seq) = (0usize, 0u64);
    let t0 = Instant::now();
    while got < recorded.len() && t0.elapsed() < Duration::from_secs(20) {
        listener.wait(Duration::from_millis(500)).unwrap();
        while let Some(sample) = sub.receive().unwrap() {
            let frame: &Frame = sample.payload();
            assert!(frame.seq > last_seq, "replayed frames in order");
            last_seq = frame.seq;
            let (f, pixels) = recorded
                .iter()
                .find(|(f, _)| f.seq == frame.seq)
                .expect("a replayed frame is a recorded one");
            assert_eq!(frame.q_mm, f.q_mm);
            assert_eq!(frame.rgb(), &pixels[..], "replayed frame {}", frame.seq);
            got += 1;
        }
    }
    // At 30 fps a consumer woken by the event keeps up with (nearly) every frame.
    assert!(
        got * 10 >= recorded.len() * 9,
        "received {got} of {}",
        recorded.len()
    );
    let status = wait_exit(&mut child, Duration::from_secs(5)).expect("replay ends by itself");
    assert!(status.success(), "{status:?}");

    // A recording cut short replays its whole frames; the cut one is reported with the file,
    // frame and field named.
    let mut bytes = std::fs::read(&file).unwrap();
    bytes.truncate(bytes.len() - 7);
    std::fs::write(&file, &bytes).unwrap();
    let out = capture_cmd(&instance)
        .arg("--replay")
        .arg(&file)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("stream.hvsframes") && err.contains("frame 23") && err.contains("truncated"),
        "{err}"
    );
    assert!(err.contains("published 23 frames"), "{err}");
    // A corrupt record (a pose that is not finite) stops the replay there, named.
    // (a 24-byte file header, then records of a 32-byte header and the pixels)
    let record_bytes = hvs::io::frame_recording::FrameReplay::open(&file)
        .unwrap()
        .frame_bytes()
        + 32;
    let mut corrupt = bytes[..bytes.len() - (bytes.len() - 24) % record_bytes].to_vec();
    let at = 24 + 5 * record_bytes + 16; // q1 of frame 5 (numbered from 0)
    corrupt[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    std::fs::write(&file, &corrupt).unwrap();
    let err = replay_fails(&instance, &file);
    assert!(
        err.contains("stream.hvsframes") && err.contains("frame 5"),
        "{err}"
    );
}

/// Zero-copy, measured: the median hop of a 1 MB sample through iceoryx2 (`hvs bench ipc`,
/// separate processes) costs about what a 1 KB one does; a single copy of 1 MB, timed in this
/// process as the baseline, costs far more than the difference. Both figures come from this run
/// (machine speed cancels); the other tests of this file wait meanwhile.
#[test]
fn frame_hop_latency_does_not_grow_with_payload_size() {
    let _serial = serial();
    let json = std::env::temp_dir().join(format!("hvs-hop-{}.json", std::process::id()));
    common::succeed(
        Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args(["bench", "ipc", "--count", "300", "--out"])
            .arg(&json),
    );
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let _ = std::fs::remove_file(&json);
    let p50 = |i: usize| rows[i]["shared_memory"]["p50_us"].as_f64().unwrap();
    assert_eq!(rows[0]["shared_memory"]["size_bytes"].as_u64(), Some(1024));
    assert_eq!(
        rows[2]["shared_memory"]["size_bytes"].as_u64(),
        Some(1_048_576)
    );
    let (hop_1k, hop_150k, hop_1m) = (p50(0), p50(1), p50(2));

    // Baseline: one copy of the 1 MB payload between preallocated buffers.
    let src: Vec<u8> = (0..1_048_576u32).map(|i| i as u8).collect();
    let mut dst = vec![0u8; src.len()];
    let mut copy_us: Vec<f64> = (0..200)
        .map(|_| {
            let t = Instant::now();
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&dst);
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    copy_us.sort_by(f64::total_cmp);
    let copy_1m = copy_us[copy_us.len() / 2];
    let growth = hop_1m.max(hop_150k) - hop_1k;
    assert!(
        growth < 0.5 * copy_1m,
        "hop p50: 1 KB {hop_1k} us, 150 KB {hop_150k} us, 1 MB {hop_1m} us; one 1 MB copy {copy_1m} us"
    );
}

/// A capture source of another frame size than camera.toml's is refused at start-up, with the
/// file and both sizes named, before anything is published.
#[test]
fn a_recording_of_another_frame_size_is_refused_naming_both_sizes() {
    let dir = common::tmpdir("replay-size");
    let file = dir.join("small.hvsframes");
    let mut r = hvs::io::frame_recording::FrameRecorder::create(&file, 8, 6).unwrap();
    let f = hvs::io::frame_recording::RecordedFrame {
        seq: 1,
        t_capture_ns: 0,
        q_mm: [0.0, 0.0],
    };
    r.append(&f, &[0u8; 8 * 6 * 3]).unwrap();
    r.finish().unwrap();
    let err = replay_fails("ipc-replay-size", &file);
    assert!(
        err.contains("small.hvsframes") && err.contains("8 x 6 px") && err.contains("camera.toml"),
        "{err}"
    );
    assert!(!err.contains("published"), "{err}");
}
