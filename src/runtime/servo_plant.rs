//! `hvs plant --serial [PATH]`: the simulated world behind a serial line. The configured XL430
//! servos are emulated ([`ServoBus`]) on a pseudo-terminal it creates (it prints `serial bus:
//! /dev/pts/N` on stdout) or on a given device; their positions drive the simulated TDCR, whose
//! pose it publishes for the capture renderer as `hvs plant` does. Replies are paced as on a
//! real bus: the request's wire time at the configured baud rate (10 bits per byte), then per
//! reply the servo's Return Delay Time and the reply's own wire time.

use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;
use std::time::Duration;

use super::fault_log::FaultLog;
use super::plant::PlantReport;
use super::ports::{self, PlantStateMsg};
use super::rt::{self, Periodic};
use super::{Runtime, RuntimeError};
use crate::config::period_ns;
use crate::core::dynamixel::emulator::{Servo, ServoBus};
use crate::core::dynamixel::faults::{Fault, FaultKind, FaultPlan};
use crate::core::dynamixel::protocol::HardwareError;
use crate::core::dynamixel::protocol::{find_header, HEADER};
use crate::core::kinematics::{ServoMap, Tdcr, TendonMm};
use crate::core::plant::LockstepPlant;
use crate::io::serial_line::SerialLine;

/// Largest packet the emulator takes (longer lengths are garbage; it resynchronises).
const MAX_PACKET: usize = 1024;
/// Longest wait for bytes when nothing else is due.
const IDLE_WAIT: Duration = Duration::from_millis(5);
/// How late a `delay` fault sends its reply: past any reply timeout of the bridge.
const FAULT_DELAY_NS: u64 = 50_000_000;

/// Wire time of `bytes` at `baud` (start, 8 data and stop bit per byte).
pub fn wire_ns(bytes: usize, baud: u32) -> u64 {
    bytes as u64 * 10 * 1_000_000_000 / u64::from(baud.max(1))
}

/// Splits a byte stream into packets: whatever precedes a header is dropped.
#[derive(Debug, Default)]
pub struct Framer {
    buf: Vec<u8>,
}

impl Framer {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next complete packet (header to CRC), if one is there.
    pub fn next_packet(&mut self) -> Option<Vec<u8>> {
        loop {
            let Some(start) = find_header(&self.buf) else {
                // Keep a partial header at the end.
                let keep = self.buf.len().min(HEADER.len() - 1);
                self.buf.drain(..self.buf.len() - keep);
                return None;
            };
            self.buf.drain(..start);
            if self.buf.len() < 7 {
                return None;
            }
            let len = 7 + usize::from(u16::from_le_bytes([self.buf[5], self.buf[6]]));
            if !(10..=MAX_PACKET).contains(&len) {
                self.buf.drain(..1); // not a packet: look for the next header
                continue;
            }
            if self.buf.len() < len {
                return None;
            }
            return Some(self.buf.drain(..len).collect());
        }
    }
}

/// The servos at the start pose (ticks through the spool mapping).
fn start_bus(rt_cfg: &Runtime, map: &ServoMap) -> Result<ServoBus, RuntimeError> {
    let start = TendonMm::from(rt_cfg.rt.plant.start_q_mm);
    let ticks = map
        .to_ticks(&start)
        .map_err(|source| RuntimeError::ServoMap {
            file: rt_cfg.file.clone(),
            source,
        })?;
    let ids = rt_cfg.rt.dynamixel.ids;
    Ok(ServoBus::new(
        ids.iter()
            .zip(ticks)
            .map(|(&id, t)| Servo::new(id, t))
            .collect(),
    ))
}

/// The tendon displacements the servos' Present Positions give.
fn tendons_of(bus: &ServoBus, ids: &[u8; 4], map: &ServoMap) -> TendonMm {
    let ticks = ids.map(|id| {
        bus.servo(id)
            .map_or(map.zero_tick, |s| s.position_ticks().max(0) as u32)
    });
    map.from_ticks(&ticks)
}

/// Runs the emulated bus and the plant for `max_cycles` plant cycles (or until SIGINT/SIGTERM);
/// returns the cycles run.
pub fn plant_serial(
    rt_cfg: &Runtime,
    device: Option<&Path>,
    faults: Vec<Fault>,
    max_cycles: Option<u64>,
) -> Result<PlantReport, RuntimeError> {
    let mut plan = FaultPlan::new(
        rt_cfg
            .rt
            .dynamixel
            .faults()
            .into_iter()
            .chain(faults)
            .collect(),
    );
    let cfg = &rt_cfg.config;
    let robot = Tdcr::from(&cfg.robot);
    let map = ServoMap::from(&cfg.robot);
    let d = &rt_cfg.rt.dynamixel;
    let line = match device {
        None => SerialLine::pty()?,
        Some(path) => SerialLine::device(path, d.baud)?,
    };
    let mut bus = start_bus(rt_cfg, &map)?;
    let (node, _) = ports::node()?;
    let state_name = rt_cfg.service("plant");
    let publ = ports::publisher(
        &ports::latest_only::<PlantStateMsg>(&node, &state_name)?,
        &state_name,
    )?;
    // Announced once the servos answer: the servo bridge is started on this line and pings
    // them at once.
    println!("serial bus: {}", line.path().display());
    let _ = std::io::stdout().flush();
    let pc = &rt_cfg.rt.plant;
    let mut disturbances = LockstepPlant::new(
        pc.actuator_noise_sigma_mm,
        &pc.impacts_by_cycle(),
        robot.tendon_limit_mm,
        pc.noise_seed,
    );
    let t0 = rt::monotonic_ns();
    let mut clock = Periodic::new(t0, period_ns(pc.rate_hz));
    let mut framer = Framer::default();
    let mut due: VecDeque<(u64, Vec<u8>)> = VecDeque::new();
    let mut last_fault_ns = None;
    let mut wire_free_ns = 0u64;
    let mut chunk = [0u8; 512];
    let mut out = [0u8; 2048];
    let mut cycles = 0u64;
    while ports::keep_running(&node) && max_cycles.is_none_or(|n| cycles < n) {
        let now = rt::monotonic_ns();
        while due.front().is_some_and(|(t, _)| *t <= now) {
            let (_, bytes) = due.pop_front().expect("checked");
            line.write_all(&bytes)?;
        }
        if now >= clock.next_ns() {
            bus.advance(now - t0);
            let cycle = u32::try_from(cycles + 1).unwrap_or(u32::MAX);
            let pose = disturbances.pose(&tendons_of(&bus, &d.ids, &map), cycle);
            let state = PlantStateMsg {
                t_ns: now,
                q_mm: pose.q_mm.into(),
                q_rest_mm: pose.q_rest_mm.into(),
                ..PlantStateMsg::default()
            };
            ports::send(&publ, state, &state_name)?;
            cycles += 1;
            clock.advance(now);
        }
        let next = due
            .front()
            .map_or(clock.next_ns(), |(t, _)| (*t).min(clock.next_ns()));
        let wait = Duration::from_nanos(next.saturating_sub(now)).min(IDLE_WAIT);
        let n = line.read(&mut chunk, wait)?;
        framer.push(&chunk[..n]);
        let received = rt::monotonic_ns();
        while let Some(packet) = framer.next_packet() {
            if plan.on_packet() {
                last_fault_ns = Some(received);
                continue; // disconnected: no servo hears it
            }
            let replies = bus.handle(&packet, received - t0, &mut out);
            // The wire is one half-duplex line: the request's own wire time once it is free
            // (after earlier requests and replies), then each reply after its servo's delay.
            let mut t = wire_free_ns.max(received) + wire_ns(packet.len(), d.baud);
            for r in &replies {
                t += u64::from(r.delay_us) * 1_000 + wire_ns(r.len, d.baud);
                let mut bytes = out[r.start..r.start + r.len].to_vec();
                let fault = plan.on_reply(r.id);
                if fault.is_some() {
                    last_fault_ns = Some(received);
                }
                match fault {
                    None => {}
                    // (on_reply never answers Disconnect: a cut bus was handled above)
                    Some(FaultKind::Drop | FaultKind::Disconnect) => continue,
                    Some(FaultKind::Crc) => *bytes.last_mut().expect("a packet") ^= 0xA5,
                    Some(FaultKind::Delay) => {
                        due.push_back((t + FAULT_DELAY_NS, bytes));
                        continue;
                    }
                    Some(FaultKind::HardwareError) => {
                        if let Some(s) = bus.servo_mut(r.id) {
                            s.raise_hardware_error(HardwareError::OVERLOAD);
                        }
                    }
                }
                due.push_back((t, bytes));
            }
            wire_free_ns = t;
            // A delayed reply may now be due after later ones: keep the queue in time order.
            due.make_contiguous().sort_by_key(|(t, _)| *t);
        }
    }
    if !plan.injected.is_empty() {
        tracing::info!("plant --serial: faults injected {:?}", plan.injected);
    }
    let mut log = FaultLog::new("plant");
    log.last_hit_ns = last_fault_ns;
    for (kind, n) in &plan.injected {
        log.injected.insert(format!("serial {kind}"), u64::from(*n));
    }
    Ok(PlantReport { cycles, log })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_framer_finds_packets_in_a_noisy_stream() {
        let mut f = Framer::default();
        let mut ping = [0u8; 10];
        crate::core::dynamixel::protocol::ping(&mut ping, 1).unwrap();
        f.push(&[0x00, 0xFF, 0x13]);
        f.push(&ping[..6]);
        assert_eq!(f.next_packet(), None, "incomplete");
        f.push(&ping[6..]);
        f.push(&ping[..2]);
        assert_eq!(f.next_packet().as_deref(), Some(&ping[..]));
        assert_eq!(f.next_packet(), None);
        f.push(&ping[2..]);
        assert_eq!(f.next_packet().as_deref(), Some(&ping[..]));
        // A header with an absurd length is skipped, the packet after it found.
        f.push(&[0xFF, 0xFF, 0xFD, 0x00, 0x01, 0xFF, 0xFF]);
        f.push(&ping);
        assert_eq!(f.next_packet().as_deref(), Some(&ping[..]));
    }

    #[test]
    fn wire_time_is_ten_bits_a_byte() {
        assert_eq!(wire_ns(10, 1_000_000), 100_000);
        assert_eq!(wire_ns(576, 57_600), 100_000_000);
    }
}
