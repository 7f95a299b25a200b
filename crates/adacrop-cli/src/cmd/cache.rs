//! `adacrop cache`: fill a dataset's frozen-encoder feature cache (with a progress bar) and
//! report how many entries were computed vs already present.

use std::path::PathBuf;

use adacrop_data::Dataset;
use adacrop_model::backend::default_device;
use adacrop_model::cache::{
    CacheDtype, EnsureOptions, default_cache_root, ensure_dataset_features_with,
};
use adacrop_model::encoder::build_encoder;
use anyhow::{Context, bail};

use crate::cmd::args::EncoderArgs;
use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset folder (holding `dataset.json`).
    #[arg(long)]
    pub data: PathBuf,
    /// The encoder.
    #[command(flatten)]
    pub encoder: EncoderArgs,
    /// Do not cache the features of horizontally flipped images (flip augmentation needs them).
    #[arg(long)]
    pub no_flip: bool,
    /// Cache root (default: `$ADACROP_CACHE_DIR` if set, else `<data>/.adacrop-cache`, the
    /// folder `train-source`, `adapt`, `eval` and `predict` read and fill).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Store f32 instead of f16.
    #[arg(long)]
    pub f32: bool,
    /// Images per encoder call (and per cache shard).
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let spec = args.encoder.spec()?;
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let dataset = Dataset::load(&args.data)
        .with_context(|| format!("reading dataset {}", args.data.display()))?;
    let device = default_device();
    let encoder = build_encoder(&spec, &device).context("building the encoder")?;
    let options = EnsureOptions {
        root: Some(
            args.cache_dir
                .clone()
                .unwrap_or_else(|| default_cache_root(&args.data)),
        ),
        dtype: if args.f32 {
            CacheDtype::F32
        } else {
            CacheDtype::F16
        },
        flips: !args.no_flip,
        batch: args.batch,
    };
    let bar = Bar::new();
    let result = ensure_dataset_features_with(
        &args.data,
        &dataset.frames,
        encoder.as_ref(),
        &options,
        &bar,
    )
    .context("filling the feature cache")?;
    println!(
        "computed {} entries, {} already present ({} frames, encoder {}, {}) in {}",
        result.computed,
        result.present,
        dataset.frames.len(),
        encoder.id().slug(),
        options.dtype.as_str(),
        result.cache.dir().display()
    );
    Ok(())
}
