//! The XL430-W250-T's control table (ROBOTIS e-Manual, XL430-W250 "Control Table"): the registers
//! hvs reads and writes, with their addresses and sizes. Multi-byte values are little-endian;
//! EEPROM registers (addresses below 64) are write-locked while Torque Enable is 1.

/// One register of the control table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Register {
    pub name: &'static str,
    pub address: u16,
    /// Size in bytes (1, 2 or 4).
    pub size: u16,
}

impl Register {
    const fn new(name: &'static str, address: u16, size: u16) -> Self {
        Self {
            name,
            address,
            size,
        }
    }

    /// In the EEPROM area (write-locked while torque is on).
    pub fn eeprom(&self) -> bool {
        self.address < TORQUE_ENABLE.address
    }
}

pub const MODEL_NUMBER: Register = Register::new("Model Number", 0, 2);
pub const FIRMWARE_VERSION: Register = Register::new("Firmware Version", 6, 1);
pub const ID: Register = Register::new("ID", 7, 1);
pub const BAUD_RATE: Register = Register::new("Baud Rate", 8, 1);
/// Reply delay in units of 2 us (factory 250 = 500 us; hvs wants 0).
pub const RETURN_DELAY_TIME: Register = Register::new("Return Delay Time", 9, 1);
pub const OPERATING_MODE: Register = Register::new("Operating Mode", 11, 1);
pub const MAX_POSITION_LIMIT: Register = Register::new("Max Position Limit", 48, 4);
pub const MIN_POSITION_LIMIT: Register = Register::new("Min Position Limit", 52, 4);
pub const TORQUE_ENABLE: Register = Register::new("Torque Enable", 64, 1);
pub const LED: Register = Register::new("LED", 65, 1);
/// 0: reply to PING only, 1: also to READ, 2: to everything.
pub const STATUS_RETURN_LEVEL: Register = Register::new("Status Return Level", 68, 1);
pub const HARDWARE_ERROR_STATUS: Register = Register::new("Hardware Error Status", 70, 1);
/// Units of 20 ms; 0 disables it; the servo stops when the bus is silent that long.
pub const BUS_WATCHDOG: Register = Register::new("Bus Watchdog", 98, 1);
/// Bus Watchdog unit, and the value the register takes when the watchdog fired (-1: goals are
/// refused until it is written 0).
pub const BUS_WATCHDOG_UNIT_MS: u32 = 20;
pub const BUS_WATCHDOG_FIRED: u8 = 0xFF;
pub const GOAL_VELOCITY: Register = Register::new("Goal Velocity", 104, 4);
pub const PROFILE_ACCELERATION: Register = Register::new("Profile Acceleration", 108, 4);
pub const PROFILE_VELOCITY: Register = Register::new("Profile Velocity", 112, 4);
pub const GOAL_POSITION: Register = Register::new("Goal Position", 116, 4);
pub const MOVING: Register = Register::new("Moving", 122, 1);
/// The XL430 has no Present Current; address 126 is Present Load.
pub const PRESENT_LOAD: Register = Register::new("Present Load", 126, 2);
pub const PRESENT_VELOCITY: Register = Register::new("Present Velocity", 128, 4);
/// Signed 32-bit.
pub const PRESENT_POSITION: Register = Register::new("Present Position", 132, 4);
pub const PRESENT_INPUT_VOLTAGE: Register = Register::new("Present Input Voltage", 144, 2);
pub const PRESENT_TEMPERATURE: Register = Register::new("Present Temperature", 146, 1);

/// Every register above, for lookup by name (`hvs servo read ID present_position`).
pub const REGISTERS: [Register; 23] = [
    MODEL_NUMBER,
    FIRMWARE_VERSION,
    ID,
    BAUD_RATE,
    RETURN_DELAY_TIME,
    OPERATING_MODE,
    MAX_POSITION_LIMIT,
    MIN_POSITION_LIMIT,
    TORQUE_ENABLE,
    LED,
    STATUS_RETURN_LEVEL,
    HARDWARE_ERROR_STATUS,
    BUS_WATCHDOG,
    GOAL_VELOCITY,
    PROFILE_ACCELERATION,
    PROFILE_VELOCITY,
    GOAL_POSITION,
    MOVING,
    PRESENT_LOAD,
    PRESENT_VELOCITY,
    PRESENT_POSITION,
    PRESENT_INPUT_VOLTAGE,
    PRESENT_TEMPERATURE,
];

/// The register named `name` (case and `_` / `-` / space ignored: `present_position`).
pub fn register(name: &str) -> Option<Register> {
    let key = |s: &str| {
        s.chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .map(|c| c.to_ascii_lowercase())
            .collect::<String>()
    };
    let want = key(name);
    REGISTERS.into_iter().find(|r| key(r.name) == want)
}

/// Size of the control table the emulator models (through Present Temperature).
pub const TABLE_LEN: usize = 147;

/// Model Number of the XL430-W250.
pub const MODEL_XL430_W250: u16 = 1060;
/// Operating Mode: position control.
pub const MODE_POSITION: u8 = 3;
/// Ticks per revolution (0.088 degrees per tick).
pub const TICKS_PER_REV: u32 = 4096;

/// Baud Rate register values and their rates (e-Manual).
pub const BAUD_RATES: [(u8, u32); 8] = [
    (0, 9_600),
    (1, 57_600),
    (2, 115_200),
    (3, 1_000_000),
    (4, 2_000_000),
    (5, 3_000_000),
    (6, 4_000_000),
    (7, 4_500_000),
];

/// The rate of a Baud Rate register value.
pub fn baud_of(code: u8) -> Option<u32> {
    BAUD_RATES.iter().find(|(c, _)| *c == code).map(|(_, b)| *b)
}

/// The Baud Rate register value of a rate.
pub fn baud_code(baud: u32) -> Option<u8> {
    BAUD_RATES.iter().find(|(_, b)| *b == baud).map(|(c, _)| *c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eeprom_is_below_torque_enable_and_baud_codes_round_trip() {
        assert!(OPERATING_MODE.eeprom() && MAX_POSITION_LIMIT.eeprom());
        assert!(!TORQUE_ENABLE.eeprom() && !GOAL_POSITION.eeprom());
        assert_eq!(baud_code(57_600), Some(1));
        assert_eq!(baud_of(3), Some(1_000_000));
        assert_eq!(baud_of(9), None);
        assert_eq!(register("present_position"), Some(PRESENT_POSITION));
        assert_eq!(register("Bus-Watchdog"), Some(BUS_WATCHDOG));
        assert_eq!(register("goal"), None);
        assert_eq!(
            PRESENT_TEMPERATURE.address as usize + PRESENT_TEMPERATURE.size as usize,
            TABLE_LEN
        );
    }
}
