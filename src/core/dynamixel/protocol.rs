//! DYNAMIXEL Protocol 2.0 (ROBOTIS e-Manual, "Protocol 2.0"): packets built into and parsed from
//! caller-provided buffers, nothing allocated.
//!
//! A packet is `FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS... | CRC_L CRC_H`; LEN counts the
//! instruction, the (stuffed) parameters and the CRC. Byte stuffing: wherever `FF FF FD` occurs from
//! the instruction on, an extra `FD` follows it, so the header never appears inside a packet (the
//! two bytes before the instruction, the length, count as history, as in the official SDK). The
//! CRC is CRC-16 with polynomial 0x8005, initial value 0, no reflection, over everything before it.

/// The packet header (with its reserved byte).
pub const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];
/// The ID every servo listens to (no status reply, except for the instructions that define one).
pub const BROADCAST_ID: u8 = 0xFE;
/// Largest ID a servo may have.
pub const MAX_ID: u8 = 252;
/// Bytes of a packet around its parameters: header 4, ID 1, length 2, instruction 1, CRC 2.
pub const OVERHEAD: usize = 10;
/// Bytes of a status packet around its parameters (one more: the error byte).
pub const STATUS_OVERHEAD: usize = 11;

/// Instructions (e-Manual, Protocol 2.0 "Instruction").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Instruction {
    Ping = 0x01,
    Read = 0x02,
    Write = 0x03,
    Reboot = 0x08,
    Status = 0x55,
    SyncRead = 0x82,
    SyncWrite = 0x83,
}

impl Instruction {
    pub fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            0x01 => Self::Ping,
            0x02 => Self::Read,
            0x03 => Self::Write,
            0x08 => Self::Reboot,
            0x55 => Self::Status,
            0x82 => Self::SyncRead,
            0x83 => Self::SyncWrite,
            _ => return None,
        })
    }
}

/// CRC-16/0x8005 lookup table, built at compile time.
const CRC_TABLE: [u16; 256] = {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x8005
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
};

/// Continues a CRC-16 (polynomial 0x8005, MSB first) over `bytes`.
pub fn crc16(mut crc: u16, bytes: &[u8]) -> u16 {
    for &b in bytes {
        let k = ((crc >> 8) as u8 ^ b) as usize;
        crc = (crc << 8) ^ CRC_TABLE[k];
    }
    crc
}

/// A packet does not fit the buffer given for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a packet of at least {needed} bytes does not fit a {capacity}-byte buffer")]
pub struct BufferTooSmall {
    pub needed: usize,
    pub capacity: usize,
}

/// Writes one packet into a buffer, stuffing as it goes.
pub struct PacketWriter<'a> {
    out: &'a mut [u8],
    len: usize,
    /// The last two unstuffed bytes (the stuffing looks back at them).
    history: [u8; 2],
    overflow: bool,
}

impl<'a> PacketWriter<'a> {
    /// Starts a packet to `id` with `instruction` whose parameters will be `params_len` bytes
    /// (before stuffing; the length is corrected by [`Self::finish`]).
    pub fn new(out: &'a mut [u8], id: u8, instruction: u8, params_len: usize) -> Self {
        let unstuffed_len = (params_len + 3) as u16;
        let mut w = Self {
            out,
            len: 0,
            history: unstuffed_len.to_le_bytes(),
            overflow: false,
        };
        for b in HEADER {
            w.raw(b);
        }
        w.raw(id);
        w.raw(0);
        w.raw(0);
        w.push(instruction);
        w
    }

    fn raw(&mut self, b: u8) {
        match self.out.get_mut(self.len) {
            Some(slot) => *slot = b,
            None => self.overflow = true,
        }
        self.len += 1;
    }

    /// Appends one byte of the instruction/parameter field, stuffed where needed.
    pub fn push(&mut self, b: u8) {
        self.raw(b);
        if b == 0xFD && self.history == [0xFF, 0xFF] {
            self.raw(0xFD);
        }
        self.history = [self.history[1], b];
    }

    pub fn extend(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.push(b);
        }
    }

    pub fn u16(&mut self, v: u16) {
        self.extend(&v.to_le_bytes());
    }

    /// Writes the length and the CRC; returns the packet's length in bytes.
    pub fn finish(mut self) -> Result<usize, BufferTooSmall> {
        let needed = self.len + 2;
        if self.overflow || needed > self.out.len() {
            return Err(BufferTooSmall {
                needed,
                capacity: self.out.len(),
            });
        }
        let length = (self.len - 7 + 2) as u16;
        self.out[5..7].copy_from_slice(&length.to_le_bytes());
        let crc = crc16(0, &self.out[..self.len]);
        self.out[self.len..needed].copy_from_slice(&crc.to_le_bytes());
        self.len = needed;
        Ok(self.len)
    }
}

/// PING `id`.
pub fn ping(out: &mut [u8], id: u8) -> Result<usize, BufferTooSmall> {
    PacketWriter::new(out, id, Instruction::Ping as u8, 0).finish()
}

/// READ `length` bytes from `address` of `id`.
pub fn read(out: &mut [u8], id: u8, address: u16, length: u16) -> Result<usize, BufferTooSmall> {
    let mut w = PacketWriter::new(out, id, Instruction::Read as u8, 4);
    w.u16(address);
    w.u16(length);
    w.finish()
}

/// WRITE `data` to `address` of `id`.
pub fn write(out: &mut [u8], id: u8, address: u16, data: &[u8]) -> Result<usize, BufferTooSmall> {
    let mut w = PacketWriter::new(out, id, Instruction::Write as u8, 2 + data.len());
    w.u16(address);
    w.extend(data);
    w.finish()
}

/// REBOOT `id`.
pub fn reboot(out: &mut [u8], id: u8) -> Result<usize, BufferTooSmall> {
    PacketWriter::new(out, id, Instruction::Reboot as u8, 0).finish()
}

/// SYNC READ `length` bytes from `address` of every servo in `ids` (each replies in turn).
pub fn sync_read(
    out: &mut [u8],
    address: u16,
    length: u16,
    ids: &[u8],
) -> Result<usize, BufferTooSmall> {
    let mut w = PacketWriter::new(
        out,
        BROADCAST_ID,
        Instruction::SyncRead as u8,
        4 + ids.len(),
    );
    w.u16(address);
    w.u16(length);
    w.extend(ids);
    w.finish()
}

/// SYNC WRITE `N` bytes to `address` of each servo: `(id, data)` per servo (no reply).
pub fn sync_write<const N: usize>(
    out: &mut [u8],
    address: u16,
    entries: &[(u8, [u8; N])],
) -> Result<usize, BufferTooSmall> {
    let params = 4 + entries.len() * (1 + N);
    let mut w = PacketWriter::new(out, BROADCAST_ID, Instruction::SyncWrite as u8, params);
    w.u16(address);
    w.u16(N as u16);
    for (id, data) in entries {
        w.push(*id);
        w.extend(data);
    }
    w.finish()
}

/// A status packet's reply to `id`: its error byte and `params` (unstuffed) in the caller's buffer.
pub fn status(out: &mut [u8], id: u8, error: u8, params: &[u8]) -> Result<usize, BufferTooSmall> {
    let mut w = PacketWriter::new(out, id, Instruction::Status as u8, 1 + params.len());
    w.push(error);
    w.extend(params);
    w.finish()
}

/// Why bytes are not a valid packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("no packet header in {len} bytes")]
    NoHeader { len: usize },
    #[error("incomplete packet: {have} of at least {need} bytes")]
    Incomplete { have: usize, need: usize },
    #[error("length field {length} is too small for a packet")]
    BadLength { length: u16 },
    #[error("CRC {got:#06x} where the packet gives {want:#06x}")]
    BadCrc { got: u16, want: u16 },
    #[error("bad byte stuffing")]
    BadStuffing,
    #[error("parameters of {len} bytes do not fit a {capacity}-byte buffer")]
    ParamsTooLong { len: usize, capacity: usize },
}

/// One decoded packet: where it starts and ends in the input, and its fields; its parameters
/// were copied, unstuffed, into the caller's buffer (`params[..params_len]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Packet {
    /// Offset of the header in the input and the packet's length there (stuffed).
    pub start: usize,
    pub len: usize,
    pub id: u8,
    pub instruction: u8,
    pub params_len: usize,
}

impl Packet {
    /// Offset just past the packet in the input.
    pub fn end(&self) -> usize {
        self.start + self.len
    }
}

/// Offset of the first packet header in `bytes`.
pub fn find_header(bytes: &[u8]) -> Option<usize> {
    bytes.windows(HEADER.len()).position(|w| w == HEADER)
}

/// Decodes the first packet in `bytes` (anything before its header is skipped), copying its
/// unstuffed parameters into `params`. A packet with a bad CRC or bad stuffing is an error,
/// never a packet.
pub fn decode(bytes: &[u8], params: &mut [u8]) -> Result<Packet, DecodeError> {
    let start = find_header(bytes).ok_or(DecodeError::NoHeader { len: bytes.len() })?;
    let p = &bytes[start..];
    if p.len() < OVERHEAD {
        return Err(DecodeError::Incomplete {
            have: p.len(),
            need: OVERHEAD,
        });
    }
    let length = u16::from_le_bytes([p[5], p[6]]);
    if length < 3 {
        return Err(DecodeError::BadLength { length });
    }
    let len = 7 + usize::from(length);
    if p.len() < len {
        return Err(DecodeError::Incomplete {
            have: p.len(),
            need: len,
        });
    }
    let want = u16::from_le_bytes([p[len - 2], p[len - 1]]);
    let got = crc16(0, &p[..len - 2]);
    if got != want {
        return Err(DecodeError::BadCrc { got, want });
    }
    let params_len = unstuff(&p[5..len - 2], params)?;
    Ok(Packet {
        start,
        len,
        id: p[4],
        instruction: p[7],
        params_len,
    })
}

/// Unstuffs the parameters of `field` (length bytes, instruction, stuffed parameters) into
/// `params`; returns their length.
fn unstuff(field: &[u8], params: &mut [u8]) -> Result<usize, DecodeError> {
    let mut n = 0;
    let mut i = 3; // the length bytes and the instruction are history only
    while i < field.len() {
        let b = field[i];
        let stuffed =
            b == 0xFD && field[i - 1] == 0xFD && field[i - 2] == 0xFF && field[i - 3] == 0xFF;
        if stuffed {
            i += 1;
            continue;
        }
        // An unstuffed header inside a packet is not a valid packet.
        if b == 0xFD && field[i - 1] == 0xFF && field[i - 2] == 0xFF {
            let next = field.get(i + 1).copied();
            if next != Some(0xFD) {
                return Err(DecodeError::BadStuffing);
            }
        }
        let capacity = params.len();
        let slot = params.get_mut(n).ok_or(DecodeError::ParamsTooLong {
            len: n + 1,
            capacity,
        })?;
        *slot = b;
        n += 1;
        i += 1;
    }
    Ok(n)
}

/// The error byte of a status packet (e-Manual, Protocol 2.0 "Status Packet").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StatusError(pub u8);

impl StatusError {
    /// Bit 7: the servo has a hardware error (read Hardware Error Status to see which).
    pub fn alert(self) -> bool {
        self.0 & 0x80 != 0
    }

    /// The error number, 0 when none.
    pub fn code(self) -> u8 {
        self.0 & 0x7F
    }

    pub fn name(self) -> &'static str {
        match self.code() {
            0 => "none",
            1 => "result fail",
            2 => "instruction error",
            3 => "CRC error",
            4 => "data range error",
            5 => "data length error",
            6 => "data limit error",
            7 => "access error",
            _ => "unknown error",
        }
    }
}

/// Hardware Error Status (address 70) bits of the XL430.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HardwareError(pub u8);

impl HardwareError {
    pub const INPUT_VOLTAGE: u8 = 1 << 0;
    pub const OVERHEATING: u8 = 1 << 2;
    pub const MOTOR_ENCODER: u8 = 1 << 3;
    pub const ELECTRICAL_SHOCK: u8 = 1 << 4;
    pub const OVERLOAD: u8 = 1 << 5;

    /// The names of the bits set, in bit order.
    pub fn names(self) -> impl Iterator<Item = &'static str> {
        [
            (Self::INPUT_VOLTAGE, "input voltage"),
            (Self::OVERHEATING, "overheating"),
            (Self::MOTOR_ENCODER, "motor encoder"),
            (Self::ELECTRICAL_SHOCK, "electrical shock"),
            (Self::OVERLOAD, "overload"),
        ]
        .into_iter()
        .filter(move |(bit, _)| self.0 & bit != 0)
        .map(|(_, name)| name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ping_matches_the_e_manual_example() {
        // e-Manual, Protocol 2.0, "Ping" example: ID 1.
        let mut buf = [0u8; 16];
        let n = ping(&mut buf, 1).unwrap();
        assert_eq!(
            &buf[..n],
            &[0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E]
        );
    }

    #[test]
    fn stuffing_inserts_fd_after_ff_ff_fd_and_decoding_removes_it() {
        let mut buf = [0u8; 32];
        let data = [0xFF, 0xFF, 0xFD, 0x01];
        let n = write(&mut buf, 3, 116, &data).unwrap();
        // instruction, address (2), then FF FF FD FD 01.
        assert_eq!(
            &buf[7..n - 2],
            &[0x03, 116, 0, 0xFF, 0xFF, 0xFD, 0xFD, 0x01]
        );
        assert_eq!(u16::from_le_bytes([buf[5], buf[6]]) as usize, n - 7);
        let mut params = [0u8; 16];
        let p = decode(&buf[..n], &mut params).unwrap();
        assert_eq!((p.id, p.instruction, p.len), (3, 0x03, n));
        assert_eq!(&params[..p.params_len], &[116, 0, 0xFF, 0xFF, 0xFD, 0x01]);
    }

    #[test]
    fn a_bad_crc_is_an_error_and_a_short_buffer_too() {
        let mut buf = [0u8; 16];
        let n = status(&mut buf, 2, 0, &[0x24, 0x04, 0x2A]).unwrap();
        let mut params = [0u8; 8];
        assert!(decode(&buf[..n], &mut params).is_ok());
        buf[n - 1] ^= 0x01;
        assert!(matches!(
            decode(&buf[..n], &mut params),
            Err(DecodeError::BadCrc { .. })
        ));
        assert!(matches!(
            decode(&buf[..n - 3], &mut params),
            Err(DecodeError::Incomplete { .. })
        ));
        assert_eq!(
            ping(&mut [0u8; 9], 1),
            Err(BufferTooSmall {
                needed: 10,
                capacity: 9
            })
        );
    }

    #[test]
    fn error_bytes_and_hardware_errors_are_named() {
        let e = StatusError(0x83);
        assert!(e.alert());
        assert_eq!(e.name(), "CRC error");
        let h = HardwareError(HardwareError::OVERLOAD | HardwareError::INPUT_VOLTAGE);
        assert_eq!(h.names().collect::<Vec<_>>(), ["input voltage", "overload"]);
    }
}
