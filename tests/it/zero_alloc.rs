//! The control loop allocates nothing per cycle: a counting global allocator (counting on the
//! loop's thread only) over 2,000 cycles of the periodic runner and 10,000 cycles of the real
//! `ControlLoop` with real iceoryx2 services,
//! estimates arriving at camera rate, the command written to its blackboard every cycle and
//! telemetry handed to the publisher thread per decision. Connecting to a new publisher
//! allocates inside iceoryx2 once per connection (start-up, estimator restart); the estimators
//! connect before the counted cycles.
//!
//! The servo bridge's bus cycle allocates nothing either while the bus is healthy: 1,000 cycles
//! of the real `Bridge` over a real pty to the emulated servos (`hvs plant --serial`), goals
//! moving every cycle (a cycle with a lost reply builds an error and is not counted).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;

use hvs::core::hybrid::{Estimate, MethodId};
use hvs::runtime::control::ControlLoop;
use hvs::runtime::ports::{topic, EstimateMsg};
use hvs::runtime::RuntimeSetup;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // `try_with`: the allocator also runs while thread-locals are being torn down.
    let _ = COUNTING.try_with(|on| {
        if on.get() {
            let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        }
    });
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        System.alloc_zeroed(layout)
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// The periodic runner around every loop (the control loop's above all): its wake-ups, stop
/// check and schedule allocate nothing.
#[test]
fn the_periodic_runner_allocates_nothing() {
    use hvs::runtime::runner::{self, Flow, Schedule, Until};
    // The stop check's first call sets iceoryx2's signal handler up (as ControlLoop::new does).
    let _ = hvs::runtime::ports::take_stop_request();
    COUNT.with(|c| c.set(0));
    COUNTING.with(|on| on.set(true));
    let ran = runner::periodic(Schedule::every(100_000), Until::Count(2_000), |tick| {
        std::hint::black_box(tick);
        Ok::<_, ()>(Flow::Continue)
    });
    COUNTING.with(|on| on.set(false));
    assert_eq!(ran, Ok(2_000));
    assert_eq!(
        COUNT.with(|c| c.get()),
        0,
        "allocations in 2,000 runner cycles"
    );
}

#[test]
fn ten_thousand_control_cycles_allocate_nothing() {
    control_cycles_allocate_nothing("test-alloc", Extra::None);
}

/// The same while recording the task's inputs and outputs (`hvs run --record`): the loop only
/// enqueues them; the record then replays to the same outputs.
#[test]
fn ten_thousand_control_cycles_allocate_nothing_while_recording() {
    control_cycles_allocate_nothing("test-alloc-rec", Extra::Record);
}

/// The same with `hvs monitor` attached to the loop's telemetry from another process: the loop
/// still allocates nothing, and the monitor sees every decision.
#[test]
fn ten_thousand_control_cycles_allocate_nothing_with_a_monitor_attached() {
    control_cycles_allocate_nothing("test-alloc-mon", Extra::Monitor);
}

/// The same with `hvs run --mcap`'s recorder taking the frames (published here each 33rd
/// cycle) from shared memory and writing them, every decision and its latency into an MCAP
/// file on its own thread: the loop allocates nothing, and the file holds every frame and
/// every decision.
#[test]
fn ten_thousand_control_cycles_allocate_nothing_while_an_mcap_recording_is_written() {
    control_cycles_allocate_nothing("test-alloc-mcap", Extra::Mcap);
}

/// What runs beside the loop.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Extra {
    None,
    /// The loop's own record (`hvs run --record`).
    Record,
    /// `hvs monitor` in another process.
    Monitor,
    /// The supervisor's MCAP recorder (`hvs run --mcap`).
    Mcap,
}

/// The MCAP recorder of the test: frames published to it, decisions handed to it as the
/// supervisor hands them.
struct McapSide {
    tap: hvs::runtime::mcap_tap::McapTap,
    path: std::path::PathBuf,
    frames: hvs::runtime::ports::Pub<hvs::runtime::ports::Frame>,
    ready: hvs::runtime::ports::Notify,
    rec: hvs::runtime::recorder::Recording,
    feed: hvs::runtime::mcap_tap::RowFeed,
    published: u64,
}

impl McapSide {
    fn start(runtime: &RuntimeSetup, node: &hvs::runtime::ports::Instance) -> Self {
        let path = std::env::temp_dir().join(format!("hvs-alloc-{}.mcap", std::process::id()));
        let tap = hvs::runtime::mcap_tap::McapTap::start(
            runtime,
            &path,
            hvs::io::mcap::FrameSelection::Every,
            Default::default(),
        )
        .unwrap();
        Self {
            tap,
            path,
            frames: node.publisher(topic::FRAMES).unwrap(),
            ready: node.notifier(topic::FRAMES).unwrap(),
            rec: hvs::runtime::recorder::Recording::new([0.0; 2]),
            feed: Default::default(),
            published: 0,
        }
    }

    fn frame(&mut self, seq: u64, now: u64) {
        let header = hvs::runtime::ports::FrameHeader {
            epoch: 1,
            seq,
            t_capture_ns: now,
            t_published_ns: now,
            width_px: 224,
            height_px: 224,
            q_mm: [0.0; 2],
        };
        let sent = self.frames.publish_frame(header, |_, rgb| {
            rgb[..224 * 224 * 3].fill(seq as u8);
            Ok::<_, hvs::runtime::ports::IpcError>(true)
        });
        assert!(sent.unwrap().is_some());
        self.ready.notify().unwrap();
        self.published += 1;
    }

    /// Hands the final rows to the recorder (all of them at the end), as the supervisor does.
    fn hand(&mut self, all: bool) {
        assert!(self.feed.hand(&self.tap, &self.rec, [0.0; 2], all));
    }

    /// Finishes the file: the decisions and the frames it holds, and what the recorder saw.
    fn finish(mut self) -> (u64, u64, hvs::runtime::mcap_tap::TapReport) {
        self.hand(true);
        let report = self.tap.finish().unwrap();
        let bytes = std::fs::read(&self.path).unwrap();
        let count = |topic: &str| {
            mcap::MessageStream::new(&bytes)
                .unwrap()
                .filter(|m| m.as_ref().unwrap().channel.topic == topic)
                .count() as u64
        };
        let counts = (count("/hvs/decision"), count("/camera/image"));
        let _ = std::fs::remove_file(&self.path);
        (counts.0, counts.1, report)
    }
}

/// `hvs monitor` of `instance`, its stdout read line by line on a thread.
struct Monitor {
    child: std::process::Child,
    lines: std::sync::mpsc::Receiver<String>,
}

impl Monitor {
    fn attach(instance: &str) -> Self {
        use std::io::BufRead;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
            .args(["monitor", "--instance", instance, "--wait-s", "10"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in stdout.lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let m = Self { child, lines };
        let first = m.lines.recv_timeout(std::time::Duration::from_secs(20));
        assert!(
            first.as_deref().is_ok_and(|l| l.contains("attached")),
            "{first:?}"
        );
        m
    }

    /// Its last line once it exited by itself (the loop's telemetry publisher went away).
    fn end(mut self) -> String {
        let t0 = std::time::Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(
                t0.elapsed().as_secs() < 10,
                "the monitor did not end with the loop"
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        };
        assert!(status.success(), "{status}");
        self.lines.try_iter().last().unwrap_or_default()
    }
}

fn control_cycles_allocate_nothing(tag: &str, extra: Extra) {
    let record = extra == Extra::Record;
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config/rt.toml");
    let mut runtime = RuntimeSetup::load(&file).unwrap();
    runtime.rt.instance = format!("{tag}-{}", std::process::id());
    let mut lp = ControlLoop::new(&runtime, hvs::config::Method::Hvs).unwrap();
    let record_dir = std::env::temp_dir().join(format!("hvs-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&record_dir);
    if record {
        lp = lp
            .with_record(&record_dir, &runtime, hvs::config::Method::Hvs)
            .unwrap();
    }
    let monitor = (extra == Extra::Monitor).then(|| Monitor::attach(&runtime.rt.instance));

    let (node, _) = runtime.join().unwrap();
    let pub_i = node.publisher(topic::ESTIMATE_IBVS).unwrap();
    let pub_d = node.publisher(topic::ESTIMATE_DLBVS).unwrap();
    let sub_t = node.subscriber(topic::TELEMETRY).unwrap();
    let mut mcap = (extra == Extra::Mcap).then(|| McapSide::start(&runtime, &node));

    let period_ns = 1_000_000u64;
    let mut now = hvs::runtime::rt::monotonic_ns();
    // Connecting to a new publisher allocates inside iceoryx2 (once per connection: at start-up
    // and when an estimator is restarted), so the estimators connect before the counted cycles.
    for p in [&pub_i, &pub_d] {
        p.send(EstimateMsg::from(&Estimate {
            method: MethodId::Dlbvs,
            epoch: 1,
            frame_seq: 0,
            t_capture_ns: now,
            t_published_ns: now,
            t_received_ns: now,
            t_done_ns: now,
            unit_step_mm: [0.0; 2],
            dq_mm: [0.0; 2],
            sad: 0.3,
            features_found: false,
            valid: false,
        }))
        .unwrap();
    }
    lp.cycle(now, 0).unwrap();
    let (mut counted, mut decisions) = (0u64, 0u64);
    for cycle in 0..10_000u64 {
        now += period_ns;
        // A new frame every 33 cycles, alternating which estimator answers first; some frames
        // get only the non-preferred estimate (fallback at the deadline), some none (miss).
        if cycle % 33 == 0 {
            let seq = cycle / 33 + 1;
            if let Some(m) = mcap.as_mut() {
                m.frame(seq, now);
            }
            let make = |method, sad| Estimate {
                method,
                epoch: 1,
                frame_seq: seq,
                t_capture_ns: now,
                t_published_ns: now,
                t_received_ns: now,
                t_done_ns: now,
                unit_step_mm: [0.0; 2],
                dq_mm: [0.001, -0.001],
                sad,
                features_found: true,
                valid: true,
            };
            if seq % 5 != 0 {
                pub_d
                    .send(EstimateMsg::from(&make(MethodId::Dlbvs, 0.3)))
                    .unwrap();
            }
            if seq % 3 != 0 && seq % 5 != 0 {
                pub_i
                    .send(EstimateMsg::from(&make(MethodId::Ibvs, 0.05)))
                    .unwrap();
            }
        }
        if record && cycle % 1_000 == 0 {
            // Cycles come faster than the real 1 kHz here: give the record's writer its time
            // (its ring holds about 1.5 s of events at 1 kHz).
            std::thread::sleep(std::time::Duration::from_millis(30));
        }
        COUNT.with(|c| c.set(0));
        COUNTING.with(|on| on.set(true));
        let running = lp.cycle(now, 0);
        COUNTING.with(|on| on.set(false));
        counted += COUNT.with(|c| c.get());
        running.unwrap();
        while let Some(s) = sub_t.receive().unwrap() {
            decisions += 1;
            assert_eq!(s.payload().seq, decisions, "telemetry in order, none lost");
            if let Some(m) = mcap.as_mut() {
                m.rec.push(*s.payload());
                m.hand(false);
            }
        }
        if mcap.is_some() && cycle % 33 == 0 {
            // Cycles come faster than the real 1 kHz here: the recorder wakes on each frame.
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    }
    // The publisher thread forwards the last decisions a moment later.
    let t0 = std::time::Instant::now();
    while t0.elapsed() < std::time::Duration::from_secs(2) {
        while let Some(s) = sub_t.receive().unwrap() {
            decisions += 1;
            assert_eq!(s.payload().seq, decisions);
            if let Some(m) = mcap.as_mut() {
                m.rec.push(*s.payload());
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    // 304 frames: one decision each (some at the deadline, every 5th a miss).
    assert!(decisions >= 300, "the loop decided {decisions} times");
    assert_eq!(lp.telemetry_dropped, 0);
    assert_eq!(counted, 0, "allocations inside 10,000 control cycles");
    if let Some(m) = mcap {
        let published = m.published;
        let (recorded_decisions, recorded_frames, seen) = m.finish();
        assert_eq!(recorded_decisions, decisions, "every decision in the file");
        // A frame replaced by the next before the recorder woke is counted as missed.
        assert_eq!(recorded_frames, seen.frames_seen);
        assert_eq!(seen.frames_seen + seen.frames_missed, published);
        assert!(
            seen.frames_seen * 10 >= published * 9,
            "{seen:?} of {published}"
        );
    }
    if record {
        drop(lp);
        let r = hvs::io::record_reader::load(&record_dir.join("control-1")).unwrap();
        assert_eq!(r.info.cycles, 10_001);
        let replayed = hvs::core::control_record::replay(&r.info.setup, &r.inputs, None);
        assert!(replayed == r.outputs, "the record replays to its outputs");
        let _ = std::fs::remove_dir_all(&record_dir);
        return;
    }
    if let Some(m) = monitor {
        drop(lp);
        let last = m.end();
        assert!(
            last.contains(&format!(
                "the run ended ({decisions} decisions seen, 0 lost)"
            )),
            "{last}"
        );
    }
}

/// `hvs plant --serial` of rt-dynamixel.toml, killed when dropped.
struct Emulator(std::process::Child);

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn a_thousand_bus_cycles_of_the_servo_bridge_allocate_nothing() {
    use std::io::BufRead;

    use hvs::core::dynamixel::xl430 as x;
    use hvs::core::kinematics::ServoMap;
    use hvs::io::dynamixel::{self as dxl, Bus, ReplyTiming, SetupParams};
    use hvs::runtime::bridge::Bridge;
    use hvs::runtime::ports::CommandMsg;

    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config/rt-dynamixel.toml");
    let runtime = RuntimeSetup::load(&file).unwrap();
    let instance = format!("test-alloc-bus-{}", std::process::id());
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["plant", "--serial", "--instance", &instance, "--config"])
        .arg(&file)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let _emulator = Emulator(child);
    let port = line
        .trim()
        .strip_prefix("serial bus: ")
        .unwrap()
        .to_string();
    let d = &runtime.rt.dynamixel;
    let timing = ReplyTiming {
        baud: d.baud,
        return_delay_us: 500,
        margin_us: d.reply_margin_us,
    };
    let mut bus = Bus::open(Path::new(&port), timing).unwrap();
    let params = SetupParams {
        travel_ticks: (0, 0),
        bus_watchdog: 0,
    };
    let mut start = [0u32; 4];
    for (k, id) in d.ids.iter().enumerate() {
        dxl::set_up(&mut bus, *id, &params).unwrap();
        start[k] = bus.read(*id, x::PRESENT_POSITION).unwrap();
    }
    bus.timing.return_delay_us = 0;
    let map = ServoMap::from(&runtime.config.robot);
    let mut bridge = Bridge::new(d, map, start, 0, u64::MAX);
    let period = std::time::Duration::from_micros(5_000);
    let (mut counted, mut healthy, mut faults) = (0u64, 0u64, 0u64);
    let mut last = None;
    for cycle in 1..=1_050u64 {
        // 0.5 mm sine on q1 around the start: new ticks every cycle.
        let q1 = runtime.rt.plant.start_q_mm[0] + 0.5 * (cycle as f64 * 0.02).sin();
        let command = CommandMsg {
            cycle,
            t_ns: cycle,
            q_mm: [q1, runtime.rt.plant.start_q_mm[1]],
        };
        let deadline = std::time::Instant::now() + period;
        let count = cycle > 50; // warm-up: the pty and the histograms settle
        COUNT.with(|c| c.set(0));
        COUNTING.with(|on| on.set(count));
        let s = bridge.cycle(&mut bus, Some(command), cycle, deadline);
        COUNTING.with(|on| on.set(false));
        // The claim is for a healthy bus: a cycle with a lost reply builds an error (which
        // names the port) and is left out. A loaded machine loses a few (the emulator is
        // starved of CPU past the 5 ms cycle).
        if count && s.bus_faults == faults {
            counted += COUNT.with(|c| c.get());
            healthy += 1;
        }
        faults = s.bus_faults;
        last = Some(s);
        std::thread::sleep(deadline.saturating_duration_since(std::time::Instant::now()));
    }
    let s = last.unwrap();
    assert!(healthy >= 900, "{healthy} healthy cycles of 1,000: {s:?}");
    assert!(
        (s.q_mm[0] - runtime.rt.plant.start_q_mm[0]).abs() < 0.6,
        "the servos follow the goals: {s:?}"
    );
    assert_eq!(
        counted, 0,
        "allocations inside {healthy} healthy bus cycles"
    );
}
