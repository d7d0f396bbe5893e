//! The lockstep simulator and what is built on it: the IBVS basin, the threshold calibration,
//! the DLBVS dataset and the sweeps.

pub mod basin;
pub mod calibrate;
pub mod dataset;

pub mod lockstep;
pub mod mjpeg;
pub mod runs;
pub mod sweep;
