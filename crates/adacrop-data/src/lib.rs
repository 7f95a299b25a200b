//! The adacrop dataset format (`adacrop-dataset/1`), its validation, parallel loading and the
//! keypoint-aware image transforms (resize, horizontal flip) shared by the model and the CLI.
//!
//! The format is documented in `docs/datasets.md`.

pub mod atomic;
pub mod format;
pub mod progress;

pub use atomic::write_atomic;
pub use format::{Dataset, Frame, FrameKeypoints, PoseRecord, Split, FORMAT_VERSION};
pub use progress::{NoProgress, Progress};
