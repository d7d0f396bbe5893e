//! The DYNAMIXEL bus driver (Protocol 2.0 over `serialport`): instructions to the XL430 servos and
//! their status replies, with read timeouts derived from the baud rate and the expected reply
//! length. The per-cycle calls (SYNC WRITE of the goals, SYNC READ of the present state) use
//! buffers inside the driver and allocate nothing while the bus is healthy.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::core::dynamixel::protocol::{self, DecodeError, StatusError, STATUS_OVERHEAD};
use crate::core::dynamixel::xl430::Register;

/// Largest packet the driver sends or expects (4 servos' SYNC READ replies are far below it).
const BUF_LEN: usize = 512;

/// A bus operation failed; every variant names the port, and the servo where there is one.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("{port}: cannot open at {baud} baud")]
    Open {
        port: PathBuf,
        baud: u32,
        #[source]
        source: serialport::Error,
    },
    #[error("{port}: cannot {op}")]
    Io {
        port: PathBuf,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{port}: no reply from servo {id} within {timeout_us} us")]
    Timeout {
        port: PathBuf,
        id: u8,
        timeout_us: u64,
    },
    #[error("{port}: corrupt reply from servo {id}")]
    Corrupt {
        port: PathBuf,
        id: u8,
        #[source]
        source: DecodeError,
    },
    #[error("{port}: servo {id} answered {error} (status error byte {byte:#04x})", byte = .error.0, error = .error.name())]
    Status {
        port: PathBuf,
        id: u8,
        error: StatusError,
    },
    #[error("{port}: no reply from servo {id} (servo {next} answered in its turn)")]
    Missing { port: PathBuf, id: u8, next: u8 },
    #[error("{port}: no time left in the bus cycle for servo {id}")]
    NoTime { port: PathBuf, id: u8 },
    #[error("{port}: reply of {got} bytes where {want} were asked")]
    WrongLength {
        port: PathBuf,
        want: usize,
        got: usize,
    },
    #[error("{port}: a packet of {needed} bytes does not fit the driver's buffer")]
    TooLong { port: PathBuf, needed: usize },
}

impl BusError {
    /// A lost, corrupt or stale reply (worth asking again), rather than a refusal or a broken
    /// port.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            Self::Timeout { .. }
                | Self::Corrupt { .. }
                | Self::Missing { .. }
                | Self::WrongLength { .. }
        )
    }
}

/// Attempts of each start-up exchange before a lost reply is an error (start-up is not timed:
/// a reply lost to a busy machine is asked for again).
pub const STARTUP_ATTEMPTS: u32 = 3;

/// Timing of the replies: `timeout = wire time of the reply + return delay + margin`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplyTiming {
    pub baud: u32,
    /// The servos' Return Delay Time (2 us units times 2; 500 us at the factory, 0 once set).
    pub return_delay_us: u64,
    /// What the adapter and the OS add (the USB latency timer first of all).
    pub margin_us: u64,
}

impl ReplyTiming {
    /// How long to wait for `reply_bytes` of one servo's reply.
    pub fn timeout(&self, reply_bytes: usize) -> Duration {
        self.earliest(reply_bytes) + Duration::from_micros(self.margin_us)
    }

    /// The soonest `bytes` can be on the wire: their wire time (10 bits a byte) plus the
    /// return delay, without the margin.
    pub fn earliest(&self, bytes: usize) -> Duration {
        let wire_us = bytes as u64 * 10 * 1_000_000 / u64::from(self.baud.max(1));
        Duration::from_micros(wire_us + self.return_delay_us)
    }
}

/// What a servo's reply carried: its error byte and its data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reply {
    pub error: StatusError,
    pub len: usize,
    pub data: [u8; 16],
}

/// The bus: one serial port and the driver's buffers.
pub struct Bus {
    port: serialport::TTYPort,
    path: PathBuf,
    pub timing: ReplyTiming,
    tx: [u8; BUF_LEN],
    rx: [u8; BUF_LEN],
    rx_len: usize,
    params: [u8; BUF_LEN],
    /// No wait for a reply goes past this (the end of the bus cycle's budget).
    deadline: Option<Instant>,
}

impl Bus {
    /// Opens `path` at the timing's baud rate (8N1, raw).
    pub fn open(path: &Path, timing: ReplyTiming) -> Result<Self, BusError> {
        let port = serialport::new(path.to_string_lossy(), timing.baud)
            .timeout(Duration::from_millis(1))
            .open_native()
            .map_err(|source| BusError::Open {
                port: path.to_path_buf(),
                baud: timing.baud,
                source,
            })?;
        Ok(Self {
            port,
            path: path.to_path_buf(),
            timing,
            tx: [0; BUF_LEN],
            rx: [0; BUF_LEN],
            rx_len: 0,
            params: [0; BUF_LEN],
            deadline: None,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bounds every wait for a reply from now on (None: only the reply timeouts).
    pub fn set_deadline(&mut self, deadline: Option<Instant>) {
        self.deadline = deadline;
    }

    /// Runs the exchange `f` until it succeeds, fails for good, or [`STARTUP_ATTEMPTS`] are used
    /// up by lost replies. Before asking again the line is drained until it has been quiet for
    /// one reply timeout, so that a late reply to the first request is not taken for the answer
    /// to the next (Protocol 2.0 has no sequence numbers).
    pub fn ask<T>(
        &mut self,
        mut f: impl FnMut(&mut Self) -> Result<T, BusError>,
    ) -> Result<T, BusError> {
        let mut left = STARTUP_ATTEMPTS;
        loop {
            match f(self) {
                Err(e) if e.is_transient() && left > 1 => {
                    left -= 1;
                    self.drain(self.timing.timeout(BUF_LEN))?;
                }
                r => return r,
            }
        }
    }

    /// Reads and drops whatever arrives until the line has been quiet for `quiet`.
    fn drain(&mut self, quiet: Duration) -> Result<(), BusError> {
        let _ = serialport::SerialPort::set_timeout(&mut self.port, quiet);
        loop {
            match self.port.read(&mut self.rx) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => break,
                Err(source) => return Err(self.io("read")(source)),
            }
        }
        self.rx_len = 0;
        Ok(())
    }

    /// Whether a reply of `data_len` bytes to a request of `request_bytes` can still arrive
    /// before the deadline (their wire time and the return delay; the wait for it is cut at
    /// the deadline whatever the margin).
    pub fn fits(&self, request_bytes: usize, data_len: usize) -> bool {
        let need = self
            .timing
            .earliest(request_bytes + STATUS_OVERHEAD + data_len);
        self.deadline.is_none_or(|d| Instant::now() + need <= d)
    }

    fn io(&self, op: &'static str) -> impl FnOnce(std::io::Error) -> BusError + '_ {
        move |source| BusError::Io {
            port: self.path.clone(),
            op,
            source,
        }
    }

    /// Sends the `len` bytes built in the transmit buffer, after dropping anything unread.
    fn send(&mut self, len: usize) -> Result<(), BusError> {
        self.rx_len = 0;
        let _ = serialport::SerialPort::clear(&self.port, serialport::ClearBuffer::Input);
        let tx = &self.tx[..len];
        self.port.write_all(tx).map_err(|source| BusError::Io {
            port: self.path.clone(),
            op: "write",
            source,
        })
    }

    fn build(
        &mut self,
        f: impl FnOnce(&mut [u8]) -> Result<usize, protocol::BufferTooSmall>,
    ) -> Result<usize, BusError> {
        f(&mut self.tx).map_err(|e| BusError::TooLong {
            port: self.path.clone(),
            needed: e.needed,
        })
    }

    /// Receives the status packet of `id` with `data_len` bytes of data, within its timeout and
    /// the deadline; the bytes after it stay for the next call (the next servo of a SYNC READ).
    /// The reply of a servo in `later` (those that answer after `id`) means that `id`'s was
    /// lost, and stays for them; any other servo's reply is a late one, skipped, and so is a
    /// reply of `id` with no error and another data length (see [`Self::is_late`]).
    fn receive(&mut self, id: u8, data_len: usize, later: &[u8]) -> Result<Reply, BusError> {
        let timeout = self.timing.timeout(STATUS_OVERHEAD + data_len);
        let deadline = self.deadline.map_or(Instant::now() + timeout, |d| {
            d.min(Instant::now() + timeout)
        });
        loop {
            match protocol::decode(&self.rx[..self.rx_len], &mut self.params) {
                Ok(p) if p.id == id && self.is_late(&p, data_len) => {
                    self.discard(p.end());
                    continue;
                }
                Ok(p) if p.id == id => return self.take(p, id, data_len),
                Ok(p) if later.contains(&p.id) => {
                    return Err(BusError::Missing {
                        port: self.path.clone(),
                        id,
                        next: p.id,
                    })
                }
                Ok(p) => {
                    self.discard(p.end());
                    continue;
                }
                Err(DecodeError::Incomplete { .. } | DecodeError::NoHeader { .. }) => {}
                Err(source) => {
                    self.skip_header();
                    return Err(BusError::Corrupt {
                        port: self.path.clone(),
                        id,
                        source,
                    });
                }
            }
            let now = Instant::now();
            if now >= deadline || self.rx_len == BUF_LEN {
                self.skip_header();
                return Err(BusError::Timeout {
                    port: self.path.clone(),
                    id,
                    timeout_us: timeout.as_micros() as u64,
                });
            }
            let _ = serialport::SerialPort::set_timeout(&mut self.port, deadline - now);
            match self.port.read(&mut self.rx[self.rx_len..]) {
                Ok(n) => self.rx_len += n,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(source) => return Err(self.io("read")(source)),
            }
        }
    }

    /// Whether a packet of the servo asked carries no error and a data length other than the one
    /// asked: the late reply to an earlier request (Protocol 2.0 has no sequence numbers), not
    /// this request's, so the wait for the answer goes on.
    /// A packet without even the error byte is no status reply at all, and is skipped too.
    fn is_late(&self, p: &protocol::Packet, data_len: usize) -> bool {
        match p.params_len.checked_sub(1) {
            None => true,
            Some(got) => StatusError(self.params[0]).code() == 0 && got != data_len,
        }
    }

    /// Drops the first `end` received bytes.
    fn discard(&mut self, end: usize) {
        self.rx.copy_within(end..self.rx_len, 0);
        self.rx_len -= end;
    }

    /// Drops the received bytes up to and including the first header byte (a corrupt or
    /// unfinished packet: the packets after it stay), or all of them if there is no header.
    fn skip_header(&mut self) {
        let end = protocol::find_header(&self.rx[..self.rx_len]).map_or(self.rx_len, |s| s + 1);
        self.discard(end.min(self.rx_len));
    }

    /// Checks a decoded packet of `id` against what was asked and keeps the bytes after it.
    fn take(&mut self, p: protocol::Packet, id: u8, data_len: usize) -> Result<Reply, BusError> {
        self.discard(p.end());
        let got = p.params_len.saturating_sub(1);
        let error = StatusError(self.params[0]);
        if error.code() != 0 {
            return Err(BusError::Status {
                port: self.path.clone(),
                id,
                error,
            });
        }
        if got != data_len || got > 16 {
            return Err(BusError::WrongLength {
                port: self.path.clone(),
                want: data_len,
                got,
            });
        }
        let mut data = [0u8; 16];
        data[..got].copy_from_slice(&self.params[1..1 + got]);
        Ok(Reply {
            error,
            len: got,
            data,
        })
    }

    /// PING: the servo's model number and firmware version.
    pub fn ping(&mut self, id: u8) -> Result<(u16, u8), BusError> {
        let n = self.build(|b| protocol::ping(b, id))?;
        self.send(n)?;
        let r = self.receive(id, 3, &[])?;
        Ok((u16::from_le_bytes([r.data[0], r.data[1]]), r.data[2]))
    }

    /// READ of one register: the servo's reply (its error byte and the bytes).
    pub fn read_reply(&mut self, id: u8, reg: Register) -> Result<Reply, BusError> {
        let n = self.build(|b| protocol::read(b, id, reg.address, reg.size))?;
        self.send(n)?;
        self.receive(id, usize::from(reg.size), &[])
    }

    /// READ of one register (unsigned, little-endian).
    pub fn read(&mut self, id: u8, reg: Register) -> Result<u32, BusError> {
        let r = self.read_reply(id, reg)?;
        let mut v = [0u8; 4];
        v[..r.len].copy_from_slice(&r.data[..r.len]);
        Ok(u32::from_le_bytes(v))
    }

    /// WRITE of one register, with the servo's acknowledgement (Status Return Level 2).
    pub fn write(&mut self, id: u8, reg: Register, value: u32) -> Result<(), BusError> {
        let bytes = value.to_le_bytes();
        let data = &bytes[..usize::from(reg.size)];
        let n = self.build(|b| protocol::write(b, id, reg.address, data))?;
        self.send(n)?;
        self.receive(id, 0, &[]).map(|_| ())
    }

    /// REBOOT, acknowledged.
    pub fn reboot(&mut self, id: u8) -> Result<(), BusError> {
        let n = self.build(|b| protocol::reboot(b, id))?;
        self.send(n)?;
        self.receive(id, 0, &[]).map(|_| ())
    }

    /// SYNC WRITE of a 4-byte register to each servo (no reply).
    pub fn sync_write4(&mut self, reg: Register, values: &[(u8, u32); 4]) -> Result<(), BusError> {
        let entries = values.map(|(id, v)| (id, v.to_le_bytes()));
        let n = self.build(|b| protocol::sync_write(b, reg.address, &entries))?;
        self.send(n)
    }

    /// SYNC READ of `len` bytes from `address` of each servo in `ids`: each one's reply, or why
    /// it has none (a lost or corrupt reply does not stop the others).
    pub fn sync_read(
        &mut self,
        address: u16,
        len: u16,
        ids: &[u8; 4],
    ) -> Result<[Result<Reply, BusError>; 4], BusError> {
        let n = self.build(|b| protocol::sync_read(b, address, len, ids))?;
        self.send(n)?;
        let mut k = 0;
        Ok(ids.map(|id| {
            k += 1;
            self.receive(id, usize::from(len), &ids[k..])
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timeouts_follow_the_baud_rate_and_the_reply_length() {
        let t = ReplyTiming {
            baud: 57_600,
            return_delay_us: 0,
            margin_us: 1_000,
        };
        // 15 bytes at 57600 baud: 2.6 ms on the wire.
        assert_eq!(t.timeout(15), Duration::from_micros(2_604 + 1_000));
        let fast = ReplyTiming {
            baud: 1_000_000,
            ..t
        };
        assert_eq!(fast.timeout(15), Duration::from_micros(150 + 1_000));
    }

    /// A servo on a pseudo-terminal that answers the first request it reads with `replies`
    /// (status packets of servo 4: error byte and data), all in one write.
    fn servo_answering(replies: &'static [&'static [u8]]) -> (Bus, std::thread::JoinHandle<()>) {
        let line = crate::io::serial_line::SerialLine::pty().unwrap();
        let timing = ReplyTiming {
            baud: 1_000_000,
            return_delay_us: 0,
            margin_us: 50_000,
        };
        let bus = Bus::open(line.path(), timing).unwrap();
        let peer = std::thread::spawn(move || {
            let mut request = [0u8; 64];
            while line.read(&mut request, Duration::from_secs(5)).unwrap() == 0 {}
            let (mut bytes, mut out) = (Vec::new(), [0u8; 64]);
            for r in replies {
                let n = protocol::status(&mut out, 4, r[0], &r[1..]).unwrap();
                bytes.extend_from_slice(&out[..n]);
            }
            line.write_all(&bytes).unwrap();
            std::thread::sleep(Duration::from_millis(200)); // the line stays open meanwhile
        });
        (bus, peer)
    }

    #[test]
    fn a_late_reply_of_another_length_is_skipped_for_the_answer_after_it() {
        // A READ's 4-byte reply that came too late, then the REBOOT's own (no data).
        let (mut bus, peer) = servo_answering(&[&[0, 1, 2, 3, 4], &[0]]);
        bus.reboot(4).unwrap();
        peer.join().unwrap();
    }

    #[test]
    fn a_late_reply_alone_is_no_answer() {
        let (mut bus, peer) = servo_answering(&[&[0, 1, 2, 3, 4]]);
        let e = bus.reboot(4).unwrap_err();
        assert!(matches!(e, BusError::Timeout { id: 4, .. }), "{e}");
        peer.join().unwrap();
    }

    #[test]
    fn a_refusal_is_the_answer_whatever_its_length() {
        // Error byte 0x02 (instruction error) without data, to a READ of 4 bytes.
        let (mut bus, peer) = servo_answering(&[&[0x02]]);
        let e = bus.read(4, crate::core::dynamixel::xl430::PRESENT_POSITION);
        assert!(matches!(e, Err(BusError::Status { id: 4, .. })), "{e:?}");
        peer.join().unwrap();
    }
}

/// A servo's setting that start-up could not accept.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("servo {id}: {register} is {found}, wanted {wanted}")]
    Register {
        id: u8,
        register: &'static str,
        found: u32,
        wanted: String,
    },
}

/// What start-up asks of each servo.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetupParams {
    /// Goal ticks of the tendon limits (both ends of every servo's travel) must lie within the
    /// servo's Min/Max Position Limit.
    pub travel_ticks: (u32, u32),
    /// Bus Watchdog in its 20 ms units (0: off).
    pub bus_watchdog: u8,
}

/// Start-up of one servo: it answers as an XL430-W250 in position mode, its position limits
/// cover the tendon travel; then (torque off for the EEPROM) Return Delay Time 0, Status Return
/// Level 2, its Bus Watchdog armed, torque on. Each refusal names the servo, the register, the
/// value found and the value wanted.
pub fn set_up(bus: &mut Bus, id: u8, p: &SetupParams) -> Result<(), SetupError> {
    use crate::core::dynamixel::xl430 as x;
    let check = |register: Register, found: u32, ok: bool, wanted: String| {
        if ok {
            Ok(())
        } else {
            Err(SetupError::Register {
                id,
                register: register.name,
                found,
                wanted,
            })
        }
    };
    let (model, _) = bus.ask(|b| b.ping(id))?;
    check(
        x::MODEL_NUMBER,
        u32::from(model),
        model == x::MODEL_XL430_W250,
        format!("{} (XL430-W250)", x::MODEL_XL430_W250),
    )?;
    bus.ask(|b| b.write(id, x::TORQUE_ENABLE, 0))?;
    let mode = bus.ask(|b| b.read(id, x::OPERATING_MODE))?;
    let want_mode = u32::from(x::MODE_POSITION);
    check(
        x::OPERATING_MODE,
        mode,
        mode == want_mode,
        format!("{want_mode} (position control)"),
    )?;
    let (lo, hi) = p.travel_ticks;
    let min = bus.ask(|b| b.read(id, x::MIN_POSITION_LIMIT))?;
    check(
        x::MIN_POSITION_LIMIT,
        min,
        min <= lo,
        format!("<= {lo} (the tendon limit)"),
    )?;
    let max = bus.ask(|b| b.read(id, x::MAX_POSITION_LIMIT))?;
    check(
        x::MAX_POSITION_LIMIT,
        max,
        max >= hi,
        format!(">= {hi} (the tendon limit)"),
    )?;
    if bus.ask(|b| b.read(id, x::RETURN_DELAY_TIME))? != 0 {
        bus.ask(|b| b.write(id, x::RETURN_DELAY_TIME, 0))?;
    }
    bus.ask(|b| b.write(id, x::STATUS_RETURN_LEVEL, 2))?;
    bus.ask(|b| b.write(id, x::BUS_WATCHDOG, 0))?; // clears a watchdog that fired before
    bus.ask(|b| b.write(id, x::BUS_WATCHDOG, u32::from(p.bus_watchdog)))?;
    bus.ask(|b| b.write(id, x::TORQUE_ENABLE, 1))?;
    Ok(())
}

/// The USB adapter's latency timer (ms) of a `/dev/ttyUSBn` port, from sysfs (FTDI adapters
/// such as the U2D2 default to 16 ms, which dominates a bus cycle); None for other ports.
pub fn latency_timer_ms(port: &Path) -> Option<u32> {
    let name = std::fs::canonicalize(port).ok()?.file_name()?.to_owned();
    let file = Path::new("/sys/bus/usb-serial/devices")
        .join(name)
        .join("latency_timer");
    std::fs::read_to_string(file).ok()?.trim().parse().ok()
}

/// The udev rule that sets an FTDI adapter's latency timer to 1 ms.
pub const LATENCY_UDEV_RULE: &str = "ACTION==\"add\", SUBSYSTEM==\"usb-serial\", DRIVER==\"ftdi_sio\", ATTR{latency_timer}=\"1\"   (e.g. /etc/udev/rules.d/99-dynamixel.rules, then re-plug)";
