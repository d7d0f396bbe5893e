//! `hvs bench ...`: measurements that are not part of the library: the control loop's latency
//! against cyclictest (`latency`, with `cyclictest`'s output and the pairing of late wake-ups),
//! the frame hop between processes (`ipc`) and DLBVS inference against onnxruntime (`dlbvs`).

pub mod cyclictest;
pub mod dlbvs;
pub mod ipc;
pub mod latency;
mod sampler;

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
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.what {
        Bench::Ipc(a) => ipc::run(a),
        Bench::IpcPeer(a) => ipc::peer(a),
        Bench::Latency(a) => latency::run(a),
        Bench::Dlbvs(a) => dlbvs::run(a),
    }
}
