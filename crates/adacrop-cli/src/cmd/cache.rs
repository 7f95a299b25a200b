//! `adacrop cache`: fill a dataset's frozen-encoder feature cache (with a progress bar) and
//! report how many entries were computed vs already present. Also home of the shared
//! `--encoder/--weights/--input-size` arguments ([`EncoderArgs`]).

use std::path::PathBuf;

use adacrop_data::Dataset;
use adacrop_model::backend::default_device;
use adacrop_model::cache::{
    CacheDtype, EnsureOptions, default_cache_root, ensure_dataset_features_with,
};
use adacrop_model::encoder::{EncoderSpec, build_encoder};
use anyhow::{Context, bail};

use crate::progress::Bar;

/// The encoder selection shared by every subcommand that takes `--encoder`
/// (use with `#[command(flatten)]`).
#[derive(Debug, Clone, clap::Args)]
pub struct EncoderArgs {
    /// Frozen encoder: `builtin` (weight-free) or `dinov2-small|base|large|giant[-reg]`.
    #[arg(long, default_value = "builtin")]
    pub encoder: String,
    /// Weight file of a DINOv2 encoder (HF `model.safetensors` or torch-hub `.pth`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Encoder input size `HxW` in pixels, both multiples of 14 (default: the encoder's own).
    #[arg(long, value_name = "HxW")]
    pub input_size: Option<String>,
}

/// Parse `HxW` (e.g. `224x308`) into `(height, width)`, each a positive multiple of 14.
pub fn parse_input_size(text: &str) -> anyhow::Result<(usize, usize)> {
    let parsed = text.split_once(['x', 'X']).and_then(|(h, w)| {
        Some((
            h.trim().parse::<usize>().ok()?,
            w.trim().parse::<usize>().ok()?,
        ))
    });
    let Some((h, w)) = parsed else {
        bail!("invalid --input-size `{text}`: expected HxW in pixels, e.g. 224x308");
    };
    if h == 0 || w == 0 || h % 14 != 0 || w % 14 != 0 {
        bail!(
            "invalid --input-size `{text}`: height and width must be positive multiples of 14 (e.g. 224x308)"
        );
    }
    Ok((h, w))
}

impl EncoderArgs {
    /// The validated encoder spec.
    pub fn spec(&self) -> anyhow::Result<EncoderSpec> {
        let input_size = self
            .input_size
            .as_deref()
            .map(parse_input_size)
            .transpose()?;
        Ok(EncoderSpec {
            name: self.encoder.clone(),
            weights: self.weights.clone(),
            input_size,
        })
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_sizes_parse_and_bad_ones_are_explained() {
        assert_eq!(parse_input_size("224x308").ok(), Some((224, 308)));
        assert_eq!(parse_input_size("14X28").ok(), Some((14, 28)));
        for bad in ["224", "224x", "ax308", "225x308", "0x14"] {
            let err = parse_input_size(bad)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(
                err.contains("--input-size") && err.contains(bad),
                "{bad}: {err}"
            );
        }
    }
}
