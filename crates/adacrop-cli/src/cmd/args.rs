//! Arguments shared by several subcommands: the encoder selection (`--encoder`, `--weights`,
//! `--input-size`) as a choice with a default ([`EncoderArgs`]) or as an override of a
//! checkpoint's encoder ([`EncoderOverride`]), the `HxW` input-size parser, and the dataset split
//! ([`SplitChoice`]).

use std::path::PathBuf;

use adacrop_data::Split;
use adacrop_model::encoder::{EncoderSpec, PATCH};
use anyhow::bail;

/// The encoder selection of a subcommand that builds an encoder itself (`cache`); use with
/// `#[command(flatten)]`.
#[derive(Debug, Clone, clap::Args)]
pub struct EncoderArgs {
    /// Frozen encoder: `builtin` (weight-free), `dinov2-small|base|large|giant[-reg]`, or `dinov2`
    /// (any DINOv2-family checkpoint).
    #[arg(long, default_value = "builtin")]
    pub encoder: String,
    /// Weight file of a DINOv2 encoder (HF `model.safetensors` or torch-hub `.pth`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Encoder input size `HxW` in pixels, both multiples of the patch size 14 (default: the
    /// encoder's own).
    #[arg(long, value_name = "HxW")]
    pub input_size: Option<String>,
}

impl EncoderArgs {
    /// The validated encoder spec.
    pub fn spec(&self) -> anyhow::Result<EncoderSpec> {
        Ok(EncoderSpec {
            name: self.encoder.clone(),
            weights: self.weights.clone(),
            input_size: parse_optional_input_size(self.input_size.as_deref())?,
        })
    }
}

/// The optional encoder override of a subcommand that reads a checkpoint (`eval`, `predict`):
/// when given it must be the checkpoint's encoder (a different one is refused).
#[derive(Debug, Clone, clap::Args)]
pub struct EncoderOverride {
    /// Encoder name (`builtin`, `dinov2-small`, ...); default: the checkpoint's.
    #[arg(long, value_name = "NAME")]
    pub encoder: Option<String>,
    /// Encoder weights (DINOv2).
    #[arg(long, value_name = "PATH", requires = "encoder")]
    pub weights: Option<PathBuf>,
    /// Encoder input size `HxW` in pixels, both multiples of the patch size 14.
    #[arg(long, value_name = "HxW", requires = "encoder")]
    pub input_size: Option<String>,
}

impl EncoderOverride {
    /// The encoder spec these flags name, if any.
    pub fn spec(&self) -> anyhow::Result<Option<EncoderSpec>> {
        let Some(name) = &self.encoder else {
            return Ok(None);
        };
        Ok(Some(EncoderSpec {
            name: name.clone(),
            weights: self.weights.clone(),
            input_size: parse_optional_input_size(self.input_size.as_deref())?,
        }))
    }
}

/// Encoder flags that replace a training config's `encoder` section (`train-source`); use with
/// `#[command(flatten)]`.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigEncoderOverride {
    /// Frozen encoder, replacing the config's `encoder.name` and `encoder.weights`: `builtin`,
    /// `dinov2-small|base|large|giant[-reg]`, or `dinov2` (any DINOv2-family checkpoint).
    #[arg(long, value_name = "NAME")]
    pub encoder: Option<String>,
    /// Weight file of a DINOv2 --encoder (HF `model.safetensors` or torch-hub `.pth`).
    #[arg(long, value_name = "PATH", requires = "encoder")]
    pub weights: Option<PathBuf>,
    /// Encoder input size `HxW` in pixels, both multiples of the patch size 14, replacing the
    /// config's `encoder.input_size`.
    #[arg(long, value_name = "HxW")]
    pub input_size: Option<String>,
}

impl ConfigEncoderOverride {
    /// Apply the given flags to a config's encoder section: `--encoder` replaces the name and
    /// the weights (with `--weights`, or none), `--input-size` the input size.
    pub fn apply(&self, section: &mut adacrop_train::config::EncoderSection) -> anyhow::Result<()> {
        if let Some(name) = &self.encoder {
            section.name = name.clone();
            section.weights = self.weights.clone();
        }
        if let Some((h, w)) = parse_optional_input_size(self.input_size.as_deref())? {
            section.input_size = Some([h, w]);
        }
        Ok(())
    }
}

/// Parse `HxW` (e.g. `224x308`) into `(height, width)`, each a positive multiple of the encoder
/// patch size [`PATCH`].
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
    if h == 0 || w == 0 || !h.is_multiple_of(PATCH) || !w.is_multiple_of(PATCH) {
        bail!(
            "invalid --input-size `{text}`: height and width must be positive multiples of \
             {PATCH} (e.g. 224x308)"
        );
    }
    Ok((h, w))
}

/// [`parse_input_size`] of an optional flag.
pub fn parse_optional_input_size(text: Option<&str>) -> anyhow::Result<Option<(usize, usize)>> {
    text.map(parse_input_size).transpose()
}

/// Which split of a dataset to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SplitChoice {
    /// The `train` split.
    Train,
    /// The `adapt` split (if labelled).
    Adapt,
    /// The `val` split.
    Val,
}

impl SplitChoice {
    /// As the data crate's split.
    pub fn split(self) -> Split {
        match self {
            SplitChoice::Train => Split::Train,
            SplitChoice::Adapt => Split::Adapt,
            SplitChoice::Val => Split::Val,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_sizes_parse_and_bad_ones_are_explained() {
        assert_eq!(parse_input_size("224x308").ok(), Some((224, 308)));
        assert_eq!(parse_input_size("14X28").ok(), Some((PATCH, 2 * PATCH)));
        assert_eq!(parse_input_size(" 56 x 84 ").ok(), Some((56, 84)));
        for bad in ["224", "224x", "ax308", "225x308", "0x14", "-14x14"] {
            let err = parse_input_size(bad)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(
                err.contains("--input-size") && err.contains(bad),
                "{bad}: {err}"
            );
        }
        let err = parse_input_size("100x100")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains(&format!("multiples of {PATCH}")), "{err}");
        assert_eq!(parse_optional_input_size(None).ok(), Some(None));
    }

    #[test]
    fn an_override_without_encoder_is_none_and_with_one_is_validated() {
        let none = EncoderOverride {
            encoder: None,
            weights: None,
            input_size: None,
        };
        assert!(matches!(none.spec(), Ok(None)));
        let bad = EncoderOverride {
            encoder: Some("builtin".into()),
            weights: None,
            input_size: Some("70x99".into()),
        };
        assert!(bad.spec().is_err(), "a size off the patch grid is refused");
        let good = EncoderArgs {
            encoder: "builtin".into(),
            weights: None,
            input_size: Some("70x98".into()),
        };
        assert_eq!(good.spec().ok().and_then(|s| s.input_size), Some((70, 98)));
    }
}
