//! What can go wrong in `adacrop follow`.

use std::path::PathBuf;

use adacrop_train::TrainError;
use thiserror::Error;

/// An error of an online-adaptation run.
#[derive(Debug, Error)]
pub enum FollowError {
    /// Loading, predicting, adapting or saving failed in the training crate.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// The drive could not be read.
    #[error(transparent)]
    Data(#[from] adacrop_data::DataError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The configuration is unreadable or out of range (the message names the field).
    #[error(transparent)]
    Config(#[from] adacrop_train::ConfigError),
    /// The drive cannot be replayed in order.
    #[error("drive {path}: {what}")]
    Drive {
        /// The dataset folder.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// The output folder already holds a run.
    #[error(
        "{0} already holds a follow run (predictions.jsonl or report.json); choose another --out"
    )]
    OutputExists(PathBuf),
    /// A thread of the run failed.
    #[error("the {0} thread stopped unexpectedly")]
    Thread(&'static str),
    /// A thread pool could not be built.
    #[error("thread pool: {0}")]
    Pool(String),
}

impl FollowError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
