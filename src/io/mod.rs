//! Files and devices: reports, telemetry, recordings, the V4L2 camera, the servo bus, the host's
//! readiness (`doctor`).

pub mod calibration;
pub mod doctor;
pub mod dynamixel;
pub mod frame_recording;
pub mod json;
pub mod mcap;
pub mod model;
pub mod png;
pub mod procfs;
pub mod record_reader;
pub mod report;
pub mod serial_line;
pub mod telemetry;
pub mod v4l2;
