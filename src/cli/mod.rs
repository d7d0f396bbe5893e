//! The subcommands of the `hvs` binary.

pub mod bench;
