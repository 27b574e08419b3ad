//! Subcommands of `fetalfarm`.

mod bench;
mod run;
mod simulate;

use clap::{Parser, Subcommand};

/// Calibrates a lumped model of the human fetal circulation, and runs it across machines.
#[derive(Debug, Parser)]
#[command(name = "fetalfarm", version, about, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Calibrates the model on this machine (in-process, local threads) and writes a report.
    Run(run::Args),
    /// Runs the forward model once and writes its tracings, summary and plot.
    Simulate(simulate::Args),
    /// Times forward runs.
    Bench(bench::Args),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Run(a) => run::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Bench(a) => bench::run(a),
    }
}
