//! The weight-free built-in encoder (being written; placeholder with the agreed constructor).

use burn::tensor::{Device, Tensor};

use super::{Encoder, EncoderId};

/// The built-in encoder.
#[derive(Debug)]
pub struct BuiltinEncoder {
    input_size: (usize, usize),
}

impl BuiltinEncoder {
    /// A built-in encoder for `input_size = (height, width)` (multiples of 14).
    pub fn new(input_size: (usize, usize), _device: &Device) -> Self {
        Self { input_size }
    }
}

impl Encoder for BuiltinEncoder {
    fn id(&self) -> EncoderId {
        EncoderId {
            name: "builtin".into(),
            weights_hash: "none".into(),
            input_height: self.input_size.0,
            input_width: self.input_size.1,
        }
    }
    fn dim(&self) -> usize {
        384
    }
    fn input_size(&self) -> (usize, usize) {
        self.input_size
    }
    fn encode(&self, images: Tensor<4>) -> Tensor<4> {
        images
    }
}
