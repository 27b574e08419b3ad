//! `fetalfarm backup`: an online copy of a job store, checked.

use std::path::PathBuf;

use fetalfarm_coordinator::farm::backup::backup;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The job store to copy; its coordinator may be running.
    #[arg(long, value_name = "PATH")]
    db: PathBuf,
    /// The copy: a new file (restore it by copying it over the store while no coordinator
    /// runs, docs/OPERATIONS.md).
    #[arg(long, value_name = "FILE")]
    to: PathBuf,
    /// Replace FILE if it is there and is itself a fetalfarm store (an earlier backup); any
    /// other file is never replaced.
    #[arg(long)]
    replace: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let b = backup(&a.db, &a.to, a.replace)?;
    println!(
        "backed up {} to {}: {} jobs, {} bytes, integrity check ok ({:.2} s)",
        a.db.display(),
        b.path.display(),
        b.jobs,
        b.bytes,
        b.seconds
    );
    Ok(())
}
