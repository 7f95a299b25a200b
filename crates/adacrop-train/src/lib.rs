//! Supervised source training of the keypoint decoder on a frozen encoder's cached features,
//! the accuracy metrics of the paper's Table I, evaluation and prediction — and the reusable
//! optimisation loop that adaptation builds on.
//!
//! - [`config`]: `configs/train-source.json` (every field in `docs/training.md`).
//! - [`trainer`]: AdamW + learning-rate schedule over the parameters that require gradients,
//!   with save / restore for `--resume`.
//! - [`metrics`]: mean / median L1 per keypoint and PCK at 5 / 10 / 20 px.
//! - [`source`]: `train-source` (run folder and log in [`runlog`], features in [`features`]).
//! - [`model`]: a trained decoder with codec, encoder and camera: checkpoints, checks, prediction.
//! - [`phase`]: the training phases and which decoder parameters each updates.

pub mod adapt;
pub mod config;
pub mod error;
pub mod evaluate;
pub mod features;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod phase;
pub mod runlog;
pub mod source;
pub mod trainer;

pub use config::{ConfigError, SourceTrainConfig};
pub use error::{RunFolderError, TrainError};
pub use metrics::{ErrorAccumulator, Metrics};
pub use phase::TrainPhase;
pub use trainer::Trainer;
