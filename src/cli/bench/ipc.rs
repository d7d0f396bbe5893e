//! `hvs bench ipc`: one-way latency of a frame hop between two processes, through the runtime's
//! shared-memory ports (written and read in place) against a Unix stream socket (copied through
//! the kernel), for several payload sizes.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};

use hvs::io::report;
use hvs::runtime::ports::topic::Delivery;
use hvs::runtime::ports::{Instance, IpcError, Topic, ZeroCopySend};
use hvs::runtime::rt::monotonic_ns;

/// Payload sizes measured (1 KB, a 224 x 224 RGB frame's 150 KB, 1 MB).
const HOP_SIZES: [usize; 3] = [1024, 150 * 1024, 1024 * 1024];
/// Payloads the shared-memory receiver discards first (connection warm-up).
const WARMUP: usize = 50;
/// Between two payloads.
const GAP: Duration = Duration::from_millis(1);
/// Longest a receiver waits for all its payloads.
const RECEIVE_TIMEOUT: Duration = Duration::from_secs(60);
/// Time the receiving process gets to connect before the sender starts.
const CONNECT_WAIT: Duration = Duration::from_millis(500);

/// `hvs bench ipc`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Messages per transport and size (one per millisecond).
    #[arg(long, default_value_t = 2000)]
    pub count: usize,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The receiving process of `hvs bench ipc` (started by it).
#[derive(clap::Args, Debug)]
pub struct PeerArgs {
    /// shm or socket.
    #[arg(long)]
    pub transport: String,
    #[arg(long)]
    pub size: usize,
    #[arg(long)]
    pub count: usize,
    /// Instance of the hop's service, or socket path.
    #[arg(long)]
    pub at: String,
}

/// A payload of `N` bytes with the send time in front.
#[derive(Debug, ZeroCopySend)]
#[repr(C)]
struct Blob<const N: usize> {
    t_send_ns: u64,
    seq: u64,
    data: [u8; N],
}

/// Latency figures of one transport and size (microseconds).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct HopStats {
    transport: String,
    size_bytes: usize,
    samples: usize,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

fn stats(transport: &str, size: usize, mut lat_ns: Vec<u64>) -> HopStats {
    lat_ns.sort_unstable();
    let pick = |p: f64| {
        if lat_ns.is_empty() {
            return f64::NAN;
        }
        let rank = ((p / 100.0) * lat_ns.len() as f64).ceil().max(1.0) as usize;
        lat_ns[rank.min(lat_ns.len()) - 1] as f64 / 1e3
    };
    HopStats {
        transport: transport.to_string(),
        size_bytes: size,
        samples: lat_ns.len(),
        p50_us: pick(50.0),
        p99_us: pick(99.0),
        max_us: lat_ns.last().map_or(f64::NAN, |v| *v as f64 / 1e3),
    }
}

/// The hop's topic, in an instance of its own per size (`--at`): queued, a few deep.
const fn hop_topic<const N: usize>() -> Topic<Blob<N>> {
    Topic::service("hop", Delivery::Queued)
}
/// Slack of the hop's queue.
const HOP_DEPTH: usize = 4;

/// Sender side over shared memory: `count` payloads, one per `GAP`, written in place (only the
/// header; the data is the loaned memory as it is).
fn send_shm<const N: usize>(instance: &str, count: usize) -> Result<(), IpcError> {
    let (instance, _) = Instance::join(instance, HOP_DEPTH)?;
    let publ = instance.publisher(hop_topic::<N>())?;
    for seq in 1..=count as u64 {
        // SAFETY: every field is written: the data (the producer's frame, filled before the
        // send time is taken, as the socket sender's buffer is), then the header.
        unsafe {
            publ.send_in_place(|p: *mut Blob<N>| {
                core::ptr::addr_of_mut!((*p).data)
                    .cast::<u8>()
                    .write_bytes(seq as u8, N);
                core::ptr::addr_of_mut!((*p).seq).write(seq);
                core::ptr::addr_of_mut!((*p).t_send_ns).write(monotonic_ns());
            })?;
        }
        std::thread::sleep(GAP);
    }
    Ok(())
}

/// Receiver side over shared memory: busy-polls until the sender's last payload (`WARMUP +
/// count`; the queue overflows by dropping its oldest, so the newest always arrives) or the
/// timeout; returns the latencies of those after the first `WARMUP` received (fewer than `count`
/// when a loaded machine let the queue overflow).
fn receive_shm<const N: usize>(instance: &str, count: usize) -> Result<Vec<u64>, IpcError> {
    let last = (count + WARMUP) as u64;
    let (instance, _) = Instance::join(instance, HOP_DEPTH)?;
    let sub = instance.subscriber(hop_topic::<N>())?;
    let mut lat = Vec::with_capacity(count + WARMUP);
    let t0 = std::time::Instant::now();
    while t0.elapsed() < RECEIVE_TIMEOUT {
        if let Some(s) = sub.receive()? {
            lat.push(monotonic_ns().saturating_sub(s.payload().t_send_ns));
            if s.payload().seq >= last {
                break;
            }
        }
    }
    Ok(lat.split_off(WARMUP.min(lat.len())))
}

/// Sender side over a Unix stream socket: header + `size` bytes per message.
fn send_socket(stream: &mut UnixStream, size: usize, count: usize) -> std::io::Result<()> {
    let mut buf = vec![0u8; 16 + size];
    for seq in 1..=count as u64 {
        buf[8..16].copy_from_slice(&seq.to_ne_bytes());
        buf[..8].copy_from_slice(&monotonic_ns().to_ne_bytes());
        stream.write_all(&buf)?;
        std::thread::sleep(GAP);
    }
    Ok(())
}

/// Receiver side over a Unix stream socket.
fn receive_socket(stream: &mut UnixStream, size: usize, count: usize) -> std::io::Result<Vec<u64>> {
    let mut buf = vec![0u8; 16 + size];
    let mut lat = Vec::with_capacity(count);
    for _ in 0..count {
        stream.read_exact(&mut buf)?;
        let now = monotonic_ns();
        let mut t = [0u8; 8];
        t.copy_from_slice(&buf[..8]);
        lat.push(now.saturating_sub(u64::from_ne_bytes(t)));
    }
    Ok(lat)
}

/// `hvs bench ipc-peer`: receives and prints its latencies as JSON on stdout.
pub fn peer(args: PeerArgs) -> Result<()> {
    let PeerArgs {
        transport,
        size,
        count,
        at,
    } = args;
    let lat = match transport.as_str() {
        "shm" => match size {
            1024 => receive_shm::<1024>(&at, count)?,
            153_600 => receive_shm::<153_600>(&at, count)?,
            1_048_576 => receive_shm::<1_048_576>(&at, count)?,
            other => bail!("--size {other}: one of {HOP_SIZES:?}"),
        },
        "socket" => {
            let mut s = UnixStream::connect(&at).with_context(|| format!("connecting to {at}"))?;
            receive_socket(&mut s, size, count)?
        }
        other => bail!("--transport {other}: shm or socket"),
    };
    println!("{}", serde_json::to_string(&stats(&transport, size, lat))?);
    Ok(())
}

fn spawn_peer(transport: &str, size: usize, count: usize, at: &str) -> Result<std::process::Child> {
    std::process::Command::new(std::env::current_exe()?)
        .args(["bench", "ipc-peer", "--transport", transport, "--at", at])
        .args(["--size", &size.to_string(), "--count", &count.to_string()])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .context("starting the receiving process")
}

fn collect(child: std::process::Child) -> Result<HopStats> {
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!("receiving process failed ({})", out.status);
    }
    Ok(serde_json::from_slice(&out.stdout)?)
}

/// One size through shared memory, then through a socket.
fn hop(size: usize, count: usize) -> Result<(HopStats, HopStats)> {
    let name = format!("bench-{}-{size}", std::process::id());
    let child = spawn_peer("shm", size, count, &name)?;
    std::thread::sleep(CONNECT_WAIT);
    // The receiver counts only the last `count`; the first ones warm up the connection.
    let n = count + WARMUP;
    match size {
        1024 => send_shm::<1024>(&name, n)?,
        153_600 => send_shm::<153_600>(&name, n)?,
        _ => send_shm::<1_048_576>(&name, n)?,
    }
    let shm = collect(child)?;
    let path = std::env::temp_dir().join(format!("hvs-bench-{}-{size}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path)?;
    let child = spawn_peer("socket", size, count, &path.display().to_string())?;
    let (mut stream, _) = listener.accept()?;
    send_socket(&mut stream, size, count)?;
    let sock = collect(child)?;
    let _ = std::fs::remove_file(&path);
    Ok((shm, sock))
}

/// `hvs bench ipc`.
pub fn run(args: Args) -> Result<()> {
    let mut rows = Vec::new();
    for size in HOP_SIZES {
        let (shm, sock) = hop(size, args.count)?;
        println!(
            "{:>8} B  shared memory p50 {:>7.1} us p99 {:>7.1} us | Unix socket p50 {:>7.1} us p99 {:>7.1} us | socket / shared memory: p50 {:.1}x, p99 {:.1}x",
            size, shm.p50_us, shm.p99_us, sock.p50_us, sock.p99_us,
            sock.p50_us / shm.p50_us, sock.p99_us / shm.p99_us
        );
        rows.push(serde_json::json!({ "shared_memory": shm, "socket": sock }));
    }
    if let Some(path) = args.out {
        report::write_json(&path, &rows)?;
    }
    Ok(())
}
