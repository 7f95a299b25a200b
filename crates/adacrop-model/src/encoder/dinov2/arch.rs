//! The DINOv2 architecture description: read from an HF `config.json` when one is given,
//! otherwise inferred from the checkpoint's tensor shapes, and cross-checked against them.

use serde::{Deserialize, Serialize};

use super::Dinov2Error;
use super::interp::PosEmbedInterpolation;

/// The feed-forward block of each transformer layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MlpKind {
    /// `fc2(gelu(fc1(x)))` with the exact (erf) GELU: small, base, large.
    Gelu,
    /// `w3(silu(x1) * x2)` with `[x1, x2] = w12(x)`: the giant variant (`use_swiglu_ffn`).
    SwiGlu,
}

/// Everything the forward pass needs to know about a DINOv2 checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dinov2Arch {
    /// Token width D (384 small, 768 base, 1024 large, 1536 giant).
    pub dim: usize,
    /// Number of transformer blocks.
    pub depth: usize,
    /// Attention heads (head width `dim / heads`).
    pub heads: usize,
    /// Hidden width of the MLP (for SwiGLU: the width after the gate, i.e. half of `w12`'s rows).
    pub mlp_hidden: usize,
    /// Feed-forward kind.
    pub mlp: MlpKind,
    /// Register tokens (0 for the plain models, 4 for the `-reg` ones).
    pub registers: usize,
    /// Patch size in pixels (14).
    pub patch: usize,
    /// Side of the square trained position-embedding grid (37 for the 518x518 checkpoints).
    pub pos_grid: usize,
    /// Whether blocks scale their residual branches (LayerScale `ls1`/`ls2`).
    pub layer_scale: bool,
    /// Whether the qkv projection has a bias.
    pub qkv_bias: bool,
    /// LayerNorm epsilon (1e-6 in every DINOv2 checkpoint).
    pub layer_norm_eps: f64,
    /// How position embeddings are resampled to other input sizes.
    pub interpolation: PosEmbedInterpolation,
    /// The configured input size `(height, width)` (HF `image_size`, 518x518 for the real
    /// checkpoints), used when no input size is asked for.
    pub image_size: (usize, usize),
}

impl Dinov2Arch {
    /// Everything of the architecture that can change the network's output, as one line:
    /// hashed into the encoder id together with the weight file (so that, e.g., another head
    /// count in `config.json`, which the weight shapes cannot tell, is another id).
    pub fn fingerprint(&self) -> String {
        format!(
            "dim={} depth={} heads={} mlp_hidden={} mlp={:?} registers={} patch={} pos_grid={} \
             layer_scale={} qkv_bias={} layer_norm_eps={:e} interpolation={:?}",
            self.dim,
            self.depth,
            self.heads,
            self.mlp_hidden,
            self.mlp,
            self.registers,
            self.patch,
            self.pos_grid,
            self.layer_scale,
            self.qkv_bias,
            self.layer_norm_eps,
            self.interpolation
        )
    }

    /// The usual name of a checkpoint with this architecture (`dinov2-small-reg`, ...), or
    /// `dinov2-d{dim}` for a non-standard width.
    pub fn family_name(&self) -> String {
        let base = match self.dim {
            384 => "dinov2-small".to_string(),
            768 => "dinov2-base".to_string(),
            1024 => "dinov2-large".to_string(),
            1536 => "dinov2-giant".to_string(),
            d => format!("dinov2-d{d}"),
        };
        if self.registers > 0 {
            format!("{base}-reg")
        } else {
            base
        }
    }
}

/// Width of the standard DINOv2 size names (`dinov2-small` -> 384, ...).
pub(crate) fn width_of_size_name(base: &str) -> Option<usize> {
    match base {
        "dinov2-small" => Some(384),
        "dinov2-base" => Some(768),
        "dinov2-large" => Some(1024),
        "dinov2-giant" => Some(1536),
        _ => None,
    }
}

/// Heads for a width without a config: the standard table (384 -> 6, 768 -> 12, 1024 -> 16,
/// 1536 -> 24), which is head width 64 throughout, so other multiples of 64 get `dim / 64`.
pub(crate) fn default_heads(dim: usize) -> Option<usize> {
    match dim {
        384 => Some(6),
        768 => Some(12),
        1024 => Some(16),
        1536 => Some(24),
        d if d > 0 && d % 64 == 0 => Some(d / 64),
        _ => None,
    }
}

/// An `int` or `[h, w]` field of an HF config (`image_size`, `patch_size`).
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(untagged)]
pub(crate) enum IntOrPair {
    /// Square.
    One(usize),
    /// `[height, width]`.
    Pair([usize; 2]),
}

impl IntOrPair {
    fn pair(self) -> (usize, usize) {
        match self {
            IntOrPair::One(v) => (v, v),
            IntOrPair::Pair([h, w]) => (h, w),
        }
    }
}

/// The fields of an HF `Dinov2Config` / `Dinov2WithRegistersConfig` that matter here (others
/// are ignored). `interpolate_antialias` / `interpolate_offset` are not HF fields: they are the
/// original DINOv2 code's names, accepted as overrides.
#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct HfConfig {
    pub model_type: Option<String>,
    pub hidden_size: Option<usize>,
    pub num_hidden_layers: Option<usize>,
    pub num_attention_heads: Option<usize>,
    pub mlp_ratio: Option<f64>,
    pub image_size: Option<IntOrPair>,
    pub patch_size: Option<IntOrPair>,
    pub num_channels: Option<usize>,
    pub layer_norm_eps: Option<f64>,
    pub qkv_bias: Option<bool>,
    pub use_swiglu_ffn: Option<bool>,
    pub num_register_tokens: Option<usize>,
    pub hidden_act: Option<String>,
    pub interpolate_antialias: Option<bool>,
    pub interpolate_offset: Option<f64>,
}

/// What the tensor shapes say (gathered by the weight reader, format-independent).
#[derive(Debug, Clone, Default)]
pub(crate) struct ShapeFacts {
    /// Width from the CLS token.
    pub dim: usize,
    /// Patch projection `[D, C, p, p]`: (channels, patch).
    pub channels: usize,
    pub patch: usize,
    /// Number of position-embedding tokens (1 + grid^2).
    pub pos_tokens: usize,
    /// Register tokens (0 when absent).
    pub registers: usize,
    /// 1 + the largest block index present.
    pub depth: usize,
    /// MLP kind and hidden width from block 0.
    pub mlp: Option<(MlpKind, usize)>,
    /// Block 0 has LayerScale parameters.
    pub layer_scale: bool,
    /// Block 0 has a qkv bias.
    pub qkv_bias: bool,
}

fn mismatch(field: &'static str, config: impl ToString, weights: impl ToString) -> Dinov2Error {
    Dinov2Error::ConfigMismatch {
        field,
        config: config.to_string(),
        weights: weights.to_string(),
    }
}

fn agree<T: PartialEq + ToString>(
    field: &'static str,
    config: Option<T>,
    weights: T,
) -> Result<T, Dinov2Error> {
    match config {
        Some(c) if c != weights => Err(mismatch(field, c, weights)),
        _ => Ok(weights),
    }
}

/// Resolve the architecture from the shapes, checked against the config where it has a value.
pub(crate) fn resolve(
    config: Option<&HfConfig>,
    facts: &ShapeFacts,
) -> Result<Dinov2Arch, Dinov2Error> {
    let empty = HfConfig::default();
    let cfg = config.unwrap_or(&empty);
    if facts.channels != 3 {
        return Err(Dinov2Error::Unsupported(format!(
            "patch projection takes {} input channels, expected 3 (RGB)",
            facts.channels
        )));
    }
    agree("num_channels", cfg.num_channels, facts.channels)?;
    let dim = agree("hidden_size", cfg.hidden_size, facts.dim)?;
    if let Some(p) = cfg.patch_size.map(IntOrPair::pair)
        && p != (facts.patch, facts.patch)
    {
        return Err(mismatch("patch_size", format!("{p:?}"), facts.patch));
    }
    let patch = facts.patch;
    let grid_tokens = facts.pos_tokens.saturating_sub(1);
    let pos_grid = (grid_tokens as f64).sqrt().round() as usize;
    if pos_grid == 0 || pos_grid * pos_grid != grid_tokens {
        return Err(Dinov2Error::Unsupported(format!(
            "position embeddings hold {} tokens, expected 1 + a square number",
            facts.pos_tokens
        )));
    }
    // The config's depth wins: a checkpoint with fewer blocks then fails with missing keys,
    // one with more with unexpected keys, each named.
    let depth = cfg.num_hidden_layers.unwrap_or(facts.depth);
    let heads = match cfg.num_attention_heads {
        Some(h) => h,
        None => default_heads(dim).ok_or(Dinov2Error::UnknownHeads { dim })?,
    };
    if heads == 0 || dim % heads != 0 {
        return Err(Dinov2Error::Unsupported(format!(
            "width {dim} is not divisible into {heads} heads"
        )));
    }
    // Where the config states a structural fact, it wins over the shapes: the strict key and
    // shape checks then name the offending tensors (more useful than a field mismatch).
    let config_mlp = cfg
        .use_swiglu_ffn
        .map(|s| if s { MlpKind::SwiGlu } else { MlpKind::Gelu });
    let mlp = config_mlp
        .or(facts.mlp.map(|m| m.0))
        .ok_or_else(|| Dinov2Error::Unsupported("block 0 has no MLP weights".into()))?;
    let config_hidden = cfg.mlp_ratio.map(|ratio| {
        let plain = (dim as f64 * ratio) as usize;
        // HF's SwiGLU keeps two thirds of the width, rounded up to a multiple of 8.
        match mlp {
            MlpKind::Gelu => plain,
            MlpKind::SwiGlu => (plain * 2 / 3).div_ceil(8) * 8,
        }
    });
    let shape_hidden = facts.mlp.filter(|m| m.0 == mlp).map(|m| m.1);
    let mlp_hidden = config_hidden.or(shape_hidden).ok_or_else(|| {
        Dinov2Error::Unsupported("cannot tell the MLP width (no mlp_ratio, no MLP weights)".into())
    })?;
    let registers = cfg.num_register_tokens.unwrap_or(facts.registers);
    let qkv_bias = cfg.qkv_bias.unwrap_or(facts.qkv_bias);
    // HF's SwiGLU ignores hidden_act (always SiLU); the GELU MLP supports the exact GELU only.
    match cfg.hidden_act.as_deref() {
        Some(other) if other != "gelu" && mlp == MlpKind::Gelu => {
            return Err(Dinov2Error::Unsupported(format!(
                "hidden_act `{other}` (only `gelu`)"
            )));
        }
        _ => {}
    }
    let with_registers =
        registers > 0 || cfg.model_type.as_deref() == Some("dinov2_with_registers");
    let interpolation = PosEmbedInterpolation {
        antialias: cfg.interpolate_antialias.unwrap_or(with_registers),
        offset: cfg.interpolate_offset.unwrap_or(0.0),
    };
    let image_size = cfg
        .image_size
        .map(IntOrPair::pair)
        .unwrap_or((pos_grid * patch, pos_grid * patch));
    Ok(Dinov2Arch {
        dim,
        depth,
        heads,
        mlp_hidden,
        mlp,
        registers,
        patch,
        pos_grid,
        layer_scale: facts.layer_scale,
        qkv_bias,
        layer_norm_eps: cfg.layer_norm_eps.unwrap_or(1e-6),
        interpolation,
        image_size,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_facts() -> ShapeFacts {
        ShapeFacts {
            dim: 384,
            channels: 3,
            patch: 14,
            pos_tokens: 1 + 37 * 37,
            registers: 0,
            depth: 12,
            mlp: Some((MlpKind::Gelu, 1536)),
            layer_scale: true,
            qkv_bias: true,
        }
    }

    #[test]
    fn infers_vit_small_without_config() -> Result<(), Dinov2Error> {
        let arch = resolve(None, &small_facts())?;
        assert_eq!(
            (arch.heads, arch.pos_grid, arch.image_size),
            (6, 37, (518, 518))
        );
        assert_eq!(arch.family_name(), "dinov2-small");
        assert!(!arch.interpolation.antialias);
        assert_eq!(arch.layer_norm_eps, 1e-6);
        Ok(())
    }

    #[test]
    fn registers_switch_on_antialiasing() -> Result<(), Dinov2Error> {
        let arch = resolve(
            None,
            &ShapeFacts {
                registers: 4,
                ..small_facts()
            },
        )?;
        assert!(arch.interpolation.antialias);
        assert_eq!(arch.family_name(), "dinov2-small-reg");
        Ok(())
    }

    #[test]
    fn config_disagreeing_with_shapes_is_named() {
        let cfg = HfConfig {
            hidden_size: Some(768),
            ..HfConfig::default()
        };
        match resolve(Some(&cfg), &small_facts()) {
            Err(Dinov2Error::ConfigMismatch { field, .. }) => assert_eq!(field, "hidden_size"),
            other => panic!("expected a mismatch, got {other:?}"),
        }
    }

    #[test]
    fn unknown_width_without_config_needs_heads() {
        match resolve(
            None,
            &ShapeFacts {
                dim: 40,
                ..small_facts()
            },
        ) {
            Err(Dinov2Error::UnknownHeads { dim }) => assert_eq!(dim, 40),
            other => panic!("expected UnknownHeads, got {other:?}"),
        }
    }

    #[test]
    fn image_size_pair_is_read() -> Result<(), serde_json::Error> {
        let cfg: HfConfig =
            serde_json::from_str(r#"{"image_size": [224, 308], "patch_size": 14}"#)?;
        assert_eq!(cfg.image_size.map(IntOrPair::pair), Some((224, 308)));
        Ok(())
    }
}
