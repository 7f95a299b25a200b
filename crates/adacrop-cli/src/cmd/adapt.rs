//! `adacrop adapt`: two-stage self-supervised adaptation of a source checkpoint to an unlabelled
//! stereo target (stereo VP loss, then geometric-prior pseudo-labels), with the `entropy`,
//! `none` and `oracle` baselines (see `docs/adaptation.md`).

use std::path::PathBuf;

use adacrop_demo::plots::plot_adapt_report;
use adacrop_train::adapt::{AdaptConfig, AdaptOptions, AdaptReport, AdaptRun, Method, adapt};
use anyhow::Context;

use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Source checkpoint (a checkpoint folder, or a train-source run folder). Never modified.
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// Target dataset folder; only its `adapt` split is used (images, IMU roll, rig).
    #[arg(long, value_name = "DIR")]
    pub target: PathBuf,
    /// Adaptation config (JSON, e.g. configs/adapt.json). Optional with --resume; defaults
    /// otherwise.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Run folder to create (or to continue with --resume).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// `geometric` (the paper), `entropy`, `none` or `oracle` (overrides the config's method).
    #[arg(long, value_name = "METHOD")]
    pub method: Option<String>,
    /// Labelled dataset whose `val` split is evaluated before, after stage 1 and after each
    /// stage-2 iteration (writes table.md).
    #[arg(long, value_name = "DIR")]
    pub eval: Option<PathBuf>,
    /// Continue an interrupted run from its last completed step.
    #[arg(long)]
    pub resume: bool,
    /// Diagnostics: log each iteration's pseudo-label error against the adapt split's labels
    /// (read for logging only, never for selection or training).
    #[arg(long)]
    pub diagnose_pseudo_labels: bool,
    /// Override the config's seed.
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Stop after this many completed steps (stage 1 = 1, iteration k = 1 + k), leaving a
    /// resumable run (for testing resume).
    #[arg(long, value_name = "N", hide = true)]
    pub stop_after_steps: Option<usize>,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let run_folder = AdaptRun::new(&args.out);
    let mut config = match (&args.config, args.resume) {
        (Some(path), _) => AdaptConfig::load(path)?,
        (None, true) => AdaptConfig::load(&run_folder.config()).with_context(|| {
            format!(
                "--resume without --config reads {}",
                run_folder.config().display()
            )
        })?,
        (None, false) => AdaptConfig::default(),
    };
    if let Some(name) = &args.method {
        config.method = Method::parse(name).with_context(|| {
            format!("--method {name}: expected geometric, entropy, none or oracle")
        })?;
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    anyhow::ensure!(
        args.target.is_dir(),
        "--target {}: not a folder",
        args.target.display()
    );
    let bar = Bar::new();
    let options = AdaptOptions {
        checkpoint: &args.checkpoint,
        target: &args.target,
        out: &args.out,
        eval: args.eval.as_deref(),
        resume: args.resume,
        diagnose_labels: args.diagnose_pseudo_labels,
        progress: &bar,
        stop_after_steps: args.stop_after_steps,
    };
    let mut plot_error = None;
    let report = adapt(&config, &options, &mut |run, report| {
        if let Err(e) = plot_adapt_report(run, report) {
            plot_error = Some(anyhow::Error::new(e));
        }
    })?;
    if let Err(e) = plot_adapt_report(&run_folder, &report) {
        plot_error = Some(anyhow::Error::new(e));
    }
    if let Some(e) = plot_error {
        eprintln!("warning: could not draw the plots: {e:#}");
    }
    print_summary(&run_folder, &report);
    Ok(())
}

fn print_summary(run: &AdaptRun, report: &AdaptReport) {
    println!(
        "method {} on {} pairs of {}{}",
        report.method,
        report.pairs,
        report.target,
        if report.stereo { "" } else { " (monocular)" }
    );
    if let Some(g) = &report.gate {
        println!(
            "gate: {:.1} % of {} pairs with VP disparity > {} px (mean {:.1} px) -> {}",
            100.0 * g.fraction,
            g.pairs,
            g.threshold_px,
            g.mean_disparity_px,
            if g.adapt {
                "adapt the VP"
            } else {
                "VP already consistent"
            }
        );
    }
    if let Some(s1) = &report.stage1 {
        match (s1.steps.first(), s1.steps.last(), &s1.after) {
            (Some(a), Some(b), Some(after)) => println!(
                "stage 1: {} steps, batch disparity {:.1} -> {:.1} px; after: {:.1} % of pairs over threshold",
                s1.steps.len(),
                a.disparity_px,
                b.disparity_px,
                100.0 * after.fraction
            ),
            _ => println!("stage 1: {}", s1.status),
        }
    }
    for it in &report.iterations {
        let c = &it.counts;
        println!(
            "iteration {}: {} images labelled, {} intercept labels (left {}, right {}; pairs: both {}, left only {}, right only {}, transferred {}; {} images with one intercept), {} pairs rejected {:?}, loss {:.4}",
            it.iteration,
            c.images,
            c.intercepts,
            c.left_intercepts,
            c.right_intercepts,
            c.both,
            c.left_only,
            c.right_only,
            c.transferred,
            c.partial,
            c.rejected,
            c.rejections,
            it.loss.last().copied().unwrap_or(f64::NAN)
        );
    }
    for note in &report.notes {
        println!("note: {note}");
    }
    for p in &report.eval {
        println!(
            "eval {:>12}: mean L1 VP {:.2} px, left {:.2} px, right {:.2} px",
            p.after, p.mean_l1_px[0], p.mean_l1_px[1], p.mean_l1_px[2]
        );
    }
    if let Some(k) = &report.kept {
        println!("checkpoint/ holds the weights after: {}", k.step);
    }
    println!("run folder: {}", run.root.display());
}
