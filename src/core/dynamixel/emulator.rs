//! Emulated XL430 servos on one bus (pure: time is passed in): what `hvs plant --serial` answers
//! behind its serial line. Each servo has a control table (EEPROM write-locked while torque is
//! on), moves towards its Goal Position at its profile velocity, reports Present
//! Position/Velocity/Load/Temperature and its Hardware Error Status, honours Status Return Level,
//! Return Delay Time and its Bus Watchdog, and stays silent when it is not addressed. A packet
//! with a bad CRC is not executed; a servo it names answers with the CRC error (0x03).

use super::protocol::{self, Instruction, BROADCAST_ID, STATUS_OVERHEAD};
use super::xl430::{self as x, Register};

/// Status error numbers (the low 7 bits of a status packet's error byte).
pub const ERR_INSTRUCTION: u8 = 0x02;
pub const ERR_CRC: u8 = 0x03;
pub const ERR_DATA_RANGE: u8 = 0x04;
pub const ERR_DATA_LENGTH: u8 = 0x05;
pub const ERR_DATA_LIMIT: u8 = 0x06;
pub const ERR_ACCESS: u8 = 0x07;
/// The alert bit: the servo has a hardware error.
pub const ALERT: u8 = 0x80;

/// Factory settings that matter here (e-Manual, XL430-W250 control table).
const FACTORY_RETURN_DELAY: u8 = 250;
const FACTORY_STATUS_RETURN_LEVEL: u8 = 2;
const FACTORY_FIRMWARE: u8 = 46;
const FACTORY_MAX_POSITION: u32 = 4095;
/// No-load speed at 12 V: 57 rev/min, in ticks per second.
const MAX_VELOCITY_TICKS_PER_S: f64 = 57.0 / 60.0 * 4096.0;
/// Present Load (0.1 % of the stall torque) of a moving horn: friction plus a viscous part
/// that reaches `LOAD_VISCOUS_PERMILLE` at the no-load speed (an unloaded horn; the tendons'
/// tension is not modelled).
const LOAD_FRICTION_PERMILLE: f64 = 30.0;
const LOAD_VISCOUS_PERMILLE: f64 = 120.0;
/// Profile Velocity unit: 0.229 rev/min, in ticks per second.
const PROFILE_VELOCITY_UNIT: f64 = 0.229 / 60.0 * 4096.0;
/// Present Velocity unit (0.229 rev/min) in ticks per second, as for the profile.
const PRESENT_VELOCITY_UNIT: f64 = PROFILE_VELOCITY_UNIT;
/// Bus Watchdog unit (20 ms) and the value it takes when it fires.
const WATCHDOG_UNIT_NS: u64 = x::BUS_WATCHDOG_UNIT_MS as u64 * 1_000_000;
const WATCHDOG_FIRED: u8 = x::BUS_WATCHDOG_FIRED;
/// Present Input Voltage (0.1 V) and Present Temperature (degrees C) reported.
const INPUT_VOLTAGE_DV: u16 = 120;
const TEMPERATURE_C: u8 = 32;
/// The control-table bytes a WRITE may not change: model number, model information and
/// firmware (0..7), Registered Instruction and Hardware Error Status (69, 70), and everything
/// from Realtime Tick (120) on (the present values).
fn read_only(address: usize) -> bool {
    address < 7 || address == 69 || address == 70 || address >= 120
}

/// One emulated servo.
#[derive(Debug, Clone)]
pub struct Servo {
    pub id: u8,
    table: [u8; x::TABLE_LEN],
    /// Where the horn is (ticks, continuous) and how fast it moves (ticks/s).
    position: f64,
    velocity: f64,
}

impl Servo {
    /// A servo with factory settings at `position_ticks`, torque off.
    pub fn new(id: u8, position_ticks: u32) -> Self {
        let mut s = Self {
            id,
            table: [0; x::TABLE_LEN],
            position: f64::from(position_ticks),
            velocity: 0.0,
        };
        s.set(x::MODEL_NUMBER, u32::from(x::MODEL_XL430_W250));
        s.set(x::FIRMWARE_VERSION, u32::from(FACTORY_FIRMWARE));
        s.set(x::ID, u32::from(id));
        s.set(x::BAUD_RATE, 1);
        s.set(x::RETURN_DELAY_TIME, u32::from(FACTORY_RETURN_DELAY));
        s.set(x::OPERATING_MODE, u32::from(x::MODE_POSITION));
        s.set(x::MAX_POSITION_LIMIT, FACTORY_MAX_POSITION);
        s.set(x::MIN_POSITION_LIMIT, 0);
        s.set(
            x::STATUS_RETURN_LEVEL,
            u32::from(FACTORY_STATUS_RETURN_LEVEL),
        );
        s.set(x::GOAL_POSITION, position_ticks);
        s.set(x::PRESENT_INPUT_VOLTAGE, u32::from(INPUT_VOLTAGE_DV));
        s.set(x::PRESENT_TEMPERATURE, u32::from(TEMPERATURE_C));
        s.refresh_present();
        s
    }

    /// A register's value (little-endian, unsigned).
    pub fn get(&self, r: Register) -> u32 {
        let a = usize::from(r.address);
        let mut v = [0u8; 4];
        v[..usize::from(r.size)].copy_from_slice(&self.table[a..a + usize::from(r.size)]);
        u32::from_le_bytes(v)
    }

    fn set(&mut self, r: Register, value: u32) {
        let a = usize::from(r.address);
        let n = usize::from(r.size);
        self.table[a..a + n].copy_from_slice(&value.to_le_bytes()[..n]);
    }

    pub fn torque_on(&self) -> bool {
        self.get(x::TORQUE_ENABLE) == 1
    }

    /// Present Position (signed ticks).
    pub fn position_ticks(&self) -> i32 {
        self.get(x::PRESENT_POSITION) as i32
    }

    /// Raises hardware-error bits (e.g. overload): the servo turns its torque off, as the
    /// XL430 does, and every status packet carries the alert bit until a reboot.
    pub fn raise_hardware_error(&mut self, bits: u8) {
        let now = self.get(x::HARDWARE_ERROR_STATUS) as u8;
        self.set(x::HARDWARE_ERROR_STATUS, u32::from(now | bits));
        self.set(x::TORQUE_ENABLE, 0);
    }

    fn error_byte(&self, error: u8) -> u8 {
        if self.get(x::HARDWARE_ERROR_STATUS) != 0 {
            error | ALERT
        } else {
            error
        }
    }

    fn refresh_present(&mut self) {
        self.set(x::PRESENT_POSITION, self.position.round() as i32 as u32);
        let v = (self.velocity / PRESENT_VELOCITY_UNIT).round() as i32;
        self.set(x::PRESENT_VELOCITY, v as u32);
        let moving = u32::from(self.velocity != 0.0);
        self.set(x::MOVING, moving);
        let load = if self.velocity == 0.0 {
            0.0
        } else {
            self.velocity.signum() * LOAD_FRICTION_PERMILLE
                + LOAD_VISCOUS_PERMILLE * self.velocity / MAX_VELOCITY_TICKS_PER_S
        };
        self.set(x::PRESENT_LOAD, u32::from(load.round() as i16 as u16));
    }

    /// Moves towards Goal Position for `dt_s` at the profile velocity (torque on, no fault).
    fn advance(&mut self, dt_s: f64) {
        let goal = f64::from(self.get(x::GOAL_POSITION) as i32);
        let profile = self.get(x::PROFILE_VELOCITY);
        let v_max = if profile == 0 {
            MAX_VELOCITY_TICKS_PER_S
        } else {
            (f64::from(profile) * PROFILE_VELOCITY_UNIT).min(MAX_VELOCITY_TICKS_PER_S)
        };
        let gap = goal - self.position;
        if !self.torque_on() || gap == 0.0 || dt_s <= 0.0 {
            self.velocity = 0.0;
        } else {
            let step = gap.clamp(-v_max * dt_s, v_max * dt_s);
            self.position += step;
            self.velocity = step / dt_s;
        }
        self.refresh_present();
    }

    /// Checks and applies a WRITE of `data` at `address`; the status error number.
    fn write(&mut self, address: u16, data: &[u8]) -> u8 {
        let end = usize::from(address) + data.len();
        if data.is_empty() || end > x::TABLE_LEN {
            return ERR_DATA_RANGE;
        }
        if address < x::TORQUE_ENABLE.address && self.torque_on() {
            return ERR_ACCESS; // EEPROM is write-locked while torque is on
        }
        if (usize::from(address)..end).any(read_only) {
            return ERR_ACCESS;
        }
        if covers(address, data.len(), x::GOAL_POSITION) {
            let goal = field(address, data, x::GOAL_POSITION);
            let (min, max) = (
                self.get(x::MIN_POSITION_LIMIT),
                self.get(x::MAX_POSITION_LIMIT),
            );
            if !(min..=max).contains(&goal) {
                return ERR_DATA_LIMIT;
            }
            if self.get(x::BUS_WATCHDOG) == u32::from(WATCHDOG_FIRED) {
                return ERR_DATA_LIMIT; // goals are refused until the watchdog is cleared
            }
        }
        if covers(address, data.len(), x::TORQUE_ENABLE)
            && field(address, data, x::TORQUE_ENABLE) == 1
            && self.get(x::HARDWARE_ERROR_STATUS) != 0
        {
            return ERR_ACCESS; // a servo in hardware error stays off until rebooted
        }
        let a = usize::from(address);
        self.table[a..end].copy_from_slice(data);
        0
    }

    /// REBOOT: RAM back to its power-on values (torque off, errors cleared, goal at present).
    fn reboot(&mut self) {
        self.set(x::TORQUE_ENABLE, 0);
        self.set(x::HARDWARE_ERROR_STATUS, 0);
        self.set(x::BUS_WATCHDOG, 0);
        self.set(x::GOAL_POSITION, self.position.round() as u32);
        self.velocity = 0.0;
        self.refresh_present();
    }
}

/// Whether a write of `len` bytes at `address` covers all of register `r`.
fn covers(address: u16, len: usize, r: Register) -> bool {
    address <= r.address && usize::from(r.address + r.size) <= usize::from(address) + len
}

/// The value of register `r` inside a write of `data` at `address` (which covers it).
fn field(address: u16, data: &[u8], r: Register) -> u32 {
    let off = usize::from(r.address - address);
    let mut v = [0u8; 4];
    v[..usize::from(r.size)].copy_from_slice(&data[off..off + usize::from(r.size)]);
    u32::from_le_bytes(v)
}

/// One reply on the bus: which servo sends it (its Return Delay Time applies) and how long it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reply {
    pub id: u8,
    /// Return Delay Time of the replying servo (us).
    pub delay_us: u32,
    /// Where the reply's bytes are in the output buffer.
    pub start: usize,
    pub len: usize,
}

/// Replies to one packet (at most one per servo on the bus).
pub type Replies = heapless::Vec<Reply, 16>;

/// The servos of one bus.
#[derive(Debug, Clone)]
pub struct ServoBus {
    pub servos: Vec<Servo>,
    last_packet_ns: u64,
    last_advance_ns: Option<u64>,
}

impl ServoBus {
    pub fn new(servos: Vec<Servo>) -> Self {
        Self {
            servos,
            last_packet_ns: 0,
            last_advance_ns: None,
        }
    }

    pub fn servo(&self, id: u8) -> Option<&Servo> {
        self.servos.iter().find(|s| s.id == id)
    }

    pub fn servo_mut(&mut self, id: u8) -> Option<&mut Servo> {
        self.servos.iter_mut().find(|s| s.id == id)
    }

    /// Moves every servo to time `now_ns`, and fires the Bus Watchdog of each whose bus has been
    /// silent longer than its setting (torque stays on, the servo holds where it is).
    pub fn advance(&mut self, now_ns: u64) {
        let dt_s = self
            .last_advance_ns
            .map_or(0.0, |t| now_ns.saturating_sub(t) as f64 * 1e-9);
        self.last_advance_ns = Some(now_ns);
        let silent_ns = now_ns.saturating_sub(self.last_packet_ns);
        for s in &mut self.servos {
            let wd = s.get(x::BUS_WATCHDOG);
            let armed = wd != 0 && wd != u32::from(WATCHDOG_FIRED) && s.torque_on();
            if armed && silent_ns > u64::from(wd) * WATCHDOG_UNIT_NS {
                s.set(x::BUS_WATCHDOG, u32::from(WATCHDOG_FIRED));
                s.set(x::GOAL_POSITION, s.position.round() as u32);
            }
            s.advance(dt_s);
        }
    }

    /// Handles one packet received at `now_ns` (the bytes of exactly one packet, or garbage);
    /// the replies are written one after another into `out`.
    pub fn handle(&mut self, bytes: &[u8], now_ns: u64, out: &mut [u8]) -> Replies {
        let mut replies = Replies::new();
        let mut params = [0u8; 256];
        let packet = match protocol::decode(bytes, &mut params) {
            Ok(p) => p,
            Err(protocol::DecodeError::BadCrc { .. }) => {
                // Not executed; the servo it names (if any) reports the CRC error.
                if let Some(&id) = bytes.get(protocol::find_header(bytes).unwrap_or(0) + 4) {
                    if let Some(s) = self.servo(id) {
                        let error = s.error_byte(ERR_CRC);
                        push_reply(&mut replies, out, s, error, &[]);
                    }
                }
                return replies;
            }
            Err(_) => return replies,
        };
        self.last_packet_ns = now_ns;
        let params = &params[..packet.params_len];
        match Instruction::from_byte(packet.instruction) {
            Some(Instruction::Ping) => self.ping(packet.id, out, &mut replies),
            Some(Instruction::Read) => self.read(packet.id, params, out, &mut replies),
            Some(Instruction::Write) => self.write(packet.id, params, out, &mut replies),
            Some(Instruction::Reboot) => self.reboot(packet.id, out, &mut replies),
            Some(Instruction::SyncRead) => self.sync_read(params, out, &mut replies),
            Some(Instruction::SyncWrite) => self.sync_write(params),
            Some(Instruction::Status) => {}
            None => {
                if let Some(s) = self.servo(packet.id) {
                    let error = s.error_byte(ERR_INSTRUCTION);
                    push_reply(&mut replies, out, s, error, &[]);
                }
            }
        }
        replies
    }

    fn ping(&mut self, id: u8, out: &mut [u8], replies: &mut Replies) {
        for s in self
            .servos
            .iter()
            .filter(|s| s.id == id || id == BROADCAST_ID)
        {
            let model = s.get(x::MODEL_NUMBER) as u16;
            let p = [
                model as u8,
                (model >> 8) as u8,
                s.get(x::FIRMWARE_VERSION) as u8,
            ];
            push_reply(replies, out, s, s.error_byte(0), &p);
        }
    }

    fn read(&mut self, id: u8, params: &[u8], out: &mut [u8], replies: &mut Replies) {
        let Some(s) = self.servo(id) else { return };
        if s.get(x::STATUS_RETURN_LEVEL) < 1 {
            return;
        }
        match read_range(params) {
            Some((a, n)) if a + n <= x::TABLE_LEN => {
                let data = &s.table[a..a + n];
                push_reply(replies, out, s, s.error_byte(0), data);
            }
            Some(_) => push_reply(replies, out, s, s.error_byte(ERR_DATA_RANGE), &[]),
            None => push_reply(replies, out, s, s.error_byte(ERR_DATA_LENGTH), &[]),
        }
    }

    fn write(&mut self, id: u8, params: &[u8], out: &mut [u8], replies: &mut Replies) {
        let Some(s) = self.servo_mut(id) else { return };
        let error = match params {
            [lo, hi, data @ ..] => s.write(u16::from_le_bytes([*lo, *hi]), data),
            _ => ERR_DATA_LENGTH,
        };
        if s.get(x::STATUS_RETURN_LEVEL) >= 2 {
            let s = &*s;
            push_reply(replies, out, s, s.error_byte(error), &[]);
        }
    }

    fn reboot(&mut self, id: u8, out: &mut [u8], replies: &mut Replies) {
        let Some(s) = self.servo_mut(id) else { return };
        s.reboot();
        if s.get(x::STATUS_RETURN_LEVEL) >= 2 {
            let s = &*s;
            push_reply(replies, out, s, s.error_byte(0), &[]);
        }
    }

    fn sync_read(&mut self, params: &[u8], out: &mut [u8], replies: &mut Replies) {
        let Some((a, n)) = read_range(params) else {
            return;
        };
        if a + n > x::TABLE_LEN {
            return;
        }
        for &id in &params[4..] {
            if let Some(s) = self.servo(id) {
                if s.get(x::STATUS_RETURN_LEVEL) >= 1 {
                    push_reply(replies, out, s, s.error_byte(0), &s.table[a..a + n]);
                }
            }
        }
    }

    fn sync_write(&mut self, params: &[u8]) {
        let Some((a, n)) = read_range(params) else {
            return;
        };
        if n == 0 {
            return;
        }
        for entry in params[4..].chunks_exact(1 + n) {
            if let Some(s) = self.servo_mut(entry[0]) {
                s.write(a as u16, &entry[1..]);
            }
        }
    }
}

/// The `(address, length)` of a READ or SYNC READ / SYNC WRITE header.
fn read_range(params: &[u8]) -> Option<(usize, usize)> {
    match params {
        [a0, a1, l0, l1, ..] => Some((
            usize::from(u16::from_le_bytes([*a0, *a1])),
            usize::from(u16::from_le_bytes([*l0, *l1])),
        )),
        _ => None,
    }
}

/// Appends a status packet of `s` to `out` after the replies already there.
fn push_reply(replies: &mut Replies, out: &mut [u8], s: &Servo, error: u8, params: &[u8]) {
    let start = replies.last().map_or(0, |r| r.start + r.len);
    let Some(buf) = out.get_mut(start..) else {
        return;
    };
    if buf.len() < STATUS_OVERHEAD + 2 * params.len() {
        return;
    }
    if let Ok(len) = protocol::status(buf, s.id, error, params) {
        let delay_us = 2 * s.get(x::RETURN_DELAY_TIME);
        let _ = replies.push(Reply {
            id: s.id,
            delay_us,
            start,
            len,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bus() -> ServoBus {
        ServoBus::new((1..=4).map(|id| Servo::new(id, 2048)).collect())
    }

    fn send(bus: &mut ServoBus, packet: &[u8], now_ns: u64) -> Vec<(u8, u8, Vec<u8>)> {
        let mut out = [0u8; 512];
        let replies = bus.handle(packet, now_ns, &mut out);
        replies
            .iter()
            .map(|r| {
                let mut params = [0u8; 64];
                let p = protocol::decode(&out[r.start..r.start + r.len], &mut params).unwrap();
                (p.id, params[0], params[1..p.params_len].to_vec())
            })
            .collect()
    }

    fn packet(f: impl FnOnce(&mut [u8]) -> Result<usize, protocol::BufferTooSmall>) -> Vec<u8> {
        let mut b = [0u8; 128];
        let n = f(&mut b).unwrap();
        b[..n].to_vec()
    }

    #[test]
    fn ping_read_write_and_an_absent_id_stays_silent() {
        let mut b = bus();
        let r = send(&mut b, &packet(|o| protocol::ping(o, 2)), 0);
        assert_eq!(r, vec![(2, 0, vec![0x24, 0x04, FACTORY_FIRMWARE])]);
        assert!(send(&mut b, &packet(|o| protocol::ping(o, 9)), 0).is_empty());
        let torque_on = packet(|o| protocol::write(o, 3, 64, &[1]));
        assert_eq!(send(&mut b, &torque_on, 0), vec![(3, 0, vec![])]);
        // EEPROM is locked while torque is on.
        let mode = packet(|o| protocol::write(o, 3, 11, &[1]));
        assert_eq!(send(&mut b, &mode, 0), vec![(3, ERR_ACCESS, vec![])]);
        let read = packet(|o| protocol::read(o, 3, 132, 4));
        assert_eq!(
            send(&mut b, &read, 0),
            vec![(3, 0, 2048u32.to_le_bytes().to_vec())]
        );
    }

    #[test]
    fn a_bad_crc_is_not_executed_and_the_next_packet_answers() {
        let mut b = bus();
        let mut bad = packet(|o| protocol::write(o, 1, 64, &[1]));
        let n = bad.len();
        bad[n - 1] ^= 0xFF;
        assert_eq!(send(&mut b, &bad, 0), vec![(1, ERR_CRC, vec![])]);
        assert!(!b.servo(1).unwrap().torque_on());
        let good = packet(|o| protocol::write(o, 1, 64, &[1]));
        assert_eq!(send(&mut b, &good, 0), vec![(1, 0, vec![])]);
        assert!(b.servo(1).unwrap().torque_on());
    }

    #[test]
    fn servos_move_at_the_profile_velocity_and_sync_read_answers_in_order() {
        let mut b = bus();
        for id in 1..=4 {
            send(&mut b, &packet(|o| protocol::write(o, id, 64, &[1])), 0);
        }
        let goals = [(1u8, 2148u32.to_le_bytes()), (2, 1948u32.to_le_bytes())];
        assert!(send(&mut b, &packet(|o| protocol::sync_write(o, 116, &goals)), 0).is_empty());
        b.advance(0);
        b.advance(10_000_000); // 10 ms at 57 rev/min is about 39 ticks
        let p1 = b.servo(1).unwrap().position_ticks();
        assert!((2085..=2090).contains(&p1), "{p1}");
        // Moving at full speed: friction plus the viscous part, signed with the motion.
        let load = |b: &ServoBus, id| b.servo(id).unwrap().get(x::PRESENT_LOAD) as u16 as i16;
        assert_eq!((load(&b, 1), load(&b, 2)), (150, -150));
        b.advance(1_000_000_000);
        b.advance(1_001_000_000); // arrived in the step before: at rest now
        assert_eq!(load(&b, 1), 0, "at rest");
        let r = send(
            &mut b,
            &packet(|o| protocol::sync_read(o, 132, 4, &[1, 2, 3, 4])),
            0,
        );
        let ids: Vec<u8> = r.iter().map(|x| x.0).collect();
        assert_eq!(ids, [1, 2, 3, 4]);
        assert_eq!(r[0].2, 2148u32.to_le_bytes());
        assert_eq!(r[1].2, 1948u32.to_le_bytes());
    }

    #[test]
    fn a_hardware_error_turns_torque_off_and_sets_the_alert_bit_until_reboot() {
        let mut b = bus();
        send(&mut b, &packet(|o| protocol::write(o, 2, 64, &[1])), 0);
        b.servo_mut(2)
            .unwrap()
            .raise_hardware_error(protocol::HardwareError::OVERLOAD);
        let r = send(&mut b, &packet(|o| protocol::read(o, 2, 70, 1)), 0);
        assert_eq!(r, vec![(2, ALERT, vec![protocol::HardwareError::OVERLOAD])]);
        assert!(!b.servo(2).unwrap().torque_on());
        send(&mut b, &packet(|o| protocol::reboot(o, 2)), 0);
        let r = send(&mut b, &packet(|o| protocol::read(o, 2, 70, 1)), 0);
        assert_eq!(r, vec![(2, 0, vec![0])]);
    }

    #[test]
    fn the_bus_watchdog_stops_a_servo_when_the_bus_goes_silent() {
        let mut b = bus();
        send(&mut b, &packet(|o| protocol::write(o, 1, 98, &[5])), 0); // 100 ms
        send(&mut b, &packet(|o| protocol::write(o, 1, 64, &[1])), 0);
        send(
            &mut b,
            &packet(|o| protocol::write(o, 1, 116, &3000u32.to_le_bytes())),
            0,
        );
        let mut at_ms = Vec::new();
        for ms in 0..=300u64 {
            b.advance(ms * 1_000_000);
            at_ms.push(b.servo(1).unwrap().position_ticks());
        }
        // Moving until 100 ms of silence, then held where it was (the goal, 3000, not reached).
        assert!(
            at_ms[90] > at_ms[50] && at_ms[50] > 2048,
            "{:?}",
            &at_ms[..5]
        );
        assert_eq!(at_ms[110], at_ms[300], "stopped");
        assert!(at_ms[300] < 3000 && at_ms[300] >= at_ms[99]);
        assert_eq!(
            b.servo(1).unwrap().get(x::BUS_WATCHDOG),
            u32::from(WATCHDOG_FIRED)
        );
        // Goals are refused until the watchdog is cleared.
        let goal = packet(|o| protocol::write(o, 1, 116, &2048u32.to_le_bytes()));
        assert_eq!(
            send(&mut b, &goal, 600_000_000),
            vec![(1, ERR_DATA_LIMIT, vec![])]
        );
    }
}
