//! `hvs doctor`: the host's readiness for the real-time runtime, one line per check.

use std::path::PathBuf;

use anyhow::Result;

use hvs::config::{load_validated, Actuator, DoctorConfig};
use hvs::io::doctor::{self, Host, IpcCensus, Needs, Verdict};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: super::runtime_args::RuntimeArgs,
    /// What the checks ask beyond rt.toml (locked memory, shared memory, latency timer).
    #[arg(long, default_value = "rt-config/doctor.toml")]
    pub doctor_config: PathBuf,
    /// Print the checks as JSON.
    #[arg(long)]
    pub json: bool,
    /// Read /proc, /sys, /dev and /etc under this folder instead of / (tests use fake trees;
    /// the iceoryx2 check is then skipped).
    #[arg(long, default_value = "/", hide = true)]
    pub root: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let runtime = args.rt.load()?;
    let d: DoctorConfig = load_validated(&args.doctor_config)?;
    let rt = &runtime.rt;
    let scheds = [&rt.capture, &rt.infer, &rt.control];
    let needs = Needs {
        control_cpu: rt.control.cpu,
        fifo_priority: scheds.iter().map(|s| s.fifo_priority).max().unwrap_or(0),
        lock_memory: scheds.iter().any(|s| s.lock_memory),
        memlock_bytes: d.memlock_mib << 20,
        zero_dma_latency: rt.control.zero_dma_latency,
        shm_bytes: d.shm_mib << 20,
        serial_port: match rt.actuator {
            Actuator::Dynamixel => rt.dynamixel.port.clone(),
            Actuator::Sim => None,
        },
        latency_timer_ms: d.latency_timer_ms,
    };
    let census = if args.root == std::path::Path::new("/") {
        Some(IpcCensus {
            dead_nodes: hvs::runtime::ports::dead_nodes()?,
        })
    } else {
        None
    };
    let checks = doctor::checks(&Host::new(&args.root), &needs, census);
    let count = |v| checks.iter().filter(|c| c.verdict == v).count();
    let (fails, warns, passes) = (
        count(Verdict::Fail),
        count(Verdict::Warn),
        count(Verdict::Pass),
    );
    if args.json {
        let report = serde_json::json!({
            "checks": checks,
            "fail": fails,
            "warn": warns,
            "pass": passes,
            "guide": "docs/deploy.md",
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for c in &checks {
            let fix = c
                .fix
                .as_ref()
                .map_or(String::new(), |f| format!(" -- fix: {f}"));
            println!("{}  {:<16} {}{fix}", c.verdict, c.name, c.found);
        }
        println!("hvs doctor: {fails} FAIL, {warns} WARN, {passes} PASS (docs/deploy.md walks through each fix)");
    }
    if !doctor::ready(&checks) {
        anyhow::bail!("{fails} check(s) FAIL: this host is not ready for hvs run");
    }
    Ok(())
}
