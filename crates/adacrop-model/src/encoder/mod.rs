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
    /// Hash of the weights (hex SHA-256 of the weight file), or `none` for weight-free encoders
    /// (then it also identifies the version of the feature recipe).
    pub weights_hash: String,
    /// Input height in pixels (multiple of [`PATCH`]).
    pub input_height: usize,
    /// Input width in pixels (multiple of [`PATCH`]).
    pub input_width: usize,
}

impl EncoderId {
    /// A filesystem-safe one-line rendering, e.g. `builtin-none-224x308`.
    pub fn slug(&self) -> String {
        let hash: String = self.weights_hash.chars().take(16).collect();
        format!("{}-{}-{}x{}", self.name, hash, self.input_height, self.input_width)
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
    ///   `(H, W) == self.input_size()`
    /// - returns: `[N, D, H / 14, W / 14]`
    fn encode(&self, images: Tensor<4>) -> Tensor<4>;
}
