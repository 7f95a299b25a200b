//! The run folder of `adacrop adapt` (its paths) and its resume state (`state/progress.json`).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Format tag of `state/progress.json`.
pub const PROGRESS_FORMAT: &str = "adacrop-adapt-state/1";

/// Paths of an adaptation run folder.
#[derive(Debug, Clone)]
pub struct AdaptRun {
    /// The folder.
    pub root: PathBuf,
}

impl AdaptRun {
    /// The run folder at `root` (nothing is created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    /// `inputs.json` ([`crate::runlog::RunInputs`]: SHA-256 of the source weights, the target's and the
    /// evaluation set's `dataset.json`; checked by `--resume`).
    pub fn inputs(&self) -> PathBuf {
        self.root.join("inputs.json")
    }
    /// `config.json`.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.json")
    }
    /// `checkpoint/`.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
    /// `report.json`.
    pub fn report(&self) -> PathBuf {
        self.root.join("report.json")
    }
    /// `table.md`.
    pub fn table(&self) -> PathBuf {
        self.root.join("table.md")
    }
    /// `stage1.png`.
    pub fn stage1_plot(&self) -> PathBuf {
        self.root.join("stage1.png")
    }
    /// `labels.png`.
    pub fn labels_plot(&self) -> PathBuf {
        self.root.join("labels.png")
    }
    /// `state/progress.json`.
    pub fn progress(&self) -> PathBuf {
        self.root.join("state").join("progress.json")
    }
    /// `state/model/` (checkpoint of the last completed step).
    pub fn state_model(&self) -> PathBuf {
        self.root.join("state").join("model")
    }
    /// `state/best/` (checkpoint of the best-scored step, `stage2.keep = most_accepted`).
    pub fn state_best(&self) -> PathBuf {
        self.root.join("state").join("best")
    }
}

/// `state/progress.json`: the last completed step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProgressState {
    /// Always [`PROGRESS_FORMAT`].
    pub format: String,
    /// Stage 1 is done (run or skipped).
    pub stage1_done: bool,
    /// Completed stage-2 iterations.
    pub iterations_done: usize,
    /// Stage 2 ended early (no pseudo-label): nothing is left to do.
    pub finished: bool,
    /// The last completed step, named as in the evaluations (`before`, `AdaBN`, `stage 1`,
    /// `iteration N`).
    #[serde(default)]
    pub last_step: String,
    /// `stage2.keep = most_accepted`: the best-scored step so far and its accepted images
    /// (its weights are in `state/best/`), and every score so far.
    #[serde(default)]
    pub best: Option<(String, usize)>,
    /// Every scored step: `(step, intercept labels accepted)`.
    #[serde(default)]
    pub scores: Vec<(String, usize)>,
}
