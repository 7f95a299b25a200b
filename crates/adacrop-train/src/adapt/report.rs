//! `report.json` of an adaptation run (gate decision, stage-1 curve, per-iteration pseudo-label
//! counts and rejections, evaluations, timings) and the markdown before/after table
//! (`table.md`, like the paper's Table I).

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use super::config::Method;
use super::evidence::{Evidence, StepDecision, TransferTry};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::metrics::KEYPOINT_LABELS;

/// Format tag of `report.json`.
pub const REPORT_FORMAT: &str = "adacrop-adapt-report/2";

/// The stage-1 gate's measurement and decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateDecision {
    /// Stereo pairs measured.
    pub pairs: usize,
    /// Pairs whose predicted VPs are more than `threshold_px` apart.
    pub over_threshold: usize,
    /// `over_threshold / pairs` (0 when there is no stereo pair).
    pub fraction: f64,
    /// The disparity threshold, px.
    pub threshold_px: f64,
    /// Stage 1 runs when `fraction > min_fraction`.
    pub min_fraction: f64,
    /// Mean VP disparity over the pairs, px.
    pub mean_disparity_px: f64,
    /// Whether stage 1 runs.
    pub adapt: bool,
    /// With `gate.horizon_fraction`: the fraction of images whose predicted VP row lies outside
    /// the horizon band (`null` when that test is off).
    #[serde(default)]
    pub outside_horizon_fraction: Option<f64>,
}

/// One stage-1 optimiser step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Step {
    /// 1-based step.
    pub step: usize,
    /// Total loss (disparity + the weighted tether, sharpness and border-tether terms).
    pub loss: f64,
    /// Mean L1 soft-argmax VP disparity of the batch, px.
    pub disparity_px: f64,
    /// Mean L1 distance of the batch's VPs from the source model's, px.
    pub tether_px: f64,
    /// Mean rise of the VP softmax entropy above the source model's, nats.
    pub sharpness_nats: f64,
    /// Mean L1 distance of the batch's two border points from the source model's, px.
    pub border_tether_px: f64,
    /// Mean distance of the batch's VP rows outside the horizon band, px.
    pub horizon_px: f64,
    /// Mean L1 distance of the batch's two soft intercepts from the source model's, px.
    #[serde(default)]
    pub intercept_tether_px: f64,
    /// Fraction of the batch's pairs whose soft-argmax VPs are over the gate threshold.
    pub fraction_over_threshold: f64,
}

/// Whether stage 1 ran, or why it was skipped; written in `report.json` as `ran` or the
/// reason's sentence ([`fmt::Display`], [`FromStr`] and serde use it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stage1Status {
    /// Stage 1 trained the decoder.
    Ran,
    /// Stage 1 did not run.
    Skipped(Stage1Skip),
}

/// Why stage 1 was skipped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stage1Skip {
    /// The target has no stereo pair.
    Monocular,
    /// `--method none`.
    MethodNone,
    /// `--method oracle` (stage 2 fine-tunes on the true labels).
    MethodOracle,
    /// The gate found the source model's VPs consistent enough (the gate's measurement).
    Gate {
        /// Fraction of the pairs over the threshold.
        fraction: f64,
        /// Pairs over the threshold.
        over_threshold: usize,
        /// Pairs measured.
        pairs: usize,
        /// The disparity threshold, px.
        threshold_px: f64,
        /// Stage 1 runs above this fraction.
        min_fraction: f64,
    },
    /// `stage1.steps` is 0.
    NoSteps,
}

const GATE_SKIP_PREFIX: &str = "stage 1 skipped: ";

impl fmt::Display for Stage1Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let skip = match self {
            Stage1Status::Ran => return f.write_str("ran"),
            Stage1Status::Skipped(skip) => skip,
        };
        match skip {
            Stage1Skip::Monocular => f.write_str("skipped: monocular target"),
            Stage1Skip::MethodNone => f.write_str("skipped: method none"),
            Stage1Skip::MethodOracle => {
                f.write_str("skipped: method oracle (stage 2 fine-tunes on the true labels)")
            }
            Stage1Skip::NoSteps => f.write_str("skipped: stage1.steps is 0"),
            Stage1Skip::Gate {
                fraction,
                over_threshold,
                pairs,
                threshold_px,
                min_fraction,
            } => write!(
                f,
                "{GATE_SKIP_PREFIX}{:.1} % of the pairs ({over_threshold} of {pairs}) have a VP \
                 disparity over {threshold_px} px, not more than {:.0} %",
                100.0 * fraction,
                100.0 * min_fraction
            ),
        }
    }
}

/// A sentence that is not a [`Stage1Status`]'s.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a stage-1 status")]
pub struct UnknownStage1Status(pub String);

impl FromStr for Stage1Status {
    type Err = UnknownStage1Status;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let skipped = |skip| Ok(Stage1Status::Skipped(skip));
        match s {
            "ran" => return Ok(Stage1Status::Ran),
            "skipped: monocular target" => return skipped(Stage1Skip::Monocular),
            "skipped: method none" => return skipped(Stage1Skip::MethodNone),
            "skipped: method oracle (stage 2 fine-tunes on the true labels)" => {
                return skipped(Stage1Skip::MethodOracle);
            }
            "skipped: stage1.steps is 0" => return skipped(Stage1Skip::NoSteps),
            _ => {}
        }
        let unknown = || UnknownStage1Status(s.to_string());
        let gate = parse_gate_skip(s).ok_or_else(unknown)?;
        // Only a sentence that `Display` writes back unchanged.
        if gate.to_string() != s {
            return Err(unknown());
        }
        Ok(gate)
    }
}

/// The values of a gate skip's sentence (see [`Stage1Status`]'s `Display`).
fn parse_gate_skip(s: &str) -> Option<Stage1Status> {
    let rest = s.strip_prefix(GATE_SKIP_PREFIX)?;
    let (percent, rest) = rest.split_once(" % of the pairs (")?;
    let (over_threshold, rest) = rest.split_once(" of ")?;
    let (pairs, rest) = rest.split_once(") have a VP disparity over ")?;
    let (threshold_px, rest) = rest.split_once(" px, not more than ")?;
    let min_percent = rest.strip_suffix(" %")?;
    Some(Stage1Status::Skipped(Stage1Skip::Gate {
        fraction: percent.parse::<f64>().ok()? / 100.0,
        over_threshold: over_threshold.parse().ok()?,
        pairs: pairs.parse().ok()?,
        threshold_px: threshold_px.parse().ok()?,
        min_fraction: min_percent.parse::<f64>().ok()? / 100.0,
    }))
}

impl Serialize for Stage1Status {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Stage1Status {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let text = String::deserialize(deserializer)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

/// Stage 1 as run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Report {
    /// Whether it ran, or why it was skipped.
    pub status: Stage1Status,
    /// Per step.
    pub steps: Vec<Stage1Step>,
    /// The gate's measurement on the adapted network (decoded VPs), when stage 1 ran.
    pub after: Option<GateDecision>,
    /// Spread (standard deviation of u, px) of the predicted left VPs over the pairs, before and
    /// after stage 1: a collapse to one point for every image shows as a spread near 0.
    pub vp_spread_px: [f64; 2],
    /// Mean distance (px) of the adapted left VPs from the source model's.
    pub vp_shift_px: f64,
    /// With `stage1.border_reference = best_fit`: each tether reference stage 1 ran with, the
    /// prior fit of its result and which one the run kept (empty otherwise).
    #[serde(default)]
    pub border_candidates: Vec<BorderCandidate>,
    /// Seconds.
    pub seconds: f64,
}

/// Pseudo-label counts of one stage-2 iteration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelCounts {
    /// Pairs considered.
    pub pairs: usize,
    /// Pairs whose left image alone was accepted.
    pub left_only: usize,
    /// Pairs whose right image alone was accepted.
    pub right_only: usize,
    /// Pairs with both images accepted.
    pub both: usize,
    /// Labels completed on the mate image through the prior.
    pub transferred: usize,
    /// Images with a pseudo-label (predicted + transferred).
    pub images: usize,
    /// Intercept labels over all labelled images (two per fully labelled image; one where the
    /// selection labelled a single intercept).
    #[serde(default)]
    pub intercepts: usize,
    /// Labelled images with a single intercept label.
    #[serde(default)]
    pub partial: usize,
    /// Images whose *left* intercept is labelled (image frame, before any flip). With
    /// `right_intercepts` this shows an intercept the prior never accepts: a network whose
    /// prediction of it does not move with the image between the two views (no stereo
    /// disparity) gets no label for it, and stage 2 then teaches that channel only through
    /// the flipped labels of the other one. Label-free, like every count here.
    #[serde(default)]
    pub left_intercepts: usize,
    /// Images whose *right* intercept is labelled.
    #[serde(default)]
    pub right_intercepts: usize,
    /// Intercept labels completed through the prior's base width from the pair's accepted
    /// intercept (`stage2.selection = intercept_width`); included in `intercepts` and the two
    /// per-intercept counts, not in [`LabelCounts::accepted_intercepts`].
    #[serde(default)]
    pub completed: usize,
    /// Pairs without any label.
    pub rejected: usize,
    /// Rejected pairs per violated constraint (a pair may count under several).
    pub rejections: BTreeMap<String, usize>,
    /// Selected images dropped because the codec cannot turn their label into target heatmaps
    /// (a row line that misses the image above the bottom row, a VP below it); not counted in
    /// `images`.
    #[serde(default)]
    pub unencodable: usize,
}

impl LabelCounts {
    /// The intercept labels the selection accepted itself (`intercepts` less the `completed`
    /// ones): the score of `stage2.keep = most_accepted`, so that completing an intercept does
    /// not count as the prior accepting it.
    pub fn accepted_intercepts(&self) -> usize {
        self.intercepts.saturating_sub(self.completed)
    }
}

/// One stage-2 iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IterationReport {
    /// 1-based iteration.
    pub iteration: usize,
    /// The pseudo-labels.
    pub counts: LabelCounts,
    /// Mean training loss per epoch.
    pub loss: Vec<f64>,
    /// Diagnostic only, computed only with `--diagnose-pseudo-labels` when the adapt split
    /// happens to be labelled: mean L1 (px) per keypoint of this iteration's pseudo-labels against
    /// the truth, over the labels the selection kept (never used for selection or training);
    /// `null` otherwise, and per keypoint when no label of it was kept.
    pub label_l1_px: Option<[Option<f64>; 3]>,
    /// Seconds.
    pub seconds: f64,
}

/// An evaluation on the `--eval` split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalPoint {
    /// `before`, `AdaBN`, `stage 1`, `iteration N`.
    pub after: String,
    /// Mean L1 per keypoint (VP, left, right), px.
    pub mean_l1_px: [f64; 3],
}

/// The weights a run kept (`stage2.keep`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeptStep {
    /// The step, named as in [`EvalPoint::after`] (`before`, `AdaBN`, `stage 1`, `iteration N`).
    pub step: String,
    /// Intercept labels the method's pseudo-label selection accepted with these weights
    /// ([`LabelCounts::intercepts`]; `None` when the rule is `last` and the last weights were not
    /// scored).
    pub labels_accepted: Option<usize>,
    /// Intercept labels accepted with each scored step's weights, in order: `(step, labels)`.
    pub scores: Vec<(String, usize)>,
}

/// `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptReport {
    /// Always [`REPORT_FORMAT`].
    pub format: String,
    /// The method.
    pub method: Method,
    /// The source checkpoint.
    pub source_checkpoint: String,
    /// The target dataset.
    pub target: String,
    /// Adapt pairs (frames of the `adapt` split).
    pub pairs: usize,
    /// Whether the target is stereo.
    pub stereo: bool,
    /// Notes (skipped stages, monocular target, early stop ...), in order.
    pub notes: Vec<String>,
    /// The gate on the source model (`null` for `none` / `oracle` / monocular targets).
    pub gate: Option<GateDecision>,
    /// Stage 1 (`null` until it is done).
    pub stage1: Option<Stage1Report>,
    /// Completed stage-2 iterations.
    pub iterations: Vec<IterationReport>,
    /// Why stage 2 stopped early, if it did.
    pub stopped: Option<String>,
    /// The step whose weights the run's `checkpoint/` holds, when stage 2 has finished.
    #[serde(default)]
    pub kept: Option<KeptStep>,
    /// Evaluations on `--eval` (empty without it).
    pub eval: Vec<EvalPoint>,
    /// The label-free fit of each step's predictions on the adapt pairs to the target's prior
    /// (`before`, `AdaBN`, `stage 1`, `iteration k`), in order.
    #[serde(default)]
    pub prior_fit: Vec<StepFit>,
    /// The label-free evidence per keypoint of each step's predictions on the adapt pairs
    /// (`before`, `AdaBN`, `stage 1`, `iteration k`), in order, whatever the keep rule.
    #[serde(default)]
    pub evidence: Vec<StepEvidence>,
    /// `stage2.keep = evidence`: each judged step, its evidence against its predecessor's, and
    /// whether and why it was kept.
    #[serde(default)]
    pub decisions: Vec<StepDecision>,
    /// The compositions the end-of-run transfer tried, in order (empty when it had nothing to
    /// give); the last one is step `transfer`'s.
    #[serde(default)]
    pub transfer: Vec<TransferTry>,
    /// Seconds: `encoding`, `stage1`, `stage2`, `eval`, `total`.
    pub timings: BTreeMap<String, f64>,
}

/// The evidence of one step ([`super::evidence::evidence`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepEvidence {
    /// The step whose weights predicted.
    pub step: String,
    /// The evidence.
    pub evidence: Evidence,
    /// Its per-keypoint score (VP, left, right), px.
    pub score: [f64; 3],
}

/// How well one step's predictions on the adapt pairs fit the target's geometric prior, without
/// labels: the residuals of the pseudo-label test read as distances
/// ([`adacrop_geometry::PseudoLabeler::misfit`]), px in the canonical frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepFit {
    /// The step whose weights predicted (`before`, `AdaBN`, `stage 1`, `iteration k`).
    pub step: String,
    /// Pairs measured.
    pub pairs: usize,
    /// Pairs whose predictions could not be brought to the canonical frame (no attitude from
    /// the VP); they count as the worst fit.
    pub unmapped: usize,
    /// Median over the pairs of the summed residuals (range + base width + disparity); `null`
    /// when half of the pairs or more are unmapped.
    pub median_px: Option<f64>,
    /// Mean over the pairs of the summed residuals, each capped at [`FIT_CAP_PX`] (an unmapped
    /// pair counts as the cap).
    pub mean_capped_px: f64,
    /// Medians over the mapped pairs of each residual: intercept range, base width, disparity.
    pub median_terms_px: [f64; 3],
}

/// One stage-1 run of `stage1.border_reference = best_fit`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BorderCandidate {
    /// The tethers' border reference (`adapted` or `source`).
    pub border_reference: String,
    /// The prior fit of the predictions after this stage-1 run.
    pub fit: Option<StepFit>,
    /// `stage2.keep = evidence`: the largest ratio over the keypoints of its evidence score to
    /// that of the model stage 1 started from ([`super::evidence::EvidenceRule::worst_ratio`]).
    #[serde(default)]
    pub worst_ratio: Option<f64>,
    /// Whether the run continued with it (the lowest worst ratio, or without it the lowest
    /// median misfit).
    pub chosen: bool,
}

/// The chosen border reference and every candidate's median prior misfit, e.g. `source
/// (adapted 272.8 px, source 140.5 px)`, or its worst evidence ratio (`adapted worst signal
/// x0.91`); `None` without candidates (a single reference).
pub fn border_choice(candidates: &[BorderCandidate]) -> Option<String> {
    let chosen = candidates.iter().find(|c| c.chosen)?;
    let each: Vec<String> = candidates
        .iter()
        .map(|c| {
            if let Some(r) = c.worst_ratio {
                return format!("{} worst signal x{r:.2}", c.border_reference);
            }
            let m = c.fit.as_ref().and_then(|f| f.median_px);
            format!(
                "{} {}",
                c.border_reference,
                m.map_or("unmeasured".into(), |m| format!("{m:.1} px"))
            )
        })
        .collect();
    Some(format!("{} ({})", chosen.border_reference, each.join(", ")))
}

/// A note when one intercept got no pseudo-label in any stage-2 iteration while the other did:
/// the selection never accepted the network's prediction of it on this target (under
/// `geometric`, typically a prediction that does not move between the two views, so the stereo
/// disparity test fails), and stage 2 trained that heatmap only through the flipped labels of
/// the other intercept (`flip`) or not at all. `None` when both intercepts were labelled at some
/// iteration, or neither was (the loop then stops with its own message), and when an
/// iteration's per-intercept counts do not add up to its intercept labels (an iteration
/// written before they were recorded, in a resumed run).
pub fn unlabelled_intercept_note(iterations: &[IterationReport], flip: bool) -> Option<String> {
    if iterations
        .iter()
        .any(|i| i.counts.left_intercepts + i.counts.right_intercepts != i.counts.intercepts)
    {
        return None;
    }
    let left: usize = iterations.iter().map(|i| i.counts.left_intercepts).sum();
    let right: usize = iterations.iter().map(|i| i.counts.right_intercepts).sum();
    let (missing, other, other_labels) = match (left, right) {
        (0, r) if r > 0 => ("left", "right", r),
        (l, 0) if l > 0 => ("right", "left", l),
        _ => return None,
    };
    let effect = if flip {
        format!("stage 2 trained it only through the flipped {other}-intercept labels")
    } else {
        "stage 2 did not train it".to_string()
    };
    Some(format!(
        "stage 2: the {missing} intercept got no pseudo-label in any of the {} iterations ({} \
         {other}-intercept labels in all): the selection never accepted the network's prediction \
         of it on this target, so {effect}",
        iterations.len(),
        other_labels
    ))
}

/// The cap on one pair's summed residuals in [`StepFit::mean_capped_px`], px.
pub const FIT_CAP_PX: f64 = 1000.0;

/// The before/after table (markdown), like the paper's Table I: mean L1 per keypoint before,
/// after each step, and the after/before ratio of the kept step (the last when none is
/// recorded).
pub fn table_markdown(report: &AdaptReport) -> String {
    let mut s = format!(
        "# Adaptation of `{}` to `{}` ({})\n\nMean L1 error per keypoint (px) on the evaluation split.\n\n",
        report.source_checkpoint, report.target, report.method
    );
    s.push_str("| Keypoint |");
    for p in &report.eval {
        s.push_str(&format!(" {} |", p.after));
    }
    s.push_str(" after / before |\n|---|");
    for _ in &report.eval {
        s.push_str("---:|");
    }
    s.push_str("---:|\n");
    for (k, name) in KEYPOINT_LABELS.iter().enumerate() {
        s.push_str(&format!("| {name} |"));
        for p in &report.eval {
            s.push_str(&format!(" {:.2} |", p.mean_l1_px[k]));
        }
        let kept = report
            .kept
            .as_ref()
            .and_then(|k| report.eval.iter().find(|p| p.after == k.step))
            .or(report.eval.last());
        match (report.eval.first(), kept) {
            (Some(a), Some(b)) if a.mean_l1_px[k] > 0.0 => {
                s.push_str(&format!(" {:.2} |\n", b.mean_l1_px[k] / a.mean_l1_px[k]))
            }
            _ => s.push_str(" - |\n"),
        }
    }
    if let Some(k) = &report.kept {
        s.push_str(&format!("\nThe run keeps the weights after **{}**", k.step));
        if let Some(n) = k.labels_accepted {
            s.push_str(&format!(
                " ({n} intercept labels accepted by the pseudo-label selection)"
            ));
        }
        s.push_str("; after / before is of that step.\n");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn border_choice_names_the_chosen_candidate_and_every_fit() {
        let fit = |m: Option<f64>| StepFit {
            step: "stage 1".into(),
            pairs: 4,
            unmapped: 0,
            median_px: m,
            mean_capped_px: 0.0,
            median_terms_px: [0.0; 3],
        };
        let c = |name: &str, m: Option<f64>, chosen: bool| BorderCandidate {
            border_reference: name.into(),
            fit: Some(fit(m)),
            worst_ratio: None,
            chosen,
        };
        assert_eq!(border_choice(&[]), None);
        assert_eq!(
            border_choice(&[
                c("adapted", Some(272.81), false),
                c("source", Some(140.5), true)
            ])
            .as_deref(),
            Some("source (adapted 272.8 px, source 140.5 px)")
        );
        assert_eq!(
            border_choice(&[c("adapted", None, true), c("source", None, false)]).as_deref(),
            Some("adapted (adapted unmeasured, source unmeasured)")
        );
    }

    #[test]
    fn stage1_status_sentences_round_trip() -> Result<(), Box<dyn std::error::Error>> {
        let gate = |fraction: f64, over: usize, pairs: usize| {
            Stage1Status::Skipped(Stage1Skip::Gate {
                fraction,
                over_threshold: over,
                pairs,
                threshold_px: 10.0,
                min_fraction: 0.5,
            })
        };
        for (status, text) in [
            (Stage1Status::Ran, "ran"),
            (
                Stage1Status::Skipped(Stage1Skip::Monocular),
                "skipped: monocular target",
            ),
            (
                Stage1Status::Skipped(Stage1Skip::MethodNone),
                "skipped: method none",
            ),
            (
                Stage1Status::Skipped(Stage1Skip::MethodOracle),
                "skipped: method oracle (stage 2 fine-tunes on the true labels)",
            ),
            (
                Stage1Status::Skipped(Stage1Skip::NoSteps),
                "skipped: stage1.steps is 0",
            ),
            (
                gate(0.0, 0, 12),
                "stage 1 skipped: 0.0 % of the pairs (0 of 12) have a VP disparity over 10 px, \
                 not more than 50 %",
            ),
            (
                gate(1.0 / 3.0, 4, 12),
                "stage 1 skipped: 33.3 % of the pairs (4 of 12) have a VP disparity over 10 px, \
                 not more than 50 %",
            ),
        ] {
            assert_eq!(status.to_string(), text);
            let back: Stage1Status = text.parse()?;
            assert_eq!(back.to_string(), text);
            let json = serde_json::to_string(&status)?;
            assert_eq!(json, serde_json::to_string(text)?);
            assert_eq!(
                serde_json::from_str::<Stage1Status>(&json)?.to_string(),
                text
            );
        }
        for bad in [
            "",
            "skipped",
            "stage 1 skipped: 33.33 % of the pairs (4 of 12) have a VP disparity over 10 px, \
             not more than 50 %",
            "stage 1 skipped: x % of the pairs (4 of 12) have a VP disparity over 10 px, not \
             more than 50 %",
        ] {
            assert!(bad.parse::<Stage1Status>().is_err(), "{bad}");
        }
        Ok(())
    }

    #[test]
    fn unlabelled_intercept_note_names_the_intercept_never_labelled() {
        let it = |k: usize, left: usize, right: usize| IterationReport {
            iteration: k,
            counts: LabelCounts {
                intercepts: left + right,
                left_intercepts: left,
                right_intercepts: right,
                ..LabelCounts::default()
            },
            loss: vec![1.0],
            label_l1_px: None,
            seconds: 0.0,
        };
        let note = unlabelled_intercept_note(&[it(1, 0, 14), it(2, 0, 8)], true);
        assert_eq!(
            note.as_deref(),
            Some(
                "stage 2: the left intercept got no pseudo-label in any of the 2 iterations (22 \
                 right-intercept labels in all): the selection never accepted the network's \
                 prediction of it on this target, so stage 2 trained it only through the \
                 flipped right-intercept labels"
            )
        );
        let note = unlabelled_intercept_note(&[it(1, 3, 0)], false).unwrap_or_default();
        assert!(
            note.contains("the right intercept got no pseudo-label"),
            "{note}"
        );
        assert!(note.ends_with("stage 2 did not train it"), "{note}");
        // Labelled at some iteration, or neither ever labelled: no note.
        assert_eq!(
            unlabelled_intercept_note(&[it(1, 0, 5), it(2, 1, 5)], true),
            None
        );
        assert_eq!(unlabelled_intercept_note(&[it(1, 0, 0)], true), None);
        assert_eq!(unlabelled_intercept_note(&[], true), None);
        // An iteration recorded before the per-intercept counts existed (its labels load as
        // left 0, right 0) says nothing about which intercept was labelled: no note.
        let mut old = it(1, 0, 0);
        old.counts.intercepts = 12;
        assert_eq!(unlabelled_intercept_note(&[old, it(2, 0, 14)], true), None);
    }
}
