//! The `adacrop` command-line tool: parse and validate arguments, then call the libraries.

mod cmd;
mod progress;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// mimalloc instead of glibc's malloc: training allocates and frees the same 10-35 MB buffers
/// every step, which glibc gave back to the OS and faulted in again (11-15 % of the decoder's
/// training step at batch 16; docs/model.md, "Decoder speed").
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Self-supervised adaptation of under-canopy crop-row keypoint perception (AdaCropFollow).
#[derive(Debug, Parser)]
#[command(name = "adacrop", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the geometric prior (canonical intercept ranges, base width, disparity) of a rig.
    Prior(cmd::prior::Args),
    /// Render a synthetic stereo under-canopy field dataset with exact labels.
    Synth(cmd::synth::Args),
    /// Draw labelled keypoints and row lines on dataset images, plus a contact sheet.
    Show(cmd::show::Args),
    /// Fill the frozen-encoder feature cache of a dataset
    ///
    /// train-source, adapt, eval and predict fill what they need themselves (f16, with the
    /// flipped images, at their encoder's input size: 112x154 in the shipped configs); pass
    /// that --input-size here to pre-fill their entries. Set ADACROP_CACHE_DIR to keep every
    /// dataset's cache in one folder, e.g. for datasets on read-only storage.
    Cache(cmd::cache::Args),
    /// Print per-module parameter counts and what each training phase updates.
    Inspect(cmd::inspect::Args),
    /// Train the keypoint decoder on a labelled source dataset.
    TrainSource(cmd::train_source::Args),
    /// Evaluate a checkpoint on a labelled split (mean L1 per keypoint, median, PCK).
    Eval(cmd::eval::Args),
    /// Predict keypoints, confidences, heading and lateral offset for a dataset or images.
    Predict(cmd::predict::Args),
    /// Adapt a source checkpoint to an unlabelled stereo target (two-stage AdaCropFollow).
    Adapt(cmd::adapt::Args),
    /// Follow a drive frame by frame while adapting online in the background (swaps only on
    /// better label-free evidence).
    Follow(cmd::follow::Args),
    /// The main job end to end: synthesise source and target fields, train, adapt, evaluate, report.
    Demo(cmd::demo::Args),
    /// Import a robot recording (a ROS 2 or ROS 1 bag) as an unlabelled stereo dataset.
    Import(cmd::import::Args),
    /// Crop-row labels to and from annotation tools (CVAT, Label Studio).
    Labels(cmd::labels::Args),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Prior(args) => cmd::prior::run(args),
        Command::Synth(args) => cmd::synth::run(args),
        Command::Show(args) => cmd::show::run(args),
        Command::Cache(args) => cmd::cache::run(args),
        Command::Inspect(args) => cmd::inspect::run(args),
        Command::TrainSource(args) => cmd::train_source::run(args),
        Command::Eval(args) => cmd::eval::run(args),
        Command::Predict(args) => cmd::predict::run(args),
        Command::Adapt(args) => cmd::adapt::run(args),
        Command::Follow(args) => cmd::follow::run(args),
        Command::Demo(args) => cmd::demo::run(args),
        Command::Import(args) => cmd::import::run(args),
        Command::Labels(args) => cmd::labels::run(args),
    }
}

/// The error and its causes, `: `-joined, leaving out a cause whose text the message already
/// holds (library errors such as `DataError::Io` put their cause in their own message too).
fn error_chain(err: &anyhow::Error) -> String {
    let mut text = err.to_string();
    for cause in err.chain().skip(1) {
        let cause = cause.to_string();
        if !text.contains(&cause) {
            text.push_str(": ");
            text.push_str(&cause);
        }
    }
    text
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {}", error_chain(&err));
            ExitCode::FAILURE
        }
    }
}
