//! `hvs bench ...`: measurements that are not part of the library: the control loop's latency
//! against cyclictest (`latency`, with `cyclictest`'s output and the pairing of late wake-ups),
//! the frame hop between processes (`ipc`), DLBVS inference against onnxruntime (`dlbvs`) and
//! the servo bus cycle against its wire time (`servo`).

pub mod capture;
pub mod cyclictest;
pub mod dlbvs;
pub mod ipc;
pub mod latency;
mod mcap_load;
mod sampler;
pub mod servo;

/// `hvs bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub what: Bench,
}

#[derive(clap::Subcommand, Debug)]
pub enum Bench {
    /// One-way frame hop between two processes: the runtime's shared-memory ports (read in
    /// place) against a Unix stream socket (copied), for 1 KB, 150 KB and 1 MB payloads:
    /// p50/p99 and the ratio.
    Ipc(ipc::Args),
    /// The receiving process of `hvs bench ipc` (started by it).
    #[command(hide = true)]
    IpcPeer(ipc::PeerArgs),
    /// Control-loop wake-up latency against cyclictest side by side, idle and loaded, with the
    /// pairing of late wake-ups and an A/A control; then capture -> command from `hvs run`.
    Latency(latency::Args),
    /// DLBVS inference latency: tract p50/p99 per frame vs onnxruntime (1 thread each).
    Dlbvs(dlbvs::Args),
    /// The servo bus cycle (SYNC WRITE + SYNC READ of 4 XL430) through the emulator at 57600
    /// and 1,000,000 baud: p50/p99 against the wire-time bound of the packets, and the bus rate
    /// that leaves.
    Servo(servo::Args),
    /// An MJPEG camera frame (2048 x 1536, quality 85, rendered or from a file) to the
    /// controller's image: the DCT-scaled decode against a full-size decode and resample of
    /// the same frame in the same run.
    Capture(capture::Args),
}

/// `a` and `b` timed `runs` times each in the same run, alternating which goes first (so the
/// machine's stalls hit both alike): each one's times (us), sorted.
pub fn interleaved_us(
    runs: usize,
    mut a: impl FnMut(),
    mut b: impl FnMut(),
) -> (Vec<f64>, Vec<f64>) {
    let time = |f: &mut dyn FnMut()| {
        let t = std::time::Instant::now();
        f();
        t.elapsed().as_secs_f64() * 1e6
    };
    let (mut ta, mut tb) = (Vec::with_capacity(runs), Vec::with_capacity(runs));
    for k in 0..runs {
        if k % 2 == 0 {
            ta.push(time(&mut a));
            tb.push(time(&mut b));
        } else {
            tb.push(time(&mut b));
            ta.push(time(&mut a));
        }
    }
    ta.sort_by(f64::total_cmp);
    tb.sort_by(f64::total_cmp);
    (ta, tb)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.what {
        Bench::Ipc(a) => ipc::run(a),
        Bench::IpcPeer(a) => ipc::peer(a),
        Bench::Latency(a) => latency::run(a),
        Bench::Dlbvs(a) => dlbvs::run(a),
        Bench::Servo(a) => servo::run(a),
        Bench::Capture(a) => capture::run(a),
    }
}
