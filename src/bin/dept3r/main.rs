//! `dept3r`: the command-line front end. Each subcommand lives in its own file and only parses
//! arguments and calls the library.

use clap::{Parser, Subcommand};

mod eval;
mod synth;

#[derive(Parser)]
#[command(
    name = "dept3r",
    version,
    about = "DePT3R: dense 3D tracking and reconstruction of dynamic scenes"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a synthetic dynamic sequence with exact ground truth.
    Synth(synth::Args),
    /// Evaluate a model: 3D tracking and reconstruction tables (APD, EPE) with baselines.
    Eval(eval::Args),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Synth(a) => synth::run(a),
        Command::Eval(a) => eval::run(a),
    }
}
