//! `dept3r bag recover PARTIAL --out OUT`: argument parsing only; the work is
//! `dept3r::bag::recover`.

use anyhow::Context;
use dept3r::bag::{recover, DEFAULT_RECORD_LENGTH_LIMIT};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub command: BagCommand,
}

#[derive(clap::Subcommand, Debug)]
pub enum BagCommand {
    /// Salvage a damaged or unfinished bag into a complete one.
    #[command(long_about = RECOVER_ABOUT)]
    Recover(RecoverArgs),
}

const RECOVER_ABOUT: &str = "\
Salvage a damaged or unfinished bag into a complete one.

A `dept3r replay` writes its output as `.NAME.partial-PID` beside the requested name and renames \
it when complete; it ends a chunk after every window, so a replay killed with SIGKILL (or a \
crash, or power loss) leaves a partial file holding every window but the last (a rosbag2 \
directory output leaves the partial directory `.NAME.partial-PID/` holding it; give either). \
`bag recover` \
reads such a file (or any cut or damaged MCAP file) up to its last complete chunk, skipping \
chunks whose CRC or compression is bad, and writes every readable message, with its channel, \
schema, times and sequence number, to a new bag with a summary and footer, which the mcap \
and rosbags readers and `dept3r replay` read normally. The input is not changed.

Run it before the next replay to the same output: a new replay removes the partial files of \
dead replays of that output.

Example: dept3r bag recover out/.run.mcap.partial-4242 --out out/run-recovered.mcap";

#[derive(clap::Args, Debug)]
pub struct RecoverArgs {
    /// The damaged or partial bag (e.g. `.NAME.partial-PID`), or a directory holding it.
    pub input: PathBuf,
    /// The complete bag to write (a new path or a regular file).
    #[arg(long)]
    pub out: PathBuf,
    /// Largest input MCAP record in MiB (protects against corrupt length fields).
    #[arg(long, default_value_t = DEFAULT_RECORD_LENGTH_LIMIT >> 20)]
    pub record_limit_mib: usize,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        BagCommand::Recover(a) => {
            let s = recover(&a.input, &a.out, a.record_limit_mib.max(1) << 20)
                .with_context(|| format!("cannot recover {}", a.input.display()))?;
            eprint!("{s}");
            Ok(())
        }
    }
}
