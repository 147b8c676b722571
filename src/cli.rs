//! The command line: clap subcommands that call into the library.

use clap::{Parser, Subcommand};

/// texpro-flow: text-guided PBR texturing as a cached workflow.
#[derive(Debug, Parser)]
#[command(name = "texpro-flow", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print every stage kind with its params.
    Stages,
}

/// Runs the parsed command line; returns the process exit code.
pub fn run(cli: Cli) -> anyhow::Result<i32> {
    match cli.command {
        Command::Stages => Ok(0),
    }
}
