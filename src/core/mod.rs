//! The pure core: deterministic functions of their inputs, time passed in. No configuration
//! files, file system, clock or inter-process communication in here.

pub mod camera;
pub mod command_watchdog;
pub mod control;
pub mod control_record;
pub mod dlbvs;
pub mod driver_frames;
pub mod dynamixel;
pub mod estimate;
pub mod estimators;
pub mod features;
pub mod frame_faults;
pub mod frozen_frame;
pub mod handover;
pub mod histogram;
pub mod hybrid;
pub mod ibvs;
pub mod invariants;
pub mod kinematics;
pub mod lens;
pub mod metrics;
pub mod noise_band;
pub mod num;
pub mod plant;
pub mod render;
pub mod sad;
pub mod telemetry;
