//! The training crate's error type.

use std::path::PathBuf;

use thiserror::Error;

use crate::config::ConfigError;

/// Why training, evaluation or prediction failed.
#[derive(Debug, Error)]
pub enum TrainError {
    /// A configuration problem.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A dataset problem (loading, validation, images).
    #[error(transparent)]
    Data(#[from] adacrop_data::DataError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A JSON file (log, state, predictions) is malformed.
    #[error("{path}: invalid JSON: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// serde's message.
        message: String,
    },
    /// burn could not serialise or restore a module or optimiser record.
    #[error("model/optimiser record: {0}")]
    Record(String),
    /// A checkpoint could not be saved or loaded.
    #[error(transparent)]
    Checkpoint(#[from] adacrop_model::checkpoint::CheckpointError),
    /// The model crate failed (encoder, cache, codec).
    #[error("{0}")]
    Model(String),
    /// The loss became NaN or infinite.
    #[error(
        "the loss is not finite ({value}) at optimiser step {step}; the last good state is kept"
    )]
    NonFiniteLoss {
        /// 0-based optimiser step.
        step: usize,
        /// The value.
        value: f64,
    },
    /// The loss does not depend on any trainable parameter (everything frozen?).
    #[error("the loss does not depend on any trainable parameter")]
    NothingToTrain,
    /// A non-finite keypoint where a finite one is required.
    #[error("non-finite {0}")]
    NonFinite(String),
    /// A split without the samples an operation needs.
    #[error("{0}")]
    EmptySplit(String),
    /// A checkpoint used with a dataset or encoder it was not trained for.
    #[error("{0}")]
    Mismatch(String),
    /// A run folder that cannot be created or resumed.
    #[error("{0}")]
    RunFolder(String),
}

impl TrainError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
