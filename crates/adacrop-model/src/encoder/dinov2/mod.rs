//! The DINOv2 ViT encoder in burn: loads HF `facebook/dinov2-*` `model.safetensors` or original
//! torch-hub `.pth` checkpoints (strictly, through one key table), with the architecture from
//! the HF `config.json` beside the weights or inferred from the tensor shapes, and runs the
//! frozen network at any input size that is a multiple of 14 (position embeddings resampled
//! bicubically exactly as HF transformers does). See `docs/dinov2.md`.

mod arch;
mod cpu;
mod interp;
mod vit;
mod weights;

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use thiserror::Error;

pub use arch::{Dinov2Arch, MlpKind};
pub use interp::PosEmbedInterpolation;
pub use weights::KeyFormat;

use super::{Encoder, EncoderError, EncoderId, check_input};

/// Why DINOv2 weights could not be loaded or used.
#[derive(Debug, Error)]
pub enum Dinov2Error {
    /// Not a DINOv2 encoder name.
    #[error(
        "`{0}` is not a DINOv2 encoder name (dinov2, or dinov2-small|base|large|giant, optionally -reg)"
    )]
    UnknownName(String),
    /// A file could not be read.
    #[error("reading {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A safetensors file could not be parsed.
    #[error("parsing safetensors {}: {source}", path.display())]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: safetensors::SafeTensorError,
    },
    /// A PyTorch checkpoint could not be parsed.
    #[error("parsing PyTorch checkpoint {}: {source}", path.display())]
    Pytorch {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: burn::store::pytorch_reader::PytorchError,
    },
    /// The `config.json` could not be parsed.
    #[error("parsing config {}: {source}", path.display())]
    Config {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: serde_json::Error,
    },
    /// The checkpoint uses neither the HF nor the torch-hub names.
    #[error(
        "not a DINOv2 checkpoint: neither `embeddings.cls_token` (HF) nor `cls_token` (torch hub) found; first keys: {sample:?}"
    )]
    UnknownKeyFormat {
        /// The first few keys of the file.
        sample: Vec<String>,
    },
    /// A tensor has an element type that cannot be converted to f32.
    #[error("tensor `{key}` has unsupported dtype {dtype}")]
    UnsupportedDtype {
        /// The file key.
        key: String,
        /// The dtype.
        dtype: String,
    },
    /// Strict loading failed: keys the architecture needs are absent, or the file holds keys it
    /// does not use.
    #[error(
        "checkpoint keys do not match the architecture: missing {missing:?}, unexpected {unexpected:?}"
    )]
    Keys {
        /// File keys the architecture needs that the file lacks.
        missing: Vec<String>,
        /// File keys the architecture does not use.
        unexpected: Vec<String>,
    },
    /// A tensor has the wrong shape.
    #[error("tensor `{key}` has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        /// The file key.
        key: String,
        /// The shape the architecture needs.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// The config disagrees with the tensor shapes.
    #[error("config.json says {field} = {config}, the weights say {weights}")]
    ConfigMismatch {
        /// The config field.
        field: &'static str,
        /// The config's value.
        config: String,
        /// What the weights imply.
        weights: String,
    },
    /// No config and a width outside the standard table (and not a multiple of 64).
    #[error(
        "cannot infer the number of heads for width {dim} without a config.json (num_attention_heads)"
    )]
    UnknownHeads {
        /// The token width.
        dim: usize,
    },
    /// Something this implementation does not support.
    #[error("unsupported DINOv2 checkpoint: {0}")]
    Unsupported(String),
    /// The encoder name disagrees with the checkpoint.
    #[error(
        "encoder `{name}` does not match the checkpoint (width {dim}, {registers} register tokens: a `{expected}`)"
    )]
    NameMismatch {
        /// The requested name.
        name: String,
        /// The checkpoint's width.
        dim: usize,
        /// The checkpoint's register tokens.
        registers: usize,
        /// The name the checkpoint would have.
        expected: String,
    },
    /// An input size that is not a positive multiple of the patch size.
    #[error("input size {height}x{width} is not a positive multiple of the patch size {patch}")]
    BadInputSize {
        /// Height.
        height: usize,
        /// Width.
        width: usize,
        /// Patch size.
        patch: usize,
    },
    /// An image batch the encoder cannot take.
    #[error("images of shape {shape:?}: {reason}")]
    BadImages {
        /// The batch shape.
        shape: Vec<usize>,
        /// Why.
        reason: String,
    },
}

/// A DINOv2 encoder with loaded (frozen) weights, fixed to one input size.
#[derive(Debug, Clone)]
pub struct Dinov2Encoder {
    name: String,
    weights_hash: String,
    format: KeyFormat,
    input_size: (usize, usize),
    arch: Dinov2Arch,
    net: Net,
    /// The trained patch position-embedding grid, `[M, M, D]` row-major.
    pos_grid: Vec<f32>,
    /// Position embeddings for `input_size`, `[tokens, D]`.
    pos: Vec<f32>,
    device: Device,
}

/// Which implementation of the forward pass runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dinov2Engine {
    /// The network through burn's tensor ops, on any device (the GPU backends' path).
    Burn,
    /// Plain `f32` kernels on the CPU (folded weights, fused passes, blocked attention); the
    /// default on the flex CPU device.
    Cpu,
}

impl Dinov2Engine {
    /// The engine [`Dinov2Encoder::load`] picks for a device: [`Dinov2Engine::Cpu`] on burn's
    /// flex CPU device, [`Dinov2Engine::Burn`] elsewhere.
    pub fn for_device(device: &Device) -> Self {
        if device.clone().without_autodiff() == Device::flex() {
            Dinov2Engine::Cpu
        } else {
            Dinov2Engine::Burn
        }
    }
}

#[derive(Debug, Clone)]
enum Net {
    Burn(Box<vit::Vit>),
    Cpu(Box<cpu::CpuVit>),
}

/// The DINOv2 name that accepts any DINOv2-family checkpoint (any width, with or without
/// registers): the architecture is whatever the weights and their config say.
pub const ANY_DINOV2_NAME: &str = "dinov2";

/// Whether `name` is a DINOv2 encoder name: [`ANY_DINOV2_NAME`], or
/// `dinov2-small|base|large|giant` with an optional `-reg`.
pub fn is_dinov2_name(name: &str) -> bool {
    if name == ANY_DINOV2_NAME {
        return true;
    }
    let base = name.strip_suffix("-reg").unwrap_or(name);
    arch::width_of_size_name(base).is_some()
}

/// The config file used for `weights`: `<stem>.config.json` beside it if present (so several
/// checkpoints can share a folder), else `config.json` in the same folder, else none (the
/// architecture is then inferred from the tensor shapes).
pub fn config_path_for(weights: &Path) -> Option<PathBuf> {
    let dir = weights.parent().unwrap_or_else(|| Path::new("."));
    let stem = weights.file_stem().and_then(|s| s.to_str());
    let own = stem.map(|s| dir.join(format!("{s}.config.json")));
    own.filter(|p| p.is_file())
        .or_else(|| Some(dir.join("config.json")).filter(|p| p.is_file()))
}

impl Dinov2Encoder {
    /// Load `name` (e.g. `dinov2-small`, `dinov2-small-reg`) from `weights` (HF `model.safetensors`
    /// or torch-hub `.pth`), for the given input size (multiple of 14) or the configured one
    /// (HF `image_size`, 518x518 for the real checkpoints; most users want e.g. 224x308).
    ///
    /// A size name must match the checkpoint: its width (small 384, base 768, large 1024,
    /// giant 1536) and whether it has register tokens (`-reg`). [`ANY_DINOV2_NAME`] (`dinov2`)
    /// takes any DINOv2-family checkpoint (e.g. a small custom one) and keeps that name.
    pub fn load(
        name: &str,
        weights: &Path,
        input_size: Option<(usize, usize)>,
        device: &Device,
    ) -> Result<Self, Dinov2Error> {
        if !is_dinov2_name(name) {
            return Err(Dinov2Error::UnknownName(name.to_string()));
        }
        let encoder = Self::load_any_with(
            weights,
            config_path_for(weights).as_deref(),
            input_size,
            device,
            Dinov2Engine::for_device(device),
        )?;
        if name == ANY_DINOV2_NAME {
            return Ok(Self {
                name: name.to_string(),
                ..encoder
            });
        }
        let arch = encoder.arch();
        let base = name.strip_suffix("-reg").unwrap_or(name);
        let wants_registers = name.ends_with("-reg");
        if arch::width_of_size_name(base) != Some(arch.dim)
            || wants_registers != (arch.registers > 0)
        {
            return Err(Dinov2Error::NameMismatch {
                name: name.to_string(),
                dim: arch.dim,
                registers: arch.registers,
                expected: arch.family_name(),
            });
        }
        Ok(Self {
            name: name.to_string(),
            ..encoder
        })
    }

    /// Load any DINOv2-family checkpoint, with an explicit config file (or none: inferred from
    /// shapes). The encoder is named after its architecture ([`Dinov2Arch::family_name`]).
    pub fn load_any(
        weights: &Path,
        config: Option<&Path>,
        input_size: Option<(usize, usize)>,
        device: &Device,
    ) -> Result<Self, Dinov2Error> {
        let engine = Dinov2Engine::for_device(device);
        Self::load_any_with(weights, config, input_size, device, engine)
    }

    /// [`Dinov2Encoder::load_any`] with the engine chosen by the caller (both give the same
    /// features within float rounding; the CPU engine needs the flex device).
    pub fn load_any_with(
        weights: &Path,
        config: Option<&Path>,
        input_size: Option<(usize, usize)>,
        device: &Device,
        engine: Dinov2Engine,
    ) -> Result<Self, Dinov2Error> {
        if engine == Dinov2Engine::Cpu && Dinov2Engine::for_device(device) != Dinov2Engine::Cpu {
            return Err(Dinov2Error::Unsupported(
                "the CPU engine runs on the flex CPU device only".into(),
            ));
        }
        let hf_config = match config {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| Dinov2Error::Io {
                    path: path.to_path_buf(),
                    source,
                })?;
                Some(
                    serde_json::from_str::<arch::HfConfig>(&text).map_err(|source| {
                        Dinov2Error::Config {
                            path: path.to_path_buf(),
                            source,
                        }
                    })?,
                )
            }
            None => None,
        };
        let raw = weights::read_weight_file(weights)?;
        let format = weights::detect_format(&raw)?;
        let facts = weights::shape_facts(&raw, format)?;
        let arch = arch::resolve(hf_config.as_ref(), &facts)?;
        let (height, width) = input_size.unwrap_or(arch.image_size);
        let patch = arch.patch;
        if height == 0 || width == 0 || height % patch != 0 || width % patch != 0 {
            return Err(Dinov2Error::BadInputSize {
                height,
                width,
                patch,
            });
        }
        if patch != crate::encoder::PATCH {
            return Err(Dinov2Error::Unsupported(format!(
                "patch size {patch} (the feature cache, checkpoints and decoder take stride-{} \
                 token grids)",
                crate::encoder::PATCH
            )));
        }
        let params = weights::take_params(raw, format, &arch)?;
        // The weight file's SHA-256 and the architecture read from config.json (or inferred):
        // either changing gives another id.
        let weights_hash = crate::hash::sha256_hex(
            format!("{}\n{}", weights::sha256_file(weights)?, arch.fingerprint()).as_bytes(),
        );
        let name = arch.family_name();
        let mut params = params;
        let pos_embed = weights::take_param(&mut params, "pos_embed")?;
        let d = arch.dim;
        let (cls_pos, pos_grid) = pos_embed.data.split_at(d.min(pos_embed.data.len()));
        let net = match engine {
            Dinov2Engine::Burn => Net::Burn(Box::new(vit::Vit::new(
                arch.clone(),
                cls_pos,
                params,
                device,
            )?)),
            Dinov2Engine::Cpu => {
                Net::Cpu(Box::new(cpu::CpuVit::new(arch.clone(), cls_pos, params)?))
            }
        };
        let pos_grid = pos_grid.to_vec();
        let pos = pos_embed_for(&arch, &pos_grid, (height / patch, width / patch));
        Ok(Self {
            name,
            weights_hash,
            format,
            input_size: (height, width),
            arch,
            net,
            pos_grid,
            pos,
            device: device.clone(),
        })
    }

    /// The architecture of the loaded checkpoint.
    pub fn arch(&self) -> &Dinov2Arch {
        &self.arch
    }

    /// The implementation of the forward pass in use.
    pub fn engine(&self) -> Dinov2Engine {
        match self.net {
            Net::Burn(_) => Dinov2Engine::Burn,
            Net::Cpu(_) => Dinov2Engine::Cpu,
        }
    }

    /// The naming scheme the checkpoint used.
    pub fn key_format(&self) -> KeyFormat {
        self.format
    }

    /// Encode a batch of any size, checking it first.
    ///
    /// Images of the configured input size use the precomputed position embeddings; other
    /// sizes (H, W >= 14) are resampled on the fly, and rows/columns beyond the last whole patch
    /// are dropped, as the reference's stride-14 convolution does.
    ///
    /// # Shapes
    /// - `images`: `[N, 3, H, W]`, ImageNet-normalised RGB
    /// - returns: `[N, D, H / 14, W / 14]`
    pub fn try_encode(&self, images: Tensor<4>) -> Result<Tensor<4>, Dinov2Error> {
        let [n, c, h, w] = images.dims();
        let p = self.arch().patch;
        if n == 0 || c != 3 || h < p || w < p {
            return Err(Dinov2Error::BadImages {
                shape: vec![n, c, h, w],
                reason: format!("expected [N >= 1, 3, H >= {p}, W >= {p}]"),
            });
        }
        let grid = (h / p, w / p);
        let (ih, iw) = self.input_size;
        let resampled;
        let pos = if grid == (ih / p, iw / p) {
            &self.pos
        } else {
            resampled = pos_embed_for(&self.arch, &self.pos_grid, grid);
            &resampled
        };
        Ok(match &self.net {
            Net::Burn(vit) => vit.forward(images, pos),
            Net::Cpu(vit) => {
                let pixels = images
                    .into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .map_err(|e| Dinov2Error::BadImages {
                        shape: vec![n, c, h, w],
                        reason: format!("reading the pixels: {e:?}"),
                    })?;
                let out = vit.forward(&pixels, (n, c, h, w), pos);
                Tensor::from_data(
                    TensorData::new(out, [n, self.arch.dim, grid.0, grid.1]),
                    &self.device,
                )
            }
        })
    }
}

impl Encoder for Dinov2Encoder {
    fn id(&self) -> EncoderId {
        EncoderId {
            name: self.name.clone(),
            weights_hash: self.weights_hash.clone(),
            input_height: self.input_size.0,
            input_width: self.input_size.1,
        }
    }

    fn dim(&self) -> usize {
        self.arch().dim
    }

    fn input_size(&self) -> (usize, usize) {
        self.input_size
    }

    /// Images of the configured input size only ([`check_input`]); for other sizes call
    /// [`Dinov2Encoder::try_encode`].
    fn encode(&self, images: Tensor<4>) -> Result<Tensor<4>, EncoderError> {
        check_input(images.dims(), self.input_size)?;
        Ok(self.try_encode(images)?)
    }
}

/// Patch position embeddings for a `(rows, cols)` token grid, `[rows * cols, D]`: the trained
/// `M x M` grid itself for a square grid of the trained token count (as the reference does),
/// otherwise resampled bicubically as the reference does.
fn pos_embed_for(arch: &Dinov2Arch, pos_grid: &[f32], (rows, cols): (usize, usize)) -> Vec<f32> {
    let m = arch.pos_grid;
    if rows == cols && rows * cols == m * m {
        pos_grid.to_vec()
    } else {
        interp::resample_grid(pos_grid, (m, m), arch.dim, (rows, cols), arch.interpolation)
    }
}
