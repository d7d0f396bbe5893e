//! `hvs plant`: the simulated robot, or with `--serial` the emulated servos behind it.

use std::path::PathBuf;

use anyhow::{bail, Result};

use super::runtime_args::RuntimeArgs;

/// Runtime process: the simulated TDCR (servo lag), commands in, plant state out.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// Emulate rt.toml's [dynamixel] servos behind a serial line: a new pseudo-terminal (its path
    /// is printed as `serial bus: /dev/pts/N`), or the device given; the servo positions drive
    /// the simulated robot.
    #[arg(long, num_args = 0..=1, value_name = "PATH")]
    pub serial: Option<Option<PathBuf>>,
    /// With --serial: inject a fault into the emulated servos' replies, KIND@ID:AFTER+COUNT
    /// (KIND drop, crc, delay, hwerror or disconnect; ID a servo or *; COUNT replies after the
    /// first AFTER), e.g. `drop@2:100+5`. Repeatable.
    #[arg(long = "fault", requires = "serial")]
    pub faults: Vec<hvs::core::dynamixel::faults::Fault>,
    /// With --serial: emulate the bus at this rate instead of rt.toml's [dynamixel] baud.
    #[arg(long, requires = "serial")]
    pub baud: Option<u32>,
    /// On exit, write the disturbances and faults injected and the stale or refused commands
    /// seen to this JSON file.
    #[arg(long)]
    pub fault_log: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let mut runtime = args.rt.load()?;
    if let Some(baud) = args.baud {
        if hvs::core::dynamixel::xl430::baud_code(baud).is_none() {
            bail!("--baud {baud}: not a rate of the XL430 (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000, 4500000)");
        }
        runtime.rt.dynamixel.baud = baud;
    }
    let log = args.fault_log.as_deref();
    match args.serial {
        None => hvs::runtime::plant::plant(&runtime, None, log)?,
        Some(device) => hvs::runtime::servo_plant::plant_serial(
            &runtime,
            device.as_deref(),
            args.faults,
            None,
            log,
        )?,
    };
    Ok(())
}
