//! `hvs infer --method ibvs|dlbvs`: one estimator process.

use std::path::PathBuf;

use anyhow::{bail, Result};

use super::runtime_args::RuntimeArgs;
use hvs::config::Method;
use hvs::core::hybrid::MethodId;

/// Runtime process: one estimator on every new frame (read in place), estimates out.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub rt: RuntimeArgs,
    /// ibvs or dlbvs.
    #[arg(long)]
    pub method: Method,
    /// On exit, write the faults injected and the frames refused to this JSON file.
    #[arg(long)]
    pub fault_log: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let runtime = args.rt.load()?;
    let id = match args.method {
        Method::Ibvs => MethodId::Ibvs,
        Method::Dlbvs => MethodId::Dlbvs,
        Method::Hvs => bail!("--method: infer runs one estimator (ibvs or dlbvs)"),
    };
    hvs::runtime::infer::infer(&runtime, id, None, args.fault_log.as_deref())?;
    Ok(())
}
