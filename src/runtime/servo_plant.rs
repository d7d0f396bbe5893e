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

use super::fault_log::{write_through, FaultLog, FaultLogFile};
use super::plant::PlantReport;
use super::ports::{topic, PlantStateMsg};
use super::rt::{self, Periodic};
use super::runner::{self, LineWait};
use super::task::{Clock, Monotonic, Task};
use super::{RuntimeError, RuntimeSetup};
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
fn start_bus(rt_cfg: &RuntimeSetup, map: &ServoMap) -> Result<ServoBus, RuntimeError> {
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

/// The emulated servos and the simulated TDCR behind them as a task: each activation takes the
/// bytes that came on the line, answers the packets among them as the servos would (each reply
/// due after the request's and its own wire time and the servo's Return Delay Time), and every
/// plant period moves the servos and gives the pose to publish.
pub struct ServoPlantTask {
    bus: ServoBus,
    map: ServoMap,
    ids: [u8; 4],
    baud: u32,
    plan: FaultPlan,
    disturbances: LockstepPlant,
    /// The emulator's time origin (its servos' clock) and the plant's schedule.
    t0_ns: u64,
    schedule: Periodic,
    framer: Framer,
    /// Replies waiting for their time on the wire, in time order.
    due: VecDeque<(u64, Vec<u8>)>,
    /// When the half-duplex wire is free again.
    wire_free_ns: u64,
    last_fault_ns: Option<u64>,
    cycles: u64,
    out: [u8; 2048],
}

/// What one activation gives: bytes due on the line now, the pose to publish if a plant period
/// passed, and when the next work is due if no byte comes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LineStep {
    pub write: Vec<Vec<u8>>,
    pub state: Option<PlantStateMsg>,
    pub next_due_ns: u64,
}

impl ServoPlantTask {
    /// The servos at the start pose, rt.toml's emulator faults and `faults` planned; the plant's
    /// first period ends one period after `t0_ns`.
    pub fn new(
        rt_cfg: &RuntimeSetup,
        faults: Vec<Fault>,
        t0_ns: u64,
    ) -> Result<Self, RuntimeError> {
        let d = &rt_cfg.rt.dynamixel;
        let plan = FaultPlan::new(d.faults().into_iter().chain(faults).collect());
        let robot = Tdcr::from(&rt_cfg.config.robot);
        let map = ServoMap::from(&rt_cfg.config.robot);
        let pc = &rt_cfg.rt.plant;
        Ok(Self {
            bus: start_bus(rt_cfg, &map)?,
            map,
            ids: d.ids,
            baud: d.baud,
            plan,
            disturbances: LockstepPlant::new(
                pc.actuator_noise_sigma_mm,
                &pc.impacts_by_cycle(),
                robot.tendon_limit_mm,
                pc.noise_seed,
            ),
            t0_ns,
            schedule: Periodic::new(t0_ns, period_ns(pc.rate_hz)),
            framer: Framer::default(),
            due: VecDeque::new(),
            wire_free_ns: 0,
            last_fault_ns: None,
            cycles: 0,
            out: [0; 2048],
        })
    }

    /// Answers one packet received at `received_ns`: the replies go into the queue at their
    /// times on the wire, with the plan's faults applied.
    fn answer(&mut self, packet: &[u8], received_ns: u64) {
        if self.plan.on_packet() {
            self.last_fault_ns = Some(received_ns);
            return; // disconnected: no servo hears it
        }
        let replies = self
            .bus
            .handle(packet, received_ns - self.t0_ns, &mut self.out);
        // The wire is one half-duplex line: the request's own wire time once it is free (after
        // earlier requests and replies), then each reply after its servo's delay.
        let mut t = self.wire_free_ns.max(received_ns) + wire_ns(packet.len(), self.baud);
        for r in &replies {
            t += u64::from(r.delay_us) * 1_000 + wire_ns(r.len, self.baud);
            let mut bytes = self.out[r.start..r.start + r.len].to_vec();
            let fault = self.plan.on_reply(r.id);
            if fault.is_some() {
                self.last_fault_ns = Some(received_ns);
            }
            match fault {
                None => {}
                // (on_reply never answers Disconnect: a cut bus was handled above)
                Some(FaultKind::Drop | FaultKind::Disconnect) => continue,
                Some(FaultKind::Crc) => *bytes.last_mut().expect("a packet") ^= 0xA5,
                Some(FaultKind::Delay) => {
                    self.due.push_back((t + FAULT_DELAY_NS, bytes));
                    continue;
                }
                Some(FaultKind::HardwareError) => {
                    if let Some(s) = self.bus.servo_mut(r.id) {
                        s.raise_hardware_error(HardwareError::OVERLOAD);
                    }
                }
            }
            self.due.push_back((t, bytes));
        }
        self.wire_free_ns = t;
        // A delayed reply may now be due after later ones: keep the queue in time order.
        self.due.make_contiguous().sort_by_key(|(t, _)| *t);
    }

    /// What the emulated line and servos did.
    pub fn report(&self) -> PlantReport {
        if !self.plan.injected.is_empty() {
            tracing::info!("plant --serial: faults injected {:?}", self.plan.injected);
        }
        PlantReport {
            cycles: self.cycles,
            log: self.fault_log(),
        }
    }

    /// The serial faults injected so far (what the fault log's file is rewritten on).
    pub fn fault_count(&self) -> u64 {
        self.plan.injected.values().map(|n| u64::from(*n)).sum()
    }

    /// The log so far.
    pub fn fault_log(&self) -> FaultLog {
        let mut log = FaultLog::new("plant");
        log.last_hit_ns = self.last_fault_ns;
        for (kind, n) in &self.plan.injected {
            log.injected.insert(format!("serial {kind}"), u64::from(*n));
        }
        log
    }
}

impl Task for ServoPlantTask {
    /// The bytes that came on the line since the last activation (maybe none).
    type Input<'i> = &'i [u8];
    type Output = LineStep;

    fn process(&mut self, clock: &impl Clock, bytes: &[u8]) -> LineStep {
        let now = clock.now_ns();
        self.framer.push(bytes);
        while let Some(packet) = self.framer.next_packet() {
            self.answer(&packet, now);
        }
        let mut step = LineStep::default();
        while self.due.front().is_some_and(|(t, _)| *t <= now) {
            let (_, reply) = self.due.pop_front().expect("checked");
            step.write.push(reply);
        }
        if now >= self.schedule.next_ns() {
            self.bus.advance(now - self.t0_ns);
            self.cycles += 1;
            let cycle = u32::try_from(self.cycles).unwrap_or(u32::MAX);
            let pose = self
                .disturbances
                .pose(&tendons_of(&self.bus, &self.ids, &self.map), cycle);
            step.state = Some(PlantStateMsg {
                t_ns: now,
                q_mm: pose.q_mm.into(),
                q_rest_mm: pose.q_rest_mm.into(),
                ..PlantStateMsg::default()
            });
            self.schedule.advance(now);
        }
        step.next_due_ns = self.due.front().map_or(self.schedule.next_ns(), |(t, _)| {
            (*t).min(self.schedule.next_ns())
        });
        step
    }
}

/// Runs the emulated bus and the plant for `max_cycles` plant cycles (or until SIGINT/SIGTERM);
/// returns the cycles run.
pub fn plant_serial(
    rt_cfg: &RuntimeSetup,
    device: Option<&Path>,
    faults: Vec<Fault>,
    max_cycles: Option<u64>,
    fault_log: Option<&Path>,
) -> Result<PlantReport, RuntimeError> {
    let mut log_file = FaultLogFile::at(fault_log);
    let line = match device {
        None => SerialLine::pty()?,
        Some(path) => SerialLine::device(path, rt_cfg.rt.dynamixel.baud)?,
    };
    let mut task = ServoPlantTask::new(rt_cfg, faults, rt::monotonic_ns())?;
    let (ports, _) = rt_cfg.join()?;
    let publ = ports.publisher(topic::PLANT)?;
    // Announced once the servos answer: the servo bridge is started on this line and pings
    // them at once.
    println!("serial bus: {}", line.path().display());
    let _ = std::io::stdout().flush();
    runner::on_line(
        IDLE_WAIT,
        max_cycles,
        |buf, wait| Ok::<_, RuntimeError>(line.read(buf, wait)?),
        |bytes| {
            let step = task.process(&Monotonic, bytes);
            for reply in &step.write {
                line.write_all(reply)?;
            }
            let counted = u64::from(step.state.is_some());
            if let Some(state) = step.state {
                publ.send(state)?;
            }
            write_through(&mut log_file, task.fault_count(), || task.fault_log());
            Ok(LineWait {
                counted,
                next_due_ns: step.next_due_ns,
            })
        },
    )?;
    let report = task.report();
    if let Some(f) = log_file.as_mut() {
        f.write(&report.log)?;
    }
    Ok(report)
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

    fn rt_cfg() -> RuntimeSetup {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-config");
        RuntimeSetup::load(&dir.join("rt-dynamixel.toml")).expect("rt-dynamixel.toml loads")
    }

    fn ping(id: u8) -> Vec<u8> {
        let mut p = [0u8; 10];
        let n = crate::core::dynamixel::protocol::ping(&mut p, id).unwrap();
        p[..n].to_vec()
    }

    #[test]
    fn a_reply_is_due_after_the_wire_times_and_the_servos_delay_and_a_fault_drops_it() {
        use crate::core::dynamixel::protocol::decode;
        use crate::runtime::task::SimClock;
        let cfg = rt_cfg();
        let baud = cfg.rt.dynamixel.baud;
        let drop_second: Fault = "drop@2:0+1".parse().unwrap();
        let mut task = ServoPlantTask::new(&cfg, vec![drop_second], 0).unwrap();
        let clock = SimClock::at(100_000);
        let step = task.process(&clock, &ping(1));
        assert!(
            step.write.is_empty(),
            "nothing is due the moment the ping arrives"
        );
        // The ping's wire time, the servo's Return Delay Time (factory 500 us), the reply's.
        let reply_len = 14;
        let due = 100_000 + wire_ns(10, baud) + 500_000 + wire_ns(reply_len, baud);
        assert_eq!(step.next_due_ns, due);
        clock.set(due - 1);
        assert!(task.process(&clock, &[]).write.is_empty());
        clock.set(due);
        let step = task.process(&clock, &[]);
        assert_eq!(step.write.len(), 1);
        let mut params = [0u8; 8];
        let status = decode(&step.write[0], &mut params).expect("a status packet");
        assert_eq!((status.id, status.instruction), (1, 0x55));
        // The error byte (none), then the model number: an XL430-W250.
        assert_eq!(params[0], 0);
        assert_eq!(u16::from_le_bytes([params[1], params[2]]), 1060);
        // Servo 2's first reply is dropped by the plan: nothing ever comes.
        let asked = clock.peek();
        task.process(&clock, &ping(2));
        clock.set(asked + 10_000_000);
        assert!(task.process(&clock, &[]).write.is_empty());
        assert_eq!(task.report().log.injected["serial drop"], 1);
    }

    #[test]
    fn each_plant_period_publishes_the_pose_the_servos_give() {
        use crate::runtime::task::SimClock;
        let cfg = rt_cfg();
        let period = period_ns(cfg.rt.plant.rate_hz);
        let mut task = ServoPlantTask::new(&cfg, Vec::new(), 0).unwrap();
        let clock = SimClock::at(period / 2);
        let early = task.process(&clock, &[]);
        assert_eq!((early.state, early.next_due_ns), (None, period));
        clock.set(period);
        let state = task
            .process(&clock, &[])
            .state
            .expect("a plant period passed");
        assert_eq!(state.t_ns, period);
        let start = cfg.rt.plant.start_q_mm;
        // Within a tick of the start pose (the servos start there; 4096 ticks a turn).
        for (q, s) in state.q_rest_mm.iter().zip(start) {
            assert!((q - s).abs() < 0.02, "{state:?}");
        }
        assert_eq!(task.report().cycles, 1);
    }

    #[test]
    fn wire_time_is_ten_bits_a_byte() {
        assert_eq!(wire_ns(10, 1_000_000), 100_000);
        assert_eq!(wire_ns(576, 57_600), 100_000_000);
    }
}
