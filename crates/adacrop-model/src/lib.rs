//! The keypoint network of AdaCropFollow: frozen encoders (the weight-free built-in encoder and
//! DINOv2), the frozen-encoder feature cache, the trainable convolutional decoder, the heatmap
//! codec and the checkpoint format.
//!
//! Network modules take tensors, never paths; file formats (cache, checkpoints, weights) live in
//! modules of their own. The compute backend is chosen here only ([`backend`]): no other crate
//! names one.

pub mod backend;
pub mod cache;
pub mod checkpoint;
pub mod codec;
pub mod conv;
pub mod decoder;
pub mod encoder;
mod flex_raw;
pub mod hash;
mod linalg;
pub mod norm;
pub mod preprocess;
