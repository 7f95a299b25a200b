//! DINOv2 ViT encoder in burn with HF safetensors / torch-hub weight loading (being written).

use std::path::Path;

use burn::tensor::{Device, Tensor};
use thiserror::Error;

use super::{Encoder, EncoderId};

/// Why DINOv2 weights could not be loaded or used.
#[derive(Debug, Error)]
pub enum Dinov2Error {
    /// Not written yet.
    #[error("DINOv2 loading is not available yet")]
    Unavailable,
}

/// A DINOv2 encoder with loaded weights.
#[derive(Debug)]
pub struct Dinov2Encoder;

impl Dinov2Encoder {
    /// Load `name` (e.g. `dinov2-small`, `dinov2-small-reg`) from `weights` (HF `model.safetensors`
    /// or torch-hub `.pth`), for the given input size (multiple of 14) or the configured one.
    pub fn load(
        _name: &str,
        _weights: &Path,
        _input_size: Option<(usize, usize)>,
        _device: &Device,
    ) -> Result<Self, Dinov2Error> {
        Err(Dinov2Error::Unavailable)
    }
}

impl Encoder for Dinov2Encoder {
    fn id(&self) -> EncoderId {
        unreachable!("placeholder")
    }
    fn dim(&self) -> usize {
        384
    }
    fn input_size(&self) -> (usize, usize) {
        (224, 308)
    }
    fn encode(&self, images: Tensor<4>) -> Tensor<4> {
        images
    }
}

/// Whether `name` is a DINOv2 encoder name (`dinov2-small|base|large|giant`, optional `-reg`).
pub fn is_dinov2_name(name: &str) -> bool {
    let base = name.strip_suffix("-reg").unwrap_or(name);
    matches!(base, "dinov2-small" | "dinov2-base" | "dinov2-large" | "dinov2-giant")
}
