//! `adacrop demo`: the main job end to end — synthesise the early-corn source field and the
//! three target fields, train the source model, evaluate, adapt to every target (`geometric`,
//! `entropy`, `oracle`), evaluate again, and write `report.md`, `report.json`, `figure.png` and
//! the plots into one folder (see `docs/reproduce.md`). The pipeline is the `adacrop-demo`
//! crate; this module picks the preset, prepares the folder and prints the phases and the
//! summary.

use std::path::PathBuf;

use adacrop_demo::{Phase, Plan, Preset};
use anyhow::Context;

use crate::cmd::args::ConfigEncoderOverride;
use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A smaller run for a first look (under 3 minutes on 2 cores).
    #[arg(long, conflicts_with = "full")]
    pub quick: bool,
    /// Paper-scale sets: 1000 source frames, 300 adaptation pairs and 50 labelled val images per
    /// target, 30 source epochs.
    #[arg(long)]
    pub full: bool,
    /// Output folder. An earlier demo's outputs there are replaced; any other non-empty folder
    /// is refused.
    #[arg(long, value_name = "DIR", default_value = "runs/demo")]
    pub out: PathBuf,
    /// Seed of every dataset, of training and of adaptation.
    #[arg(long, value_name = "S", default_value_t = 1)]
    pub seed: u64,
    /// Encoder flags (default: the built-in encoder at 112x154). With a DINOv2 checkpoint,
    /// e.g. `--encoder dinov2-small --weights model.safetensors --input-size 224x308`, the
    /// whole demo runs on its features (see docs/dinov2.md for the expected time).
    #[command(flatten)]
    pub encoder: ConfigEncoderOverride,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let preset = match (args.quick, args.full) {
        (true, _) => Preset::Quick,
        (_, true) => Preset::Full,
        _ => Preset::Default,
    };
    let mut plan = Plan::new(preset, args.seed);
    args.encoder.apply(&mut plan.encoder)?;
    adacrop_demo::check_plan(&plan)?;
    let folder = adacrop_demo::prepare_folder(&args.out)
        .with_context(|| format!("--out {}", args.out.display()))?;
    eprintln!(
        "adacrop demo ({} preset, seed {}) into {}",
        preset.name(),
        args.seed,
        args.out.display()
    );
    let bar = Bar::new();
    let report = adacrop_demo::run_demo(&plan, &folder, &bar, &mut print_phase)?;
    println!("{}", adacrop_demo::report::summary_table(&report));
    println!(
        "wrote {}, {} and {}",
        folder.report_md().display(),
        folder.report_json().display(),
        folder.figure().display()
    );
    Ok(())
}

/// `[3/12] train-source on early-corn (16 epochs)` when a phase starts, `done in 151.4 s` when
/// it ends (on stderr, beside the progress bars).
fn print_phase(phase: Phase<'_>) {
    match phase {
        Phase::Started { step, steps, name } => eprintln!("[{step}/{steps}] {name}"),
        Phase::Finished { seconds, .. } => eprintln!("      done in {seconds:.1} s"),
    }
}
