//! The kernel and the CPUs: PREEMPT_RT, isolated CPUs, frequency governor, SMT, irqbalance.

use super::{parse_cpu_list, Check, Host, Needs};

const GUIDE: &str = "docs/deploy.md";

/// A PREEMPT_RT kernel (`/sys/kernel/realtime` = 1, or PREEMPT_RT in `uname -v`).
pub fn preempt_rt(host: &Host) -> Check {
    let name = "preempt-rt";
    let version = host.read("/proc/sys/kernel/version").unwrap_or_default();
    let flag = host.read("/sys/kernel/realtime");
    if flag.as_deref() == Some("1") || version.contains("PREEMPT_RT") {
        return Check::pass(name, format!("PREEMPT_RT kernel (uname -v: {version})"));
    }
    Check::fail(
        name,
        format!("not a PREEMPT_RT kernel (uname -v: {version}; /sys/kernel/realtime absent or 0)"),
        format!("boot a PREEMPT_RT kernel (Debian: apt install linux-image-rt-amd64; Ubuntu: pro enable realtime-kernel); {GUIDE} \"Kernel\""),
    )
}

fn kernel_line_fix(cpu: usize) -> String {
    format!("add isolcpus={cpu} nohz_full={cpu} rcu_nocbs={cpu} to the kernel command line (rt-config/deploy/kernel-cmdline.md)")
}

/// The control CPU among the isolated (`isolcpus`) CPUs, and whether it is tickless.
pub fn isolated_cpus(host: &Host, needs: &Needs) -> Check {
    let name = "isolated-cpus";
    let Some(cpu) = needs.control_cpu else {
        return Check::warn(
            name,
            "control is not pinned to a CPU (rt.toml [control] cpu absent)",
            "set [control] cpu to an isolated CPU",
        );
    };
    let list = |abs| {
        host.read(abs)
            .and_then(|s| parse_cpu_list(&s))
            .unwrap_or_default()
    };
    let isolated = list("/sys/devices/system/cpu/isolated");
    let nohz = list("/sys/devices/system/cpu/nohz_full");
    let found = format!(
        "control CPU {cpu}; isolated: {}; nohz_full: {}",
        show(&isolated),
        show(&nohz)
    );
    if isolated.contains(&cpu) {
        Check::pass(name, found)
    } else {
        Check::warn(name, found, kernel_line_fix(cpu))
    }
}

fn show(cpus: &[usize]) -> String {
    if cpus.is_empty() {
        return "none".into();
    }
    cpus.iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(",")
}

/// The control CPU's frequency governor (`performance` keeps it from ramping up on each wake-up).
pub fn cpu_governor(host: &Host, needs: &Needs) -> Check {
    let name = "cpu-governor";
    let cpu = needs.control_cpu.unwrap_or(0);
    let abs = format!("/sys/devices/system/cpu/cpu{cpu}/cpufreq/scaling_governor");
    match host.read(&abs) {
        None => Check::pass(
            name,
            format!("CPU {cpu}: no cpufreq (a fixed clock, or a VM's)"),
        ),
        Some(g) if g == "performance" => Check::pass(name, format!("CPU {cpu}: performance")),
        Some(g) => Check::warn(
            name,
            format!("CPU {cpu}: {g}"),
            format!("cpupower -c {cpu} frequency-set -g performance (the systemd unit's ExecStartPre does it)"),
        ),
    }
}

/// Other hardware threads on the control CPU's core (they share its caches and pipeline).
pub fn smt_siblings(host: &Host, needs: &Needs) -> Check {
    let name = "smt-siblings";
    let cpu = needs.control_cpu.unwrap_or(0);
    let abs = format!("/sys/devices/system/cpu/cpu{cpu}/topology/thread_siblings_list");
    let Some(siblings) = host.read(&abs).and_then(|s| parse_cpu_list(&s)) else {
        return Check::pass(name, format!("CPU {cpu}: no topology exposed"));
    };
    let others: Vec<usize> = siblings.into_iter().filter(|&c| c != cpu).collect();
    if others.is_empty() {
        return Check::pass(name, format!("CPU {cpu} has its core to itself"));
    }
    let isolated = host
        .read("/sys/devices/system/cpu/isolated")
        .and_then(|s| parse_cpu_list(&s))
        .unwrap_or_default();
    let found = format!("CPU {cpu} shares its core with CPU {}", show(&others));
    if others.iter().all(|c| isolated.contains(c)) {
        Check::pass(name, format!("{found} (isolated too)"))
    } else {
        Check::warn(
            name,
            found,
            format!(
                "isolate CPU {} as well, or turn SMT off (nosmt on the kernel command line)",
                show(&others)
            ),
        )
    }
}

/// irqbalance moves interrupts onto the isolated CPUs unless told not to.
pub fn irqbalance(host: &Host) -> Check {
    let name = "irqbalance";
    let running = host
        .list("/proc")
        .iter()
        .filter(|p| p.bytes().all(|b| b.is_ascii_digit()))
        .find(|p| host.read(&format!("/proc/{p}/comm")).as_deref() == Some("irqbalance"))
        .cloned();
    match running {
        None => Check::pass(name, "not running"),
        Some(pid) => {
            let banned = host
                .read("/etc/default/irqbalance")
                .unwrap_or_default()
                .lines()
                .any(|l| l.trim_start().starts_with("IRQBALANCE_BANNED_CPULIST="));
            if banned {
                Check::pass(
                    name,
                    format!("running (pid {pid}), IRQBALANCE_BANNED_CPULIST set"),
                )
            } else {
                Check::warn(
                    name,
                    format!("running (pid {pid}) with no banned CPUs"),
                    "set IRQBALANCE_BANNED_CPULIST=<the isolated CPUs> in /etc/default/irqbalance and restart it",
                )
            }
        }
    }
}
