//! The arguments every runtime process and `hvs run` share: which rt.toml, and which instance.

use std::path::PathBuf;

use anyhow::{bail, Result};

/// The runtime processes' common arguments: which rt.toml, and which instance of it.
#[derive(clap::Args, Debug)]
pub struct RuntimeArgs {
    #[arg(long, default_value = "rt-config/rt.toml")]
    pub config: PathBuf,
    /// Override the instance name of rt.toml (the prefix of its shared-memory services).
    #[arg(long)]
    pub instance: Option<String>,
}

impl RuntimeArgs {
    pub fn load(self) -> Result<hvs::runtime::RuntimeSetup> {
        let mut runtime = hvs::runtime::RuntimeSetup::load(&self.config)?;
        if let Some(name) = self.instance {
            if !hvs::config::valid_name(&name) {
                bail!("--instance {name:?}: use [A-Za-z0-9_-]");
            }
            runtime.rt.instance = name;
        }
        Ok(runtime)
    }
}
