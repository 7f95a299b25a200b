//! The run folder of `train-source` (layout, resolved config, encoder id, resume state) and its
//! JSON training log, all written atomically.
//!
//! ```text
//! runs/NAME/
//!   config.json        the resolved SourceTrainConfig
//!   inputs.json        RunInputs: SHA-256 of the dataset.json trained on (checked by --resume)
//!   encoder.json       the EncoderId the decoder was trained on
//!   checkpoint/        the best-validation checkpoint (adacrop-model's versioned format)
//!   log.json           TrainLog, rewritten after every epoch
//!   loss.png           train loss and val L1 per epoch (drawn by the CLI)
//!   state/             resume state of the last completed epoch:
//!     decoder.bpk      decoder weights and batch-norm statistics (burnpack, parameter ids kept)
//!     optimizer.bpk    AdamW moments (burnpack)
//!     state.json       ResumeState
//! ```

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{RunFolderError, TrainError};

/// Format tag of `log.json`.
pub const LOG_FORMAT: &str = "adacrop-train-log/1";
/// Format tag of `state/state.json`.
pub const STATE_FORMAT: &str = "adacrop-train-state/1";

/// Paths inside a run folder.
#[derive(Debug, Clone)]
pub struct RunFolder {
    /// The folder.
    pub root: PathBuf,
}

impl RunFolder {
    /// The run folder at `root` (nothing is created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// `config.json`.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.json")
    }
    /// `inputs.json` ([`RunInputs`]).
    pub fn inputs(&self) -> PathBuf {
        self.root.join("inputs.json")
    }
    /// `encoder.json`.
    pub fn encoder(&self) -> PathBuf {
        self.root.join("encoder.json")
    }
    /// `checkpoint/` (best validation epoch).
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
    /// `log.json`.
    pub fn log(&self) -> PathBuf {
        self.root.join("log.json")
    }
    /// `loss.png`.
    pub fn plot(&self) -> PathBuf {
        self.root.join("loss.png")
    }
    /// `state/`.
    pub fn state_dir(&self) -> PathBuf {
        self.root.join("state")
    }
    /// `state/decoder.bpk`.
    pub fn state_model(&self) -> PathBuf {
        self.state_dir().join("decoder.bpk")
    }
    /// `state/optimizer.bpk`.
    pub fn state_optimizer(&self) -> PathBuf {
        self.state_dir().join("optimizer.bpk")
    }
    /// `state/state.json`.
    pub fn state_json(&self) -> PathBuf {
        self.state_dir().join("state.json")
    }

    /// Create the folder and `state/`.
    pub fn create(&self) -> Result<(), TrainError> {
        let dir = self.state_dir();
        std::fs::create_dir_all(&dir).map_err(|e| TrainError::io(&dir, e))
    }
}

/// One epoch of the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpochRecord {
    /// 1-based epoch number.
    pub epoch: usize,
    /// Mean training loss over the epoch's steps.
    pub train_loss: f64,
    /// Learning rate of the epoch's last step.
    pub lr: f64,
    /// Validation mean L1 per keypoint in pixels (VP, left, right), when validated.
    pub val_l1_px: Option<[f64; 3]>,
    /// Mean of the three, when validated (the best-checkpoint criterion).
    pub val_mean_l1_px: Option<f64>,
    /// Wall time of the epoch (training and validation), seconds.
    pub seconds: f64,
}

/// `log.json`: the whole training history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainLog {
    /// Always [`LOG_FORMAT`].
    pub format: String,
    /// Training samples per epoch (images, flips drawn per epoch).
    pub train_samples: usize,
    /// Validation images.
    pub val_images: usize,
    /// Seconds spent filling the feature cache (this invocation).
    pub cache_seconds: f64,
    /// Completed epochs, in order.
    pub epochs: Vec<EpochRecord>,
    /// Epoch (1-based) of the saved checkpoint.
    pub best_epoch: Option<usize>,
    /// Its validation mean L1, pixels.
    pub best_val_mean_l1_px: Option<f64>,
}

impl TrainLog {
    /// An empty log.
    pub fn new(train_samples: usize, val_images: usize) -> Self {
        Self {
            format: LOG_FORMAT.to_string(),
            train_samples,
            val_images,
            cache_seconds: 0.0,
            epochs: Vec::new(),
            best_epoch: None,
            best_val_mean_l1_px: None,
        }
    }
}

/// `state/state.json`: where a run stopped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResumeState {
    /// Always [`STATE_FORMAT`].
    pub format: String,
    /// Completed epochs.
    pub epochs_done: usize,
    /// Optimiser steps taken.
    pub steps_done: usize,
}

/// What a run was started on, by content: SHA-256 of each input (`dataset.json` of the data, the
/// source checkpoint's weights, ...), by role. Written when a run starts; `--resume` refuses
/// inputs that differ (a run folder without one, from an older version, is not checked).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunInputs(pub std::collections::BTreeMap<String, String>);

impl RunInputs {
    /// Record `self` at `path` for a fresh run; on `resume`, check it against the record there.
    pub fn record_or_check(&self, path: &Path, resume: bool) -> Result<(), TrainError> {
        if !resume {
            return write_json(path, self);
        }
        if !path.is_file() {
            return Ok(());
        }
        let stored: RunInputs = read_json(path)?;
        let differing: Vec<&str> = self
            .0
            .iter()
            .filter(|(role, hash)| stored.0.get(*role).is_some_and(|h| h != *hash))
            .map(|(role, _)| role.as_str())
            .collect();
        if differing.is_empty() {
            Ok(())
        } else {
            Err(TrainError::run_folder(
                path,
                RunFolderError::InputsDiffer {
                    roles: differing.into_iter().map(str::to_string).collect(),
                },
            ))
        }
    }
}

/// Hex SHA-256 of `dir/dataset.json`: a dataset's identity for [`RunInputs`].
pub fn dataset_sha256(dir: &Path) -> Result<String, TrainError> {
    let path = dir.join("dataset.json");
    adacrop_model::hash::sha256_file(&path).map_err(|e| TrainError::io(&path, e))
}

/// Write `value` as pretty JSON atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| TrainError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    adacrop_data::write_atomic(path, format!("{text}\n").as_bytes())
        .map_err(|e| TrainError::io(path, e))
}

/// Read a JSON file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| TrainError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Write raw bytes atomically.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    adacrop_data::write_atomic(path, bytes).map_err(|e| TrainError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_round_trips_through_json() -> Result<(), TrainError> {
        let dir = tempfile::tempdir().map_err(|e| TrainError::io("tmp", e))?;
        let run = RunFolder::new(dir.path().join("r"));
        run.create()?;
        let mut log = TrainLog::new(10, 4);
        log.epochs.push(EpochRecord {
            epoch: 1,
            train_loss: 0.5,
            lr: 1e-3,
            val_l1_px: Some([1.0, 2.0, 3.0]),
            val_mean_l1_px: Some(2.0),
            seconds: 1.5,
        });
        write_json(&run.log(), &log)?;
        let back: TrainLog = read_json(&run.log())?;
        assert_eq!(back, log);
        let bad: Result<ResumeState, _> = read_json(&run.log());
        assert!(matches!(bad, Err(TrainError::Json { .. })));
        Ok(())
    }
}
