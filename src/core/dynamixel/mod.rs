//! DYNAMIXEL servos as the robot's actuators (XL430-W250-T, Protocol 2.0): the packet codec and
//! the control table. Pure: bytes in, bytes out.

pub mod emulator;
pub mod faults;
pub mod protocol;
pub mod xl430;
