//! Files and devices: reports, recordings, the V4L2 camera, the host's readiness (`doctor`).

pub mod control_record;
pub mod doctor;
pub mod dynamixel;
pub mod model;
pub mod png;
pub mod replay;
pub mod report;
pub mod serial_line;
pub mod v4l2;
