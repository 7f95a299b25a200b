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
    /// `state/held-vp/`, `state/held-left/`, `state/held-right/` (checkpoint of the weights
    /// keypoint `k`, 0 VP, 1 left, 2 right, is held at, `hold_unimproved`).
    pub fn state_held(&self, k: usize) -> PathBuf {
        self.root
            .join("state")
            .join(["held-vp", "held-left", "held-right"][k.min(2)])
    }
    /// `state/vp/`, `state/left/`, `state/right/` (checkpoint of the undone step that may give
    /// keypoint `k`, 0 VP, 1 left, 2 right: `vp_transfer`, `intercept_transfer`).
    pub fn state_donor(&self, k: usize) -> PathBuf {
        self.root
            .join("state")
            .join(["vp", "left", "right"][k.min(2)])
    }
}

/// A step of an adaptation run whose weights can be evaluated and kept, named in the run's
/// files as `before`, `AdaBN`, `stage 1`, `iteration N` and `transfer` ([`fmt::Display`],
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
    /// The kept model with the VP or an intercept of undone steps (`stage2.evidence.vp_transfer`,
    /// `intercept_transfer`).
    Transfer,
}

impl fmt::Display for Step {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Step::Before => f.write_str("before"),
            Step::AdaBn => f.write_str("AdaBN"),
            Step::Stage1 => f.write_str("stage 1"),
            Step::Iteration(k) => write!(f, "iteration {k}"),
            Step::Transfer => f.write_str("transfer"),
        }
    }
}

/// A name that is not a [`Step`]'s.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a step (before, AdaBN, stage 1, iteration N, transfer)")]
pub struct UnknownStep(pub String);

impl FromStr for Step {
    type Err = UnknownStep;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "before" => Ok(Step::Before),
            "AdaBN" => Ok(Step::AdaBn),
            "stage 1" => Ok(Step::Stage1),
            "transfer" => Ok(Step::Transfer),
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
    /// `stage2.evidence.intercept_transfer`: the undone step that may give the left intercept
    /// at the end (its weights are in `state/left/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left_donor: Option<Step>,
    /// The same for the right intercept (`state/right/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right_donor: Option<Step>,
    /// `stage2.evidence.hold_unimproved`: per keypoint (VP, left, right), the step whose weights
    /// it is held at because a later kept step did not improve it (its weights are in
    /// `state/held-vp/`, `state/held-left/`, `state/held-right/`).
    #[serde(default, skip_serializing_if = "none_held")]
    pub held: [Option<Step>; 3],
}

/// No keypoint is held (what `progress.json` then omits).
fn none_held(held: &[Option<Step>; 3]) -> bool {
    held.iter().all(Option::is_none)
}

impl ProgressState {
    /// The donor step of keypoint `k` (0 VP, 1 left, 2 right).
    pub fn donor(&self, k: usize) -> Option<Step> {
        [self.vp_donor, self.left_donor, self.right_donor]
            .get(k)
            .copied()
            .flatten()
    }

    /// Make `step` the donor of keypoint `k` (0 VP, 1 left, 2 right; nothing for a larger `k`).
    pub fn set_donor(&mut self, k: usize, step: Step) {
        match k {
            0 => self.vp_donor = Some(step),
            1 => self.left_donor = Some(step),
            2 => self.right_donor = Some(step),
            _ => {}
        }
    }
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
            (Step::Transfer, "transfer"),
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
