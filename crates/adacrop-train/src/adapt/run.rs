//! The run folder of `adacrop adapt` (its paths), its steps ([`Step`]) and its resume state
//! (`state/progress.json`).

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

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
    /// `state/vp/` (checkpoint of the undone step that may give its VP, `vp_transfer`).
    pub fn state_vp(&self) -> PathBuf {
        self.root.join("state").join("vp")
    }
}

/// A step of an adaptation run whose weights can be evaluated and kept, named in the run's
/// files as `before`, `AdaBN`, `stage 1`, `iteration N` and `VP transfer` ([`fmt::Display`],
/// [`FromStr`] and serde use these names).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub enum Step {
    /// The source model, before any adaptation.
    #[default]
    Before,
    /// After AdaBN.
    AdaBn,
    /// After stage 1.
    Stage1,
    /// After stage-2 iteration N (1-based).
    Iteration(usize),
    /// The kept model's intercepts with the VP of an undone step (`stage2.evidence.vp_transfer`).
    VpTransfer,
}

impl fmt::Display for Step {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Step::Before => f.write_str("before"),
            Step::AdaBn => f.write_str("AdaBN"),
            Step::Stage1 => f.write_str("stage 1"),
            Step::Iteration(k) => write!(f, "iteration {k}"),
            Step::VpTransfer => f.write_str("VP transfer"),
        }
    }
}

/// A name that is not a [`Step`]'s.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a step (before, AdaBN, stage 1, iteration N, VP transfer)")]
pub struct UnknownStep(pub String);

impl FromStr for Step {
    type Err = UnknownStep;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "before" => Ok(Step::Before),
            "AdaBN" => Ok(Step::AdaBn),
            "stage 1" => Ok(Step::Stage1),
            "VP transfer" => Ok(Step::VpTransfer),
            _ => s
                .strip_prefix("iteration ")
                // Only the digits `Display` writes (no sign, no leading zero but `0` itself).
                .filter(|k| {
                    !k.is_empty()
                        && k.bytes().all(|b| b.is_ascii_digit())
                        && (k.len() == 1 || !k.starts_with('0'))
                })
                .and_then(|k| k.parse().ok())
                .map(Step::Iteration)
                .ok_or_else(|| UnknownStep(s.to_string())),
        }
    }
}

impl Serialize for Step {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Step {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let name = String::deserialize(deserializer)?;
        name.parse().map_err(serde::de::Error::custom)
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
    /// The last completed step whose weights the run holds (`before` when absent).
    #[serde(default)]
    pub last_step: Step,
    /// `stage2.keep = most_accepted`: the best-scored step so far and its accepted images
    /// (its weights are in `state/best/`), and every score so far.
    #[serde(default)]
    pub best: Option<(Step, usize)>,
    /// Every scored step: `(step, intercept labels accepted)`.
    #[serde(default)]
    pub scores: Vec<(Step, usize)>,
    /// `stage2.evidence.vp_transfer`: the undone step that may give its VP at the end (its
    /// weights are in `state/vp/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vp_donor: Option<Step>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_names_round_trip() -> Result<(), Box<dyn std::error::Error>> {
        for (step, name) in [
            (Step::Before, "before"),
            (Step::AdaBn, "AdaBN"),
            (Step::Stage1, "stage 1"),
            (Step::Iteration(0), "iteration 0"),
            (Step::Iteration(12), "iteration 12"),
            (Step::VpTransfer, "VP transfer"),
        ] {
            assert_eq!(step.to_string(), name);
            assert_eq!(name.parse::<Step>()?, step);
            assert_eq!(serde_json::to_string(&step)?, format!("\"{name}\""));
            assert_eq!(serde_json::from_str::<Step>(&format!("\"{name}\""))?, step);
        }
        for bad in [
            "",
            "Before",
            "stage1",
            "iteration",
            "iteration -1",
            "iteration 01",
            "iteration +1",
            "iteration 1 ",
        ] {
            assert!(bad.parse::<Step>().is_err(), "{bad:?}");
        }
        Ok(())
    }

    /// A `state/progress.json` as the run writes it reads back and is written unchanged.
    #[test]
    fn progress_state_json_is_unchanged_by_a_round_trip() -> Result<(), serde_json::Error> {
        let text = r#"{
  "format": "adacrop-adapt-state/1",
  "stage1_done": true,
  "iterations_done": 2,
  "finished": false,
  "last_step": "iteration 2",
  "best": [
    "stage 1",
    14
  ],
  "scores": [
    [
      "AdaBN",
      10
    ],
    [
      "stage 1",
      14
    ],
    [
      "iteration 1",
      12
    ]
  ]
}"#;
        let state: ProgressState = serde_json::from_str(text)?;
        assert_eq!(state.last_step, Step::Iteration(2));
        assert_eq!(state.best, Some((Step::Stage1, 14)));
        assert_eq!(serde_json::to_string_pretty(&state)?, text);
        Ok(())
    }
}
