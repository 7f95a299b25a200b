//! `adacrop train-source`: supervised training of the keypoint decoder on a labelled source
//! dataset's `train` split, validated on `val` each epoch (see `docs/training.md`).

use std::path::PathBuf;

use adacrop_demo::plots::plot_train_log;
use adacrop_train::SourceTrainConfig;
use adacrop_train::runlog::{RunFolder, TrainLog};
use adacrop_train::source::{SourceOptions, train_source};
use anyhow::Context;

use crate::cmd::args::ConfigEncoderOverride;
use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Labelled source dataset folder (holding dataset.json).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Training config (JSON). Optional with --resume (the run's own config.json is used).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Run folder to create (or to continue with --resume).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Continue an interrupted run from its last completed epoch.
    #[arg(long)]
    pub resume: bool,
    /// Override the config's seed.
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Encoder flags replacing the config's encoder section.
    #[command(flatten)]
    pub encoder: ConfigEncoderOverride,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let run_folder = RunFolder::new(&args.out);
    let mut config = match (&args.config, args.resume) {
        (Some(path), _) => SourceTrainConfig::load(path)?,
        (None, true) => SourceTrainConfig::load(&run_folder.config()).with_context(|| {
            format!(
                "--resume without --config reads {}",
                run_folder.config().display()
            )
        })?,
        (None, false) => {
            anyhow::bail!("--config FILE is required (e.g. configs/train-source.json)")
        }
    };
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    args.encoder.apply(&mut config.encoder)?;
    anyhow::ensure!(
        args.data.is_dir(),
        "--data {}: not a folder",
        args.data.display()
    );
    let bar = Bar::new();
    let options = SourceOptions {
        data_dir: &args.data,
        out: &args.out,
        resume: args.resume,
        progress: &bar,
        stop_after_epochs: None,
    };
    let mut plot_error = None;
    let log = train_source(&config, &options, &mut |run, log| {
        if let Err(e) = plot_train_log(&run.plot(), log) {
            plot_error = Some(anyhow::Error::new(e));
        }
    })?;
    if let Some(e) = plot_error {
        eprintln!("warning: could not draw the loss plot: {e:#}");
    }
    print_summary(&run_folder, &log);
    Ok(())
}

fn print_summary(run: &RunFolder, log: &TrainLog) {
    let epochs = log.epochs.len();
    let seconds: f64 = log.epochs.iter().map(|e| e.seconds).sum();
    println!(
        "trained {epochs} epochs on {} samples ({seconds:.1} s, encoding {:.1} s)",
        log.train_samples, log.cache_seconds
    );
    if let Some(last) = log.epochs.last() {
        println!("last epoch: train loss {:.5}", last.train_loss);
    }
    match (
        log.best_epoch,
        log.epochs.iter().find(|e| Some(e.epoch) == log.best_epoch),
    ) {
        (Some(best), Some(rec)) => match rec.val_l1_px {
            Some([vp, l, r]) => println!(
                "best epoch {best}: val mean L1 VP {vp:.2} px, left {l:.2} px, right {r:.2} px ({} images)",
                log.val_images
            ),
            None => {
                println!("checkpoint from epoch {best} (no labelled `val` images to select by)")
            }
        },
        _ => println!("no checkpoint selected"),
    }
    println!("run folder: {}", run.root.display());
}
