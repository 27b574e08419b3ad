//! Subcommands of `fetalfarm`.

mod backup;
mod bench;
mod design;
mod farm;
mod health;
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
    /// Calibrates the model on this machine (in-process coordinator and local threads) and
    /// writes a report.
    Run(run::Args),
    /// Serves a coordinator for workers and clients.
    Serve(farm::ServeArgs),
    /// Submits a job to a coordinator.
    Submit(farm::SubmitArgs),
    /// Follows a job with progress bars until it ends.
    Watch(farm::JobIdArgs),
    /// Fetches a job's results and writes the report files.
    Results(farm::ResultsArgs),
    /// Cancels a job.
    Cancel(farm::JobIdArgs),
    /// Deletes a job that is not queued or running (cancel it first), with everything the
    /// coordinator stored for it.
    Delete(farm::JobIdArgs),
    /// Lists the jobs the caller may see (an admin: every job), each with its owner.
    Jobs(farm::JobsArgs),
    /// Checks a coordinator's or worker's gRPC health (exit status 0 when serving).
    Health(health::Args),
    /// Copies a job store to a new file while its coordinator runs, and checks the copy.
    Backup(backup::Args),
    /// Runs the forward model once and writes its tracings, summary and plot.
    Simulate(simulate::Args),
    /// Times forward runs.
    Bench(bench::Args),
    /// Ranks the tracings not observed by how much each would shrink the posterior of the
    /// 12 key parameters: which Doppler site to add next.
    Design(design::Args),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Run(a) => run::run(a),
        Command::Serve(a) => farm::serve(a),
        Command::Submit(a) => farm::submit(a),
        Command::Watch(a) => farm::watch(a),
        Command::Results(a) => farm::results(a),
        Command::Cancel(a) => farm::cancel(a),
        Command::Delete(a) => farm::delete(a),
        Command::Jobs(a) => farm::jobs(a),
        Command::Health(a) => health::run(a),
        Command::Backup(a) => backup::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Design(a) => design::run(a),
    }
}
