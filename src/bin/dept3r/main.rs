//! `dept3r`: the command-line front end. Each subcommand lives in its own file and only parses
//! arguments and calls the library.

mod bag;
mod bench;
mod eval;
mod infer;
#[cfg(feature = "ipc")]
mod listen;
mod odometry;
mod replay;
mod signals;
mod synth;
#[cfg(feature = "train")]
mod train;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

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

// Parsed once per process, so the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Run the network once on a set of frames (safetensors or an image folder).
    Infer(infer::Args),
    /// Time one forward pass and report peak memory (docs/performance.md).
    Bench(bench::Args),
    /// Run the pipeline over a ROS 2 MCAP bag and write the outputs to a new bag.
    Replay(replay::Args),
    /// The chained odometry of a synthetic bag against its /ground_truth/tf (ATE).
    Odometry(odometry::Args),
    /// Bag tools: `bag recover` salvages the partial file of a killed replay.
    Bag(bag::Args),
    /// Render a synthetic dynamic sequence with exact ground truth.
    Synth(synth::Args),
    /// Evaluate a model: 3D tracking and reconstruction tables (APD, EPE) with baselines.
    Eval(eval::Args),
    #[cfg(feature = "ipc")]
    /// Subscribe to a zero-copy output (iceoryx2) and print one line per sample.
    Listen(listen::Args),
    #[cfg(feature = "train")]
    /// Train on synthetic scenes (the paper's two phases and losses).
    ///
    /// SIGINT (Ctrl-C) or SIGTERM stops the run after the step in progress: the weights, the
    /// loss plot and the checkpoint are written for the step reached, and `--resume` continues
    /// from it. A second signal exits at once, keeping the last periodic checkpoint.
    Train(train::Args),
}

fn main() -> anyhow::Result<()> {
    dept3r::model::tune_allocator();
    dept3r::model::pin_thread_count();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    // The matches stay around for what a command needs to know beyond the values: which flags
    // were given (`train --resume` takes the rest from the checkpoint).
    let matches = Cli::command().get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    match cli.command {
        Command::Infer(a) => infer::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Replay(args) => replay::run(args),
        Command::Odometry(a) => odometry::run(a),
        Command::Bag(a) => bag::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Eval(a) => eval::run(a),
        #[cfg(feature = "ipc")]
        Command::Listen(a) => listen::run(a),
        #[cfg(feature = "train")]
        Command::Train(a) => {
            // Still on the only thread, before the first candle op.
            dept3r::model::shorten_candle_spin_for_training();
            let given = |id: &str| {
                matches.subcommand_matches("train").is_some_and(|m| {
                    m.value_source(id) == Some(clap::parser::ValueSource::CommandLine)
                })
            };
            train::run(a, &given)
        }
    }
}
