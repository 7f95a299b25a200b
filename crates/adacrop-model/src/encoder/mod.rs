//! Frozen image encoders: a normalised image batch `[N, 3, H, W]` becomes a token grid
//! `[N, D, H/14, W/14]`. Encoders are never trained.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// The patch stride of every encoder (DINOv2's ViT-*/14; the built-in encoder matches it).
pub const PATCH: usize = 14;

/// ImageNet mean (RGB), used to normalise inputs as DINOv2 expects.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Stable identity of an encoder configuration: features from two encoders with equal ids are
/// interchangeable (this is the feature cache's key prefix and is stored in checkpoints).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct EncoderId {
    /// Encoder name, e.g. `builtin` or `dinov2-small`.
    pub name: String,
    /// For DINOv2, the hex SHA-256 of the weight file's SHA-256 and the resolved architecture
    /// (`Dinov2Arch::fingerprint`); for the weight-free `builtin`, the version of its feature
    /// recipe (`builtin::BUILTIN_VERSION`).
    pub weights_hash: String,
    /// Input height in pixels (multiple of [`PATCH`]).
    pub input_height: usize,
    /// Input width in pixels (multiple of [`PATCH`]).
    pub input_width: usize,
}

impl EncoderId {
    /// A filesystem-safe one-line rendering, e.g. `builtin-recipe-v2-224x308`.
    pub fn slug(&self) -> String {
        let hash: String = self.weights_hash.chars().take(16).collect();
        format!(
            "{}-{}-{}x{}",
            self.name, hash, self.input_height, self.input_width
        )
    }
}

/// A frozen encoder.
pub trait Encoder: Send + Sync {
    /// The encoder's identity (name, weights hash, input size).
    fn id(&self) -> EncoderId;

    /// Feature width D of the output tokens.
    fn dim(&self) -> usize;

    /// Input size `(height, width)` in pixels; both are multiples of [`PATCH`].
    fn input_size(&self) -> (usize, usize);

    /// Encode a batch.
    ///
    /// # Shapes
    /// - `images`: `[N, 3, H, W]`, RGB normalised with [`IMAGENET_MEAN`] / [`IMAGENET_STD`],
    ///   `N >= 1`, `(H, W) == self.input_size()`
    /// - returns: `[N, D, H / 14, W / 14]`
    ///
    /// # Errors
    /// [`EncoderError::EmptyBatch`], [`EncoderError::Channels`] or [`EncoderError::InputSize`]
    /// for a batch of another shape ([`check_input`]).
    fn encode(&self, images: Tensor<4>) -> Result<Tensor<4>, EncoderError>;
}

/// Check that a batch of shape `[n, c, h, w]` is what [`Encoder::encode`] takes for an encoder
/// of input size `input_size`: at least one image, 3 channels, `(h, w) == input_size`.
pub fn check_input(dims: [usize; 4], input_size: (usize, usize)) -> Result<(), EncoderError> {
    let [n, c, h, w] = dims;
    if n == 0 {
        return Err(EncoderError::EmptyBatch);
    }
    if c != 3 {
        return Err(EncoderError::Channels { channels: c });
    }
    if (h, w) != input_size {
        return Err(EncoderError::InputSize {
            height: h,
            width: w,
            expected_height: input_size.0,
            expected_width: input_size.1,
        });
    }
    Ok(())
}

pub mod builtin;
pub mod dinov2;

use std::path::PathBuf;

use burn::tensor::Device;
use thiserror::Error;

/// Default encoder input size `(height, width)`: the 320x224 rig resized to multiples of 14.
pub const DEFAULT_INPUT_SIZE: (usize, usize) = (224, 308);

/// Which encoder to build: what `--encoder`, `--weights` and `--input-size` say.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EncoderSpec {
    /// `builtin`, or a DINOv2 name: `dinov2-small|base|large|giant`, optionally with `-reg`, or
    /// `dinov2` for any DINOv2-family checkpoint.
    pub name: String,
    /// Weight file (required for DINOv2, must be absent for `builtin`).
    pub weights: Option<PathBuf>,
    /// Input size `(height, width)`, multiples of 14; `None` = the encoder's configured size.
    pub input_size: Option<(usize, usize)>,
}

impl Default for EncoderSpec {
    fn default() -> Self {
        Self {
            name: "builtin".to_string(),
            weights: None,
            input_size: None,
        }
    }
}

/// Why an encoder could not be built, or could not encode a batch.
#[derive(Debug, Error)]
pub enum EncoderError {
    /// The name is not a known encoder.
    #[error(
        "unknown encoder `{0}` (expected builtin, dinov2, or dinov2-small|base|large|giant, optionally with -reg)"
    )]
    UnknownName(String),
    /// An input size that is not a positive multiple of 14.
    #[error("input size {height}x{width} is not a positive multiple of 14 in both dimensions")]
    BadInputSize {
        /// Height.
        height: usize,
        /// Width.
        width: usize,
    },
    /// A DINOv2 encoder was asked for without weights (none can be downloaded).
    #[error(
        "encoder `{0}` needs weights (`--weights PATH`, or `encoder.weights` in a training config): a facebook/dinov2-* model.safetensors or a torch-hub .pth"
    )]
    MissingWeights(String),
    /// Weights were given for the weight-free built-in encoder.
    #[error("the builtin encoder is weight-free; --weights is not accepted with it")]
    UnexpectedWeights,
    /// DINOv2 loading or encoding failed.
    #[error(transparent)]
    Dinov2(#[from] dinov2::Dinov2Error),
    /// A batch without images.
    #[error("an empty batch of images")]
    EmptyBatch,
    /// Images that are not RGB.
    #[error("images of {channels} channels; the encoder takes 3 (RGB)")]
    Channels {
        /// The channels of the batch.
        channels: usize,
    },
    /// Images of another size than the encoder's input size.
    #[error(
        "images of {height}x{width} pixels; the encoder takes {expected_height}x{expected_width}"
    )]
    InputSize {
        /// Height of the batch.
        height: usize,
        /// Width of the batch.
        width: usize,
        /// The encoder's input height.
        expected_height: usize,
        /// The encoder's input width.
        expected_width: usize,
    },
    /// A planar input whose length is not `n * 3 * H * W`.
    #[error("an input of {len} values for {n} images of 3x{height}x{width}")]
    InputLength {
        /// Values given.
        len: usize,
        /// Images.
        n: usize,
        /// Height.
        height: usize,
        /// Width.
        width: usize,
    },
    /// The batch's values could not be read as `f32`.
    #[error("reading the image batch: {0}")]
    TensorData(#[from] burn::tensor::DataError),
}

/// Build the encoder that `spec` names, on `device`.
pub fn build_encoder(
    spec: &EncoderSpec,
    device: &Device,
) -> Result<Box<dyn Encoder>, EncoderError> {
    if let Some((height, width)) = spec.input_size
        && (height == 0
            || width == 0
            || !height.is_multiple_of(PATCH)
            || !width.is_multiple_of(PATCH))
    {
        return Err(EncoderError::BadInputSize { height, width });
    }
    match spec.name.as_str() {
        "builtin" => {
            if spec.weights.is_some() {
                return Err(EncoderError::UnexpectedWeights);
            }
            Ok(Box::new(builtin::BuiltinEncoder::new(
                spec.input_size.unwrap_or(DEFAULT_INPUT_SIZE),
                device,
            )))
        }
        name if dinov2::is_dinov2_name(name) => {
            let weights = spec
                .weights
                .as_deref()
                .ok_or_else(|| EncoderError::MissingWeights(name.to_string()))?;
            Ok(Box::new(dinov2::Dinov2Encoder::load(
                name,
                weights,
                spec.input_size,
                device,
            )?))
        }
        other => Err(EncoderError::UnknownName(other.to_string())),
    }
}
