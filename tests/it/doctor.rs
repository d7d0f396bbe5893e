//! `hvs doctor`: each check's verdicts on fake /proc, /sys, /dev and /etc trees, and the real
//! state of this host through the binary.

use crate::common;

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;

use hvs::io::doctor::{checks, ready, Check, Host, IpcCensus, Needs, Verdict};

/// A fake host root in a temporary folder.
struct Fake {
    root: PathBuf,
}

/// The uid and gid files created here get (the fake process is never their owner).
fn owner(path: &Path) -> (u32, u32) {
    let m = std::fs::metadata(path).unwrap();
    (m.uid(), m.gid())
}

impl Fake {
    fn new(tag: &str) -> Self {
        let root = common::tmpdir(&format!("doctor-{tag}"));
        std::fs::create_dir_all(root.join("dev/shm")).unwrap();
        Self { root }
    }

    fn file(&self, abs: &str, contents: &str) -> &Self {
        let p = self.root.join(abs.trim_start_matches('/'));
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, contents).unwrap();
        self
    }

    fn mode(&self, abs: &str, mode: u32) -> &Self {
        let p = self.root.join(abs.trim_start_matches('/'));
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
        self
    }

    /// The gid of the files in this tree.
    fn gid(&self) -> u32 {
        owner(&self.root).1
    }

    /// This "process": a user who owns none of the tree's files, in `groups`.
    fn user(&self, groups: &[u32], cap_eff: u64, rtprio: &str, memlock: &str) -> &Self {
        let uid = owner(&self.root).0 + 1;
        let groups: Vec<String> = groups.iter().map(ToString::to_string).collect();
        self.file(
            "/proc/self/status",
            &format!(
                "Name:\thvs\nUid:\t{uid}\t{uid}\t{uid}\t{uid}\nGid:\t{uid}\t{uid}\t{uid}\t{uid}\nGroups:\t{}\nCapEff:\t{cap_eff:016x}\n",
                groups.join(" ")
            ),
        )
        .file(
            "/proc/self/limits",
            &format!("Limit Soft Limit Hard Limit Units\nMax locked memory         {memlock}              {memlock}              bytes\nMax realtime priority     {rtprio}                    {rtprio}\n"),
        )
    }

    fn root_user(&self) -> &Self {
        self.file(
            "/proc/self/status",
            "Uid:\t0\t0\t0\t0\nGid:\t0\t0\t0\t0\nGroups:\t\nCapEff:\t000001ffffffffff\n",
        )
        .file(
            "/proc/self/limits",
            "Max locked memory 8388608 8388608 bytes\nMax realtime priority 0 0\n",
        )
    }

    fn run(&self, needs: &Needs) -> Vec<Check> {
        checks(&Host::new(&self.root), needs, None)
    }

    fn check(&self, needs: &Needs, name: &str) -> Check {
        self.run(needs)
            .into_iter()
            .find(|c| c.name == name)
            .unwrap_or_else(|| panic!("no check {name}"))
    }
}

fn needs() -> Needs {
    Needs {
        control_cpu: Some(1),
        fifo_priority: 80,
        lock_memory: true,
        memlock_bytes: 256 << 20,
        zero_dma_latency: true,
        shm_bytes: 1,
        serial_port: None,
        latency_timer_ms: 1,
    }
}

fn verdict(c: &Check, want: Verdict) {
    assert_eq!(c.verdict, want, "{c:?}");
    assert_eq!(c.fix.is_some(), want != Verdict::Pass, "{c:?}");
}

#[test]
fn preempt_rt_is_read_from_sys_kernel_realtime_or_uname() {
    let f = Fake::new("rt");
    f.root_user()
        .file("/proc/sys/kernel/version", "#1 SMP PREEMPT_DYNAMIC @0");
    let c = f.check(&needs(), "preempt-rt");
    verdict(&c, Verdict::Fail);
    assert!(c.found.contains("PREEMPT_DYNAMIC"), "{c:?}");
    assert!(c.fix.unwrap().contains("PREEMPT_RT kernel"));
    f.file("/sys/kernel/realtime", "1\n");
    verdict(&f.check(&needs(), "preempt-rt"), Verdict::Pass);
    let g = Fake::new("rt-uname");
    g.root_user().file(
        "/proc/sys/kernel/version",
        "#1 SMP PREEMPT_RT Debian 6.1.0-rt",
    );
    verdict(&g.check(&needs(), "preempt-rt"), Verdict::Pass);
}

#[test]
fn sched_fifo_needs_root_cap_sys_nice_or_the_rtprio_limit() {
    let f = Fake::new("fifo");
    f.root_user();
    let c = f.check(&needs(), "sched-fifo");
    verdict(&c, Verdict::Pass);
    assert!(c.found.contains("root"));
    f.user(&[], 0, "0", "8388608");
    let c = f.check(&needs(), "sched-fifo");
    verdict(&c, Verdict::Fail);
    assert!(c.fix.unwrap().contains("LimitRTPRIO"));
    f.user(&[], 0, "50", "8388608");
    verdict(&f.check(&needs(), "sched-fifo"), Verdict::Fail);
    f.user(&[], 0, "95", "8388608");
    verdict(&f.check(&needs(), "sched-fifo"), Verdict::Pass);
    f.user(&[], 1 << 23, "0", "8388608");
    let c = f.check(&needs(), "sched-fifo");
    verdict(&c, Verdict::Pass);
    assert!(c.found.contains("CAP_SYS_NICE"));
    f.user(&[], 0, "0", "8388608");
    let none = Needs {
        fifo_priority: 0,
        ..needs()
    };
    verdict(&f.check(&none, "sched-fifo"), Verdict::Pass);
}

#[test]
fn memory_locking_needs_root_cap_ipc_lock_or_a_large_enough_limit() {
    let f = Fake::new("memlock");
    f.user(&[], 0, "0", "8388608");
    let c = f.check(&needs(), "memlock");
    verdict(&c, Verdict::Fail);
    assert!(
        c.found.contains("8192 KiB") && c.found.contains("256 MiB"),
        "{c:?}"
    );
    f.user(&[], 0, "0", "unlimited");
    verdict(&f.check(&needs(), "memlock"), Verdict::Pass);
    f.user(&[], 0, "0", &(1u64 << 30).to_string());
    verdict(&f.check(&needs(), "memlock"), Verdict::Pass);
    f.user(&[], 1 << 14, "0", "8388608");
    verdict(&f.check(&needs(), "memlock"), Verdict::Pass);
}

#[test]
fn the_control_cpu_should_be_isolated_and_alone_on_its_core() {
    let f = Fake::new("cpus");
    f.root_user()
        .file("/sys/devices/system/cpu/isolated", "\n")
        .file(
            "/sys/devices/system/cpu/cpu1/topology/thread_siblings_list",
            "1,5\n",
        );
    let c = f.check(&needs(), "isolated-cpus");
    verdict(&c, Verdict::Warn);
    assert!(c
        .fix
        .unwrap()
        .contains("isolcpus=1 nohz_full=1 rcu_nocbs=1"));
    let smt = f.check(&needs(), "smt-siblings");
    verdict(&smt, Verdict::Warn);
    assert!(smt.found.contains("CPU 5"), "{smt:?}");
    f.file("/sys/devices/system/cpu/isolated", "1-2\n")
        .file("/sys/devices/system/cpu/nohz_full", "1-2\n");
    let c = f.check(&needs(), "isolated-cpus");
    verdict(&c, Verdict::Pass);
    assert!(c.found.contains("isolated: 1,2"), "{c:?}");
    verdict(&f.check(&needs(), "smt-siblings"), Verdict::Warn);
    f.file("/sys/devices/system/cpu/isolated", "1,5\n");
    verdict(&f.check(&needs(), "smt-siblings"), Verdict::Pass);
    f.file(
        "/sys/devices/system/cpu/cpu1/topology/thread_siblings_list",
        "1\n",
    );
    verdict(&f.check(&needs(), "smt-siblings"), Verdict::Pass);
    let unpinned = Needs {
        control_cpu: None,
        ..needs()
    };
    verdict(&f.check(&unpinned, "isolated-cpus"), Verdict::Warn);
}

#[test]
fn the_governor_should_be_performance() {
    let f = Fake::new("governor");
    f.root_user();
    let c = f.check(&needs(), "cpu-governor");
    verdict(&c, Verdict::Pass);
    assert!(c.found.contains("no cpufreq"));
    let gov = "/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor";
    f.file(gov, "powersave\n");
    let c = f.check(&needs(), "cpu-governor");
    verdict(&c, Verdict::Warn);
    assert!(c.fix.unwrap().contains("-g performance"));
    f.file(gov, "performance\n");
    verdict(&f.check(&needs(), "cpu-governor"), Verdict::Pass);
}

#[test]
fn cpu_dma_latency_must_be_writable_when_control_asks_for_it() {
    let f = Fake::new("dma");
    f.user(&[], 0, "0", "8388608");
    verdict(&f.check(&needs(), "cpu-dma-latency"), Verdict::Warn);
    f.file("/dev/cpu_dma_latency", "")
        .mode("/dev/cpu_dma_latency", 0o600);
    let c = f.check(&needs(), "cpu-dma-latency");
    verdict(&c, Verdict::Warn);
    assert!(c.found.contains("not writable"));
    f.user(&[f.gid()], 0, "0", "8388608")
        .mode("/dev/cpu_dma_latency", 0o660);
    verdict(&f.check(&needs(), "cpu-dma-latency"), Verdict::Pass);
    let off = Needs {
        zero_dma_latency: false,
        ..needs()
    };
    f.user(&[], 0, "0", "8388608");
    verdict(&f.check(&off, "cpu-dma-latency"), Verdict::Pass);
}

#[test]
fn irqbalance_without_banned_cpus_is_a_warning() {
    let f = Fake::new("irq");
    f.root_user().file("/proc/77/comm", "bash\n");
    verdict(&f.check(&needs(), "irqbalance"), Verdict::Pass);
    f.file("/proc/812/comm", "irqbalance\n");
    let c = f.check(&needs(), "irqbalance");
    verdict(&c, Verdict::Warn);
    assert!(c.found.contains("pid 812"));
    f.file("/etc/default/irqbalance", "IRQBALANCE_BANNED_CPULIST=1\n");
    verdict(&f.check(&needs(), "irqbalance"), Verdict::Pass);
}

#[test]
fn cameras_must_be_accessible() {
    let f = Fake::new("camera");
    f.user(&[], 0, "0", "8388608");
    verdict(&f.check(&needs(), "camera"), Verdict::Warn);
    f.file("/dev/video0", "").mode("/dev/video0", 0o660);
    let c = f.check(&needs(), "camera");
    verdict(&c, Verdict::Fail);
    assert!(c.found.contains("/dev/video0") && c.fix.unwrap().contains("group video"));
    f.user(&[f.gid()], 0, "0", "8388608");
    verdict(&f.check(&needs(), "camera"), Verdict::Pass);
}

#[test]
fn the_serial_bus_must_exist_be_accessible_and_have_a_short_latency_timer() {
    let f = Fake::new("serial");
    f.user(&[], 0, "0", "8388608");
    verdict(&f.check(&needs(), "serial-bus"), Verdict::Pass);
    let bus = Needs {
        serial_port: Some("/dev/ttyUSB0".into()),
        ..needs()
    };
    let c = f.check(&bus, "serial-bus");
    verdict(&c, Verdict::Fail);
    assert!(c.found.contains("/dev/ttyUSB0: absent"));
    f.file("/dev/ttyUSB0", "").mode("/dev/ttyUSB0", 0o660).file(
        "/etc/group",
        &format!("video:x:{}:\ndialout:x:{}:\n", f.gid() + 7, f.gid()),
    );
    let c = f.check(&bus, "serial-bus");
    verdict(&c, Verdict::Fail);
    assert!(
        c.fix.as_ref().unwrap().contains("usermod -aG dialout"),
        "{c:?}"
    );
    f.user(&[f.gid()], 0, "0", "8388608")
        .file("/sys/bus/usb-serial/devices/ttyUSB0/latency_timer", "16\n");
    let c = f.check(&bus, "serial-bus");
    verdict(&c, Verdict::Warn);
    assert!(c.found.contains("16 ms") && c.fix.unwrap().contains("99-hvs.rules"));
    f.file("/sys/bus/usb-serial/devices/ttyUSB0/latency_timer", "1\n");
    verdict(&f.check(&bus, "serial-bus"), Verdict::Pass);
}

#[test]
fn shared_memory_stale_nodes_and_cyclictest() {
    let f = Fake::new("misc");
    f.root_user();
    verdict(&f.check(&needs(), "dev-shm"), Verdict::Pass);
    std::fs::remove_dir(f.root.join("dev/shm")).unwrap();
    let c = f.check(&needs(), "dev-shm");
    verdict(&c, Verdict::Fail);
    assert!(c.found.contains("not mounted"));
    verdict(&f.check(&needs(), "cyclictest"), Verdict::Warn);
    f.file("/usr/bin/cyclictest", "");
    verdict(&f.check(&needs(), "cyclictest"), Verdict::Pass);
    let host = Host::new(&f.root);
    let stale = checks(&host, &needs(), Some(IpcCensus { dead_nodes: 3 }));
    let c = stale.iter().find(|c| c.name == "stale-iceoryx2").unwrap();
    verdict(c, Verdict::Warn);
    assert!(c.found.contains("3 dead"));
    assert!(!ready(&stale), "dev-shm failed, so the host is not ready");
}

/// This VM as it is: not PREEMPT_RT (FAIL, with the fix), SCHED_FIFO allowed when run as root;
/// the exit status is non-zero because something FAILs.
#[test]
fn hvs_doctor_reports_this_host() {
    let out = Command::new(env!("CARGO_BIN_EXE_hvs"))
        .current_dir(common::repo())
        .args(["doctor", "--json"])
        .output()
        .unwrap();
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let check = |name: &str| {
        report["checks"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["name"] == name)
            .unwrap_or_else(|| panic!("no {name} in {report}"))
            .clone()
    };
    assert_eq!(report["checks"].as_array().unwrap().len(), 13);
    let rt = check("preempt-rt");
    let realtime = std::fs::read_to_string("/sys/kernel/realtime").is_ok_and(|s| s.trim() == "1");
    if realtime {
        assert_eq!(rt["verdict"], "PASS", "{rt}");
    } else {
        assert_eq!(rt["verdict"], "FAIL", "{rt}");
        assert!(rt["fix"].as_str().unwrap().contains("PREEMPT_RT"));
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("not ready"), "{err}");
    }
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        let fifo = check("sched-fifo");
        assert_eq!(fifo["verdict"], "PASS", "{fifo}");
        assert!(fifo["found"].as_str().unwrap().contains("root"));
    }
    let fails = report["checks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["verdict"] == "FAIL")
        .count();
    assert_eq!(report["fail"], fails);
}

#[test]
fn hvs_doctor_reads_a_fake_root_and_passes_a_ready_host() {
    let f = Fake::new("ready");
    f.root_user()
        .file("/sys/kernel/realtime", "1\n")
        .file("/proc/sys/kernel/version", "#1 SMP PREEMPT_RT")
        .file("/sys/devices/system/cpu/isolated", "1\n")
        .file(
            "/sys/devices/system/cpu/cpu1/topology/thread_siblings_list",
            "1\n",
        )
        .file("/dev/cpu_dma_latency", "")
        .file("/dev/video0", "")
        .file("/usr/bin/cyclictest", "");
    let out = Command::new(env!("CARGO_BIN_EXE_hvs"))
        .current_dir(common::repo())
        .args(["doctor", "--root"])
        .arg(&f.root)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert_eq!(
        text.lines().filter(|l| l.starts_with("PASS  ")).count(),
        13,
        "{text}"
    );
    assert!(text.contains("0 FAIL, 0 WARN, 13 PASS"), "{text}");
}

/// `hvs camera list` names every V4L2 node of this machine, and on a machine without a camera
/// says so and succeeds; `hvs camera controls` of a node that is not a camera names it and fails.
#[test]
fn camera_list_says_what_this_machine_has() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["camera", "list"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    let nodes: Vec<String> = std::fs::read_dir("/dev")
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("video"))
        .collect();
    if nodes.is_empty() {
        assert_eq!(
            text.trim(),
            "no V4L2 camera on this machine (no /dev/video* node)"
        );
    }
    for n in &nodes {
        assert!(
            text.contains(&format!("/dev/{n}")),
            "{n} not listed: {text}"
        );
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hvs"))
        .args(["camera", "controls", "--v4l2", "/dev/null"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/dev/null: VIDIOC_QUERY"), "{err}");
}
