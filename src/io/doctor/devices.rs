//! Devices and shared resources: /dev/shm, iceoryx2 leftovers, camera, serial bus, cyclictest.

use std::path::Path;

use super::{Check, Host, IpcCensus, Needs, ProcessFacts};

const RULES: &str = "rt-config/deploy/99-hvs.rules";

/// Free space of `/dev/shm` (bytes); None if it cannot be read.
fn free_bytes(path: &Path) -> Option<u64> {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).ok()?;
    let mut s = std::mem::MaybeUninit::<libc::statvfs>::zeroed();
    // SAFETY: statvfs writes one struct into `s` and reads the NUL-terminated `c`.
    let rc = unsafe { libc::statvfs(c.as_ptr(), s.as_mut_ptr()) };
    if rc != 0 {
        return None;
    }
    // SAFETY: statvfs returned 0, so it filled `s`.
    let s = unsafe { s.assume_init() };
    Some(s.f_bavail.saturating_mul(s.f_frsize))
}

/// `/dev/shm` has room for the services of one instance.
pub fn dev_shm(host: &Host, needs: &Needs) -> Check {
    let name = "dev-shm";
    let need_mib = needs.shm_bytes as f64 / (1u64 << 20) as f64;
    shm_verdict(
        free_bytes(&host.path("/dev/shm")),
        needs.shm_bytes,
        need_mib,
    )
    .unwrap_or_else(|| {
        Check::fail(
            name,
            "/dev/shm is not mounted",
            "mount a tmpfs on /dev/shm (systemd does by default)",
        )
    })
}

fn shm_verdict(free: Option<u64>, need: u64, need_mib: f64) -> Option<Check> {
    let name = "dev-shm";
    let free = free?;
    let found = format!(
        "{:.0} MiB free, one instance needs about {need_mib:.0} MiB",
        free as f64 / (1u64 << 20) as f64
    );
    Some(if free >= need {
        Check::pass(name, found)
    } else {
        Check::fail(
            name,
            found,
            "enlarge it: mount -o remount,size=1G /dev/shm (or /etc/fstab), or stop other users",
        )
    })
}

/// Resources of iceoryx2 nodes whose process died (a SIGKILLed run leaves them).
pub fn stale_ipc(census: Option<IpcCensus>) -> Check {
    let name = "stale-iceoryx2";
    let Some(census) = census else {
        return Check::pass(name, "not checked (not this host's root)");
    };
    match census.dead_nodes {
        0 => Check::pass(name, "no dead iceoryx2 nodes"),
        n => Check::warn(
            name,
            format!("{n} dead iceoryx2 node(s) left by processes that were killed"),
            "hvs run removes them when it starts; if they stay, remove /tmp/iceoryx2 and /dev/shm/iox2_* while no hvs process runs",
        ),
    }
}

/// The cameras (`/dev/video*`) and whether this user may open them.
pub fn camera(host: &Host, facts: &ProcessFacts) -> Check {
    let name = "camera";
    let videos: Vec<String> = host
        .list("/dev")
        .into_iter()
        .filter(|n| n.starts_with("video"))
        .collect();
    if videos.is_empty() {
        return Check::warn(
            name,
            "no /dev/video* device (hvs run renders the camera; hvs capture --v4l2 needs one)",
            "connect the camera; its driver creates /dev/videoN",
        );
    }
    let refused: Vec<String> = videos
        .iter()
        .filter(|v| {
            std::fs::metadata(host.path(&format!("/dev/{v}")))
                .is_ok_and(|m| !facts.may_read_write(&m))
        })
        .cloned()
        .collect();
    if refused.is_empty() {
        return Check::pass(name, format!("/dev/{} accessible", videos.join(", /dev/")));
    }
    Check::fail(
        name,
        format!(
            "not accessible to this user: /dev/{}",
            refused.join(", /dev/")
        ),
        format!("add the user to group video, or install {RULES}"),
    )
}

/// The servo bus adapter: present, accessible, and its USB latency timer at the configured ms.
pub fn serial(host: &Host, facts: &ProcessFacts, needs: &Needs) -> Check {
    let name = "serial-bus";
    let Some(port) = &needs.serial_port else {
        return Check::pass(
            name,
            "no serial device configured (the simulated plant, or the emulated servo bus)",
        );
    };
    let path = host.device(port);
    let Ok(meta) = std::fs::metadata(&path) else {
        return Check::fail(
            name,
            format!("{}: absent", port.display()),
            "connect the USB adapter (U2D2) or fix rt.toml [dynamixel] port",
        );
    };
    if !facts.may_read_write(&meta) {
        use std::os::unix::fs::MetadataExt;
        let group = host.group_name(meta.gid());
        return Check::fail(
            name,
            format!(
                "{}: not accessible to this user (group {group})",
                port.display()
            ),
            format!("add the user to group {group} (usermod -aG {group} $USER, then log in again)"),
        );
    }
    latency_timer(host, port, needs.latency_timer_ms)
}

/// The FTDI driver's latency timer (16 ms by default holds each reply that long).
fn latency_timer(host: &Host, port: &Path, want_ms: u32) -> Check {
    let name = "serial-bus";
    let real = std::fs::canonicalize(host.device(port)).unwrap_or_else(|_| host.device(port));
    let tty = real
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let abs = format!("/sys/bus/usb-serial/devices/{tty}/latency_timer");
    match host.read(&abs).and_then(|v| v.parse::<u32>().ok()) {
        None => Check::pass(
            name,
            format!(
                "{}: accessible ({tty} has no USB latency timer)",
                port.display()
            ),
        ),
        Some(ms) if ms <= want_ms => Check::pass(
            name,
            format!("{}: accessible, latency timer {ms} ms", port.display()),
        ),
        Some(ms) => Check::warn(
            name,
            format!(
                "{}: accessible, latency timer {ms} ms (each reply waits up to that long)",
                port.display()
            ),
            format!("install {RULES} (sets it to {want_ms} ms), or echo {want_ms} > {abs}"),
        ),
    }
}

/// cyclictest, the baseline of `hvs bench latency`.
pub fn cyclictest(host: &Host) -> Check {
    let name = "cyclictest";
    let found = ["/usr/bin", "/usr/sbin", "/usr/local/bin", "/bin", "/sbin"]
        .iter()
        .map(|d| format!("{d}/cyclictest"))
        .find(|p| host.path(p).is_file());
    match found {
        Some(p) => Check::pass(name, p),
        None => Check::warn(
            name,
            "not installed (hvs bench latency compares the loop with it)",
            "apt install rt-tests",
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shm_needs_room_for_one_instance() {
        let mib = 1u64 << 20;
        let ok = shm_verdict(Some(100 * mib), 64 * mib, 64.0).unwrap();
        assert_eq!(ok.verdict, super::super::Verdict::Pass);
        let full = shm_verdict(Some(10 * mib), 64 * mib, 64.0).unwrap();
        assert_eq!(full.verdict, super::super::Verdict::Fail);
        assert!(full.found.contains("10 MiB free"), "{}", full.found);
        assert!(shm_verdict(None, 64 * mib, 64.0).is_none());
    }
}
