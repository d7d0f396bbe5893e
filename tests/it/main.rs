//! The integration tests, one module per subject, in one test binary: one link of tract and
//! iceoryx2 instead of one per file (tools/test-all.sh runs them with cargo-nextest, one process
//! per test; `.config/nextest.toml` gives the real-time runs the machine to themselves). Run one
//! subject with `cargo test --test it runtime::` (or `cargo nextest run -E 'test(/^runtime::/)'`).

mod common;

// The core and the lockstep simulator.
mod control_sim;
mod dlbvs;
mod features;
mod hvs_sim;
mod hybrid_props;
mod ibvs_sim;
mod lens;
mod noise_band;

// Configuration, calibration files, the command line and this PC.
mod calibration;
mod config;
mod deploy;
mod doctor;

// Fault plans: in simulated time and with real processes.
mod fault_plans;
mod fault_plans_rt;

// The real-time runtime with real processes over iceoryx2.
mod failsafe;
mod ipc;
mod monitor;
mod replay;
mod runtime;
mod soak;
mod zero_alloc;

// The servo bus: the codec and the emulator against the official ROBOTIS SDK.
mod dynamixel_codec;
mod servo_bus;
