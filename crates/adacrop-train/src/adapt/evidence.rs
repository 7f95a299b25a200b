//! Label-free evidence per keypoint (VP, left intercept, right intercept) of a model's
//! predictions on the target's adapt pairs, and the keep rule that compares a step with its
//! predecessor by it (`stage2.keep = evidence`).
//!
//! Each signal is a median over the pairs (robust to the few pairs a model gets badly wrong),
//! in pixels, lower is better, and none of the intercept signals goes through the pose that the
//! VP implies, so a wrong VP does not inflate them:
//!
//! * **VP stereo disparity**: `|VP_left - VP_right|`. The VP is a point at infinity, so in a
//!   rectified pair its two projections coincide (the paper's stage-1 loss).
//! * **Flip consistency** (each keypoint): the model predicts the mirrored image; mirrored back
//!   (`u -> W - 1 - u`, left and right intercepts swapped) it should give the same keypoints.
//!   Taken on the left and right images of every pair.
//! * **Intercept disparity** (each intercept): both intercepts lie on the bottom row, where the
//!   ground plane is at the same depth in both rectified images, so `u_left_image - u_right_image`
//!   is the prior's canonical intercept disparity (`fx B / Z` of the bottom row) at any lateral
//!   offset and heading; the misfit is `|(u_L - u_R) - d_prior|`.
//! * **Base width**: `|(u_right - u_left) - W_prior|` in the left image (the canonical base
//!   width; heading and roll change it a little).
//! * **Canonical base width**: the same test in the canonical frame, after the pair's attitude
//!   (roll from the IMU, pitch and heading from the VP) is removed: the base-width term of the
//!   geometric prior's misfit ([`PseudoLabeler::misfit`]), summed over the pair's images; a pair
//!   that cannot be brought to the canonical frame counts as [`UNMAPPED_PX`].
//!
//! The per-keypoint **score** that says whether a step is *better* ([`Evidence::score`]) is the VP
//! stereo disparity for the VP and the sum of the two base widths (image + canonical) for each
//! intercept. Whether a step is *worse* is decided per **signal** ([`Evidence::signals`]): each of
//! a keypoint's signals — for an intercept the image base width, the canonical base width and
//! that intercept's own disparity — vetoes the step when it rises. A sum alone lets one width fall
//! while the other rises, and a width shared by both intercepts lets a step that helps one
//! intercept hurt the other; the veto per signal and per side closes both.
//!
//! Flip consistency is a veto signal of every keypoint too ([`EvidenceRule::flip_veto`], on by
//! default), not a score: it ranks the true error weakly (docs/results.md), but it bounds it from
//! below. For an image `x`, its mirror `Mx` and a model `f`, `|f(x) - M f(Mx)|` is at most the
//! error on `x` plus the error on `Mx` (triangle inequality), so a median flip inconsistency of
//! `F` px means a median error of at least `F / 2` px on the target's images or their mirrors,
//! which are equally plausible fields. A step that raises it has made the model worse on one of
//! the two, whatever the stereo signals say: stage 1 can lower the VP disparity by moving the
//! VPs of both views together to one spot away from the centre column, which no stereo signal
//! sees and the flip inconsistency does. A monocular target judges its VP by flip consistency
//! and its intercepts by the image-frame base width (and their flip).
//!
//! **Transfer** ([`EvidenceRule::vp_transfer`], [`EvidenceRule::intercept_transfer`]): a step
//! undone as a whole may still give a keypoint whose own signals got better
//! ([`EvidenceRule::donor`]): its VP when the VP disparity fell by `min_better` and the VP flip
//! rose by at most `vp_donor_max_flip_rise`; an intercept when that intercept's stereo disparity
//! fell by `min_better` and its flip rose by at most `intercept_donor_max_flip_rise`. The run
//! then composes the kept model with those keypoints and keeps the composition when each
//! transferred keypoint is still a donor's for the kept model by the composition's own evidence
//! ([`EvidenceRule::judge_transfer`]). Every other keypoint of the composition is the kept
//! model's, bit for bit, so it is not judged again; nor is the canonical base width, which goes
//! through the VP. A composition that fails is tried again without the parts that failed
//! (`report.json`'s `transfer` lists the tries, [`TransferTry`]).

use adacrop_geometry::{KeypointTriple, PseudoLabeler, StereoKeypoints};
use serde::{Deserialize, Serialize};

use super::stage2::TargetPair;

/// Keypoint names in channel order.
pub const KEYPOINTS: [&str; 3] = ["VP", "left", "right"];

/// The label-free evidence of one model on the adapt pairs (medians over the pairs, px).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Evidence {
    /// Median `|VP_left - VP_right|` over the stereo pairs (`None`: monocular).
    pub vp_disparity_px: Option<f64>,
    /// Median flip inconsistency per keypoint (VP, left, right) over every adapt image.
    pub flip_px: [f64; 3],
    /// Median `|(u_L - u_R) - d_prior|` per intercept (left, right) over the stereo pairs
    /// (`None`: monocular or no stereo prior).
    pub intercept_disparity_px: Option<[f64; 2]>,
    /// Median `|(u_right - u_left) - W_prior|` in the left images.
    pub base_width_px: f64,
    /// Median over the pairs of the canonical base-width misfit (`None`: monocular).
    #[serde(default)]
    pub canonical_base_width_px: Option<f64>,
}

/// What an adapt pair that cannot be brought to the canonical frame (no attitude from its VP)
/// counts as in the canonical base width, px.
pub const UNMAPPED_PX: f64 = 1000.0;

impl Evidence {
    /// The per-keypoint score the keep rule compares (VP, left, right; px, lower is better).
    pub fn score(&self) -> [f64; 3] {
        let vp = self.vp_disparity_px.unwrap_or(self.flip_px[0]);
        let width = self.base_width_px + self.canonical_base_width_px.unwrap_or(0.0);
        [vp, width, width]
    }

    /// The signals that can veto a step for keypoint `k` (0 VP, 1 left, 2 right): name and
    /// value (px, lower is better). The VP: its stereo disparity (flip consistency when
    /// monocular). An intercept: the image and canonical base widths and its own intercept
    /// disparity, where the target has them.
    pub fn signals(&self, k: usize) -> Vec<(&'static str, f64)> {
        if k == 0 {
            return vec![match self.vp_disparity_px {
                Some(d) => ("stereo disparity", d),
                None => ("flip consistency", self.flip_px[0]),
            }];
        }
        let mut out = vec![("base width", self.base_width_px)];
        if let Some(w) = self.canonical_base_width_px {
            out.push(("canonical base width", w));
        }
        if let Some(d) = self.intercept_disparity_px {
            out.push(("intercept disparity", d[k - 1]));
        }
        out
    }
}

/// The median of the finite values (`0` when there is none: no evidence either way).
fn median(mut values: Vec<f64>) -> f64 {
    values.retain(|v| v.is_finite());
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The evidence of `plain[row]` (predictions of each adapt image) and `mirrored[row]` (the
/// predictions of each mirrored image, already mirrored back: `flip_triple_horizontal`), with
/// the target's prior test `labeler`.
pub fn evidence(
    labeler: &PseudoLabeler,
    pairs: &[TargetPair],
    plain: &[KeypointTriple],
    mirrored: &[KeypointTriple],
) -> Evidence {
    let prior = labeler.prior();
    let mut flip: [Vec<f64>; 3] = Default::default();
    for (p, m) in plain.iter().zip(mirrored) {
        for (k, (a, b)) in p.to_array().iter().zip(m.to_array()).enumerate() {
            flip[k].push(distance(*a, b));
        }
    }
    let mut vp = Vec::new();
    let mut disparity: [Vec<f64>; 2] = Default::default();
    let mut width = Vec::new();
    let mut canonical = Vec::new();
    for pair in pairs {
        let l = &plain[pair.left];
        width.push((l.right_intercept[0] - l.left_intercept[0] - prior.base_width_px).abs());
        let Some(r) = pair.right.map(|r| &plain[r]) else {
            continue;
        };
        vp.push(distance(l.vanishing_point, r.vanishing_point));
        if let Some(d) = prior.intercept_disparity_px {
            disparity[0].push((l.left_intercept[0] - r.left_intercept[0] - d).abs());
            disparity[1].push((l.right_intercept[0] - r.right_intercept[0] - d).abs());
        }
        let stereo = StereoKeypoints {
            left: *l,
            right: Some(*r),
        };
        let misfit = labeler.misfit(&labeler.select(&stereo, pair.roll));
        canonical.push(
            misfit
                .map(|m| m.base_width_px)
                .filter(|w| w.is_finite())
                .unwrap_or(UNMAPPED_PX),
        );
    }
    let stereo = !vp.is_empty();
    Evidence {
        vp_disparity_px: stereo.then(|| median(vp)),
        flip_px: flip.map(median),
        intercept_disparity_px: (stereo && prior.intercept_disparity_px.is_some())
            .then(|| disparity.map(median)),
        base_width_px: median(width),
        canonical_base_width_px: stereo.then(|| median(canonical)),
    }
}

/// The keep rule's thresholds (`stage2.evidence`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvidenceRule {
    /// A step is rejected when any veto signal of any keypoint ([`Evidence::signals`]) rises by
    /// more than this fraction of its predecessor's value (and by more than `slack_px`).
    pub max_worse: f64,
    /// A step is kept only when at least one keypoint's score falls by at least this fraction.
    pub min_better: f64,
    /// Score changes smaller than this (px) count as no change (medians of a few dozen pairs
    /// move by a pixel between equivalent models).
    pub slack_px: f64,
    /// Each keypoint's flip consistency is one of its veto signals (see the module docs). `false`
    /// gives the rule without it (the VP of a monocular target is still judged by flip).
    pub flip_veto: bool,
    /// VP transfer: a step undone by the rule whose VP was better by the evidence
    /// ([`EvidenceRule::vp_donor`]) may still give the VP. At the end of the run the kept
    /// model is composed with that step's VP (a decoder with a VP trunk) when that VP is still
    /// better than the kept model's ([`EvidenceRule::judge_transfer`]). Stereo targets only.
    pub vp_transfer: bool,
    /// VP transfer: the largest rise of the VP's flip inconsistency a donor may have, as a
    /// fraction of the kept model's (rises within `slack_px` count as none).
    pub vp_donor_max_flip_rise: f64,
    /// Intercept transfer: the same for each intercept on its own
    /// ([`EvidenceRule::intercept_donor`]: its stereo disparity against the prior's fell by
    /// `min_better`). Stereo targets with a prior intercept disparity only.
    pub intercept_transfer: bool,
    /// Intercept transfer: the largest rise of the intercept's flip inconsistency a donor may
    /// have, as a fraction of the kept model's (rises within `slack_px` count as none).
    pub intercept_donor_max_flip_rise: f64,
    /// A kept step gives only the keypoints whose score did not rise
    /// ([`EvidenceRule::holds`]): a keypoint whose score rose, even within `slack_px`, keeps
    /// the weights it had before the step, composed into the kept model at the end of the run
    /// (as a transfer). Stereo targets only.
    pub hold_unimproved: bool,
}

impl Default for EvidenceRule {
    fn default() -> Self {
        Self {
            max_worse: 0.0,
            min_better: 0.15,
            slack_px: 0.5,
            flip_veto: true,
            vp_transfer: true,
            vp_donor_max_flip_rise: 0.5,
            intercept_transfer: true,
            intercept_donor_max_flip_rise: 1.0,
            hold_unimproved: true,
        }
    }
}

/// Where a keypoint of a transfer's composition comes from ([`EvidenceRule::judge_transfer`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Part {
    /// The kept model's own.
    Kept,
    /// Held at its weights before a kept step that did not improve it (`hold_unimproved`).
    Held,
    /// An undone step's, replacing the weights whose evidence is `replaces` (the kept model's,
    /// or the held weights').
    Donor {
        /// The evidence of the weights the donor replaces for this keypoint.
        replaces: Evidence,
    },
}

/// Whether a step is kept, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Verdict {
    /// The step's weights replace its predecessor's.
    pub kept: bool,
    /// One line: which keypoints got better or worse by the evidence, and by how much.
    pub why: String,
}

impl EvidenceRule {
    /// The largest ratio over the keypoints and their veto signals of a step's value to its
    /// predecessor's (each denominator at least `slack_px`): below 1 every signal of every
    /// keypoint got better by the evidence.
    pub fn worst_ratio(&self, before: &Evidence, after: &Evidence) -> f64 {
        (0..3)
            .flat_map(|k| {
                self.veto_signals(before, k)
                    .into_iter()
                    .zip(self.veto_signals(after, k))
            })
            .map(|((_, b), (_, a))| a.max(0.0) / b.max(self.slack_px))
            .fold(f64::NEG_INFINITY, |m, r| {
                if r.is_nan() { f64::INFINITY } else { m.max(r) }
            })
    }

    /// The signals that can veto a step for keypoint `k` under this rule: the evidence's own
    /// ([`Evidence::signals`]) and, with `flip_veto`, the keypoint's flip consistency (once: a
    /// monocular VP is already judged by it).
    pub fn veto_signals(&self, evidence: &Evidence, k: usize) -> Vec<(&'static str, f64)> {
        let mut out = evidence.signals(k);
        let judged_by_flip = k == 0 && evidence.vp_disparity_px.is_none();
        if self.flip_veto && !judged_by_flip {
            out.push(("flip consistency", evidence.flip_px[k]));
        }
        out
    }

    /// Whether a model with evidence `donor` may give its VP to a model with evidence `kept`
    /// (`vp_transfer` aside): stereo evidence on both, the VP's stereo disparity lower by at least
    /// `min_better` (and `slack_px`), and the VP's flip inconsistency risen by at most
    /// `vp_donor_max_flip_rise` of the kept model's (or `slack_px`). The intercepts' evidence is
    /// not looked at: the composition keeps `kept`'s intercepts, bit for bit.
    pub fn vp_donor(&self, kept: &Evidence, donor: &Evidence) -> bool {
        let (Some(b), Some(a)) = (kept.vp_disparity_px, donor.vp_disparity_px) else {
            return false;
        };
        self.fell_enough(b, a)
            && self.flip_bounded(
                kept.flip_px[0],
                donor.flip_px[0],
                self.vp_donor_max_flip_rise,
            )
    }

    /// Whether a model with evidence `donor` may give intercept `side` (0 left, 1 right) to a
    /// model with evidence `kept` (`intercept_transfer` aside): stereo intercept evidence on
    /// both, that intercept's disparity lower by at least `min_better` (and `slack_px`), and its
    /// flip inconsistency risen by at most `intercept_donor_max_flip_rise` of the kept model's (or
    /// `slack_px`). The base widths, shared by both intercepts, are not looked at.
    pub fn intercept_donor(&self, side: usize, kept: &Evidence, donor: &Evidence) -> bool {
        let (Some(b), Some(a)) = (kept.intercept_disparity_px, donor.intercept_disparity_px) else {
            return false;
        };
        side < 2
            && self.fell_enough(b[side], a[side])
            && self.flip_bounded(
                kept.flip_px[side + 1],
                donor.flip_px[side + 1],
                self.intercept_donor_max_flip_rise,
            )
    }

    /// Whether keypoint `k` (0 VP, 1 left, 2 right) of a model with evidence `donor` may be
    /// transferred to a model with evidence `kept` under this rule: [`Self::vp_donor`] with
    /// `vp_transfer`, [`Self::intercept_donor`] with `intercept_transfer`.
    pub fn donor(&self, k: usize, kept: &Evidence, donor: &Evidence) -> bool {
        match k {
            0 => self.vp_transfer && self.vp_donor(kept, donor),
            1 | 2 => self.intercept_transfer && self.intercept_donor(k - 1, kept, donor),
            _ => false,
        }
    }

    /// The signal a donor of keypoint `k` is ranked by (lower is better): the VP's stereo
    /// disparity, an intercept's own disparity.
    pub fn donor_signal(k: usize, evidence: &Evidence) -> Option<f64> {
        match k {
            0 => evidence.vp_disparity_px,
            1 | 2 => evidence.intercept_disparity_px.map(|d| d[k - 1]),
            _ => None,
        }
    }

    /// Whether keypoint `k` (0 VP, 1 left, 2 right) is held at its weights before a kept step
    /// (`hold_unimproved`): stereo evidence on both and the keypoint's score
    /// ([`Evidence::score`]) higher after (`after`) than before (`held`, the evidence of the
    /// weights the keypoint has before the step). The keep rule lets a score rise within
    /// `slack_px`; such a keypoint has no evidence of being better, so the step does not get it.
    pub fn holds(&self, k: usize, held: &Evidence, after: &Evidence) -> bool {
        let stereo = held.vp_disparity_px.is_some() && after.vp_disparity_px.is_some();
        let (Some(b), Some(a)) = (held.score().get(k).copied(), after.score().get(k).copied())
        else {
            return false;
        };
        self.hold_unimproved && stereo && (a > b || a.is_nan())
    }

    /// How several donors of keypoint `k` are ranked (lower is better): the larger of the
    /// keypoint's stereo signal ([`Self::donor_signal`]) and its flip inconsistency. Each is at
    /// most the sum of two errors of the keypoint (the two views, or an image and its mirror),
    /// so the larger is the tighter lower bound on the error; a step that brings the VPs of both
    /// views together at one wrong spot lowers the first and not the second.
    pub fn donor_rank(k: usize, evidence: &Evidence) -> Option<f64> {
        let flip = *evidence.flip_px.get(k)?;
        Self::donor_signal(k, evidence).map(|s| s.max(flip))
    }

    /// A value fell from `before` to `after` by more than `slack_px` and by `min_better`.
    fn fell_enough(&self, before: f64, after: f64) -> bool {
        let fell = before - after;
        after.is_finite()
            && fell > self.slack_px
            && fell / before.max(self.slack_px) >= self.min_better
    }

    /// A flip inconsistency rose from `before` to `after` by at most `max_rise` of `before` (or
    /// `slack_px`).
    fn flip_bounded(&self, before: f64, after: f64, max_rise: f64) -> bool {
        let rise = after - before;
        after.is_finite() && (rise <= self.slack_px || rise / before.max(self.slack_px) <= max_rise)
    }

    /// The decision on a transfer: the composition (`composed`) replaces the kept model (`kept`)
    /// when each of its keypoints from elsewhere ([`Part`]) is as the rule says: a donor's
    /// keypoint is a donor's for the weights it replaces ([`Self::donor`] against their
    /// evidence, the kept model's or the held weights'), a held keypoint's score is below the
    /// kept model's, and with an intercept from elsewhere the image base width has not risen
    /// (beyond `max_worse` and `slack_px`). All by the composition's own evidence. Nothing else
    /// is judged: the other keypoints are unchanged, and the canonical base width goes through
    /// the VP.
    ///
    /// Also returns, per keypoint, whether its part passed (a kept model's keypoint always
    /// does; a risen base width fails every intercept from elsewhere), so that a caller can
    /// try again without the parts that failed.
    pub fn judge_transfer(
        &self,
        kept: &Evidence,
        composed: &Evidence,
        parts: [Part; 3],
    ) -> (Verdict, [bool; 3]) {
        let value = |v: Option<f64>| match v {
            Some(v) => format!("{v:.1}"),
            None => "unmeasured".to_string(),
        };
        let mut lines = Vec::new();
        let mut passed = [true; 3];
        for (k, part) in parts.iter().enumerate() {
            let ok = match part {
                Part::Kept => continue,
                Part::Donor { replaces } => self.donor(k, replaces, composed),
                Part::Held => composed.score()[k] < kept.score()[k],
            };
            passed[k] = ok;
            let reference = match part {
                Part::Donor { replaces } => *replaces,
                _ => *kept,
            };
            let what = match (part, k) {
                (Part::Held, 0) => "held, stereo disparity",
                (Part::Held, _) => "held, base widths",
                (_, 0) => "stereo disparity",
                _ => "intercept disparity",
            };
            let (before, after) = match part {
                Part::Held => (Some(kept.score()[k]), Some(composed.score()[k])),
                _ => (
                    Self::donor_signal(k, &reference),
                    Self::donor_signal(k, composed),
                ),
            };
            lines.push(format!(
                "{} {what} {} -> {} px, flip consistency {:.1} -> {:.1} px{}",
                KEYPOINTS[k],
                value(before),
                value(after),
                reference.flip_px[k],
                composed.flip_px[k],
                if ok { "" } else { " (not better)" }
            ));
        }
        // An intercept from elsewhere must not widen the image base width, the one signal of
        // the pair of intercepts that does not go through the VP.
        if parts[1] != Part::Kept || parts[2] != Part::Kept {
            let (b, a) = (kept.base_width_px, composed.base_width_px);
            let rose = self.rose(b, a) || a.is_nan();
            if rose {
                for k in 1..3 {
                    passed[k] &= parts[k] == Part::Kept;
                }
            }
            lines.push(format!(
                "base width {b:.1} -> {a:.1} px{}",
                if rose { " (worse)" } else { "" }
            ));
        }
        let others: Vec<&str> = (0..3)
            .filter(|&k| parts[k] == Part::Kept)
            .map(|k| KEYPOINTS[k])
            .collect();
        if !others.is_empty() {
            lines.push(format!("{} unchanged", others.join(" and ")));
        }
        let what = lines.join("; ");
        let all = parts.iter().any(|p| *p != Part::Kept) && passed.iter().all(|&p| p);
        let verdict = Verdict {
            kept: all,
            why: if all {
                format!("better by the evidence: {what}")
            } else {
                format!("not better by the evidence: {what}")
            },
        };
        (verdict, passed)
    }

    /// Whether a value that went from `before` to `after` rose beyond the rule's tolerance.
    fn rose(&self, before: f64, after: f64) -> bool {
        let change = after - before;
        change > self.slack_px && change / before.max(self.slack_px) > self.max_worse
    }

    /// Compare a step's evidence (`after`) with its predecessor's (`before`): rejected when any
    /// veto signal of any keypoint rose, kept when besides at least one keypoint's score fell by
    /// `min_better`.
    pub fn judge(&self, before: &Evidence, after: &Evidence) -> Verdict {
        let (b, a) = (before.score(), after.score());
        let mut worse = Vec::new();
        let mut better = Vec::new();
        for k in 0..3 {
            if !a[k].is_finite() {
                worse.push(format!("{} not finite", KEYPOINTS[k]));
                continue;
            }
            let signals = self.veto_signals(before, k);
            for ((name, vb), (_, va)) in signals.into_iter().zip(self.veto_signals(after, k)) {
                if !va.is_finite() {
                    worse.push(format!("{} {name} not finite", KEYPOINTS[k]));
                } else if self.rose(vb, va) {
                    worse.push(format!("{} {name} {vb:.1} -> {va:.1} px", KEYPOINTS[k]));
                }
            }
            let change = a[k] - b[k];
            if -change > self.slack_px && -change / b[k].max(self.slack_px) >= self.min_better {
                better.push(format!("{} {:.1} -> {:.1} px", KEYPOINTS[k], b[k], a[k]));
            }
        }
        if !worse.is_empty() {
            Verdict {
                kept: false,
                why: format!("worse by the evidence: {}", worse.join(", ")),
            }
        } else if better.is_empty() {
            Verdict {
                kept: false,
                why: "no keypoint better by the evidence".to_string(),
            }
        } else {
            Verdict {
                kept: true,
                why: format!("better by the evidence: {}", better.join(", ")),
            }
        }
    }
}

/// One judged step of a run (`report.json`'s `decisions`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepDecision {
    /// The step (`AdaBN`, `stage 1`, `iteration N`).
    pub step: String,
    /// The step it was compared with: the last kept one (`before` is the source model).
    pub predecessor: String,
    /// The predecessor's evidence.
    pub before: Evidence,
    /// The step's evidence.
    pub after: Evidence,
    /// The scores compared (VP, left, right), before and after.
    pub score_before: [f64; 3],
    /// See `score_before`.
    pub score_after: [f64; 3],
    /// Whether the step was kept, and why.
    pub verdict: Verdict,
}

/// One composition a transfer tried (`report.json`'s `transfer`, in order; the last one is
/// step `transfer`'s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransferTry {
    /// The step each keypoint (VP, left, right) comes from: the kept one, the step it is held
    /// at, or an undone donor.
    pub from: [String; 3],
    /// The composition's evidence.
    pub evidence: Evidence,
    /// Per keypoint, whether its part passed ([`EvidenceRule::judge_transfer`]).
    pub passed: [bool; 3],
    /// The decision on this composition.
    pub verdict: Verdict,
}

#[cfg(test)]
mod tests {
    use super::*;
    use adacrop_geometry::{GeometricPrior, PseudoLabelTolerances, Rig};

    fn labeler() -> PseudoLabeler {
        PseudoLabeler::new(&Rig::default_rig(), PseudoLabelTolerances::default())
            .unwrap_or_else(|e| panic!("{e}"))
    }

    fn triple(vp: [f64; 2], l: f64, r: f64) -> KeypointTriple {
        KeypointTriple {
            vanishing_point: vp,
            left_intercept: [l, 223.0],
            right_intercept: [r, 223.0],
        }
    }

    fn mirror(t: &KeypointTriple) -> KeypointTriple {
        adacrop_data::flip_triple_horizontal(t, 320)
    }

    fn pairs(n: usize) -> Vec<TargetPair> {
        (0..n)
            .map(|i| TargetPair {
                frame: i,
                left: 2 * i,
                right: Some(2 * i + 1),
                roll: 0.0,
            })
            .collect()
    }

    /// `n` stereo pairs at the canonical attitude: the left images' intercepts `W` apart at
    /// lateral offsets of a few px, the right images' shifted by the prior's disparity, plus
    /// `vp_shift` at the right VP and `intercept_error` at the right intercepts.
    fn stereo(
        prior: &GeometricPrior,
        n: usize,
        vp_shift: f64,
        intercept_error: [f64; 2],
    ) -> Vec<KeypointTriple> {
        let d = prior.intercept_disparity_px.unwrap_or(0.0);
        let w = prior.base_width_px;
        let vp = prior.left.vanishing_point;
        (0..n)
            .flat_map(|i| {
                let l = 160.0 - w / 2.0 + i as f64;
                let left = triple(vp, l, l + w);
                let right = triple(
                    [vp[0] + vp_shift, vp[1]],
                    l - d + intercept_error[0],
                    l + w - d + intercept_error[1],
                );
                [left, right]
            })
            .collect()
    }

    #[test]
    fn consistent_predictions_have_no_misfit() {
        let labeler = labeler();
        let p = pairs(5);
        let plain = stereo(labeler.prior(), 5, 0.0, [0.0; 2]);
        let e = evidence(&labeler, &p, &plain, &plain);
        assert!(e.vp_disparity_px.is_some_and(|v| v < 1e-9));
        let d = e.intercept_disparity_px.unwrap_or([f64::NAN; 2]);
        assert!(d[0] < 1e-9 && d[1] < 1e-9, "{d:?}");
        assert!(e.base_width_px < 1e-9);
        assert!(e.canonical_base_width_px.is_some_and(|w| w < 0.5), "{e:?}");
        assert!(e.score().iter().all(|s| s.abs() < 0.5), "{:?}", e.score());
    }

    #[test]
    fn each_signal_measures_its_own_keypoint() {
        let labeler = labeler();
        let p = pairs(5);
        // VP disparity 6 px; the right image's right intercept 9 px off its disparity (so that
        // image's base width is 9 px off too).
        let plain = stereo(labeler.prior(), 5, 6.0, [0.0, 9.0]);
        // Flip: the mirrored model puts the VP 4 px to the side, the left intercept 3 px.
        let mirrored: Vec<_> = plain
            .iter()
            .map(|t| {
                let mut m = mirror(t);
                m.vanishing_point[0] += 4.0;
                m.right_intercept[0] += 3.0; // the mirror's right is the original's left
                mirror(&m)
            })
            .collect();
        let e = evidence(&labeler, &p, &plain, &mirrored);
        assert!((e.vp_disparity_px.unwrap_or(0.0) - 6.0).abs() < 1e-9);
        let d = e.intercept_disparity_px.unwrap_or([f64::NAN; 2]);
        assert!(d[0].abs() < 1e-9 && (d[1] - 9.0).abs() < 1e-9, "{d:?}");
        assert!((e.flip_px[0] - 4.0).abs() < 1e-9, "{:?}", e.flip_px);
        assert!((e.flip_px[1] - 3.0).abs() < 1e-9, "{:?}", e.flip_px);
        assert!(e.flip_px[2].abs() < 1e-9, "{:?}", e.flip_px);
        // The left images' widths are right; the right images' are 9 px off in the canonical
        // frame too (their small VP shift barely changes the attitude).
        assert!(e.base_width_px.abs() < 1e-9);
        let canonical = e.canonical_base_width_px.unwrap_or(f64::NAN);
        assert!((canonical - 9.0).abs() < 1.5, "{canonical}");
        let s = e.score();
        assert!((s[0] - 6.0).abs() < 1e-9, "{s:?}");
        assert_eq!(s[1], s[2]);
        assert!((s[1] - canonical).abs() < 1e-9);
    }

    #[test]
    fn a_wrong_vp_does_not_inflate_the_image_frame_intercept_signals() {
        let labeler = labeler();
        let p = pairs(4);
        let mut plain = stereo(labeler.prior(), 4, 0.0, [0.0; 2]);
        for t in &mut plain {
            t.vanishing_point[0] -= 60.0;
        }
        let e = evidence(&labeler, &p, &plain, &plain);
        let d = e.intercept_disparity_px.unwrap_or([f64::NAN; 2]);
        assert!(d[0] < 1e-9 && d[1] < 1e-9);
        assert!(e.base_width_px < 1e-9);
        // The canonical width goes through the attitude the VP implies: a 60 px VP error is a
        // heading of ~19 deg, which the canonical frame reads as a base-width error.
        assert!(e.canonical_base_width_px.is_some_and(|w| w > 1.0), "{e:?}");
    }

    #[test]
    fn monocular_targets_score_by_flip_and_the_image_frame_width() {
        let labeler = labeler();
        let p: Vec<TargetPair> = (0..3)
            .map(|i| TargetPair {
                frame: i,
                left: i,
                right: None,
                roll: 0.0,
            })
            .collect();
        let w = labeler.prior().base_width_px;
        let plain = vec![triple([160.0, 96.0], 20.0, 20.0 + w + 4.0); 3];
        let mirrored: Vec<_> = plain
            .iter()
            .map(|t| {
                let mut m = *t;
                m.vanishing_point[0] += 2.0;
                m
            })
            .collect();
        let e = evidence(&labeler, &p, &plain, &mirrored);
        assert_eq!(e.vp_disparity_px, None);
        assert_eq!(e.intercept_disparity_px, None);
        assert_eq!(e.canonical_base_width_px, None);
        let s = e.score();
        assert!(
            (s[0] - 2.0).abs() < 1e-9 && (s[1] - 4.0).abs() < 1e-9,
            "{s:?}"
        );
    }

    fn with_scores(vp: f64, width: f64) -> Evidence {
        Evidence {
            vp_disparity_px: Some(vp),
            flip_px: [0.0; 3],
            intercept_disparity_px: Some([0.0; 2]),
            base_width_px: width,
            canonical_base_width_px: Some(0.0),
        }
    }

    #[test]
    fn the_rule_keeps_only_a_step_better_on_one_keypoint_and_worse_on_none() {
        let rule = EvidenceRule::default();
        let before = with_scores(40.0, 20.0);
        // Better VP, intercepts unchanged: kept.
        let v = rule.judge(&before, &with_scores(10.0, 20.0));
        assert!(v.kept, "{}", v.why);
        assert!(v.why.contains("VP"), "{}", v.why);
        // Much better VP, but the intercepts' width 30 % worse: undone, and the reason names it.
        let v = rule.judge(&before, &with_scores(5.0, 26.0));
        assert!(!v.kept);
        assert!(
            v.why.contains("left") && v.why.contains("right"),
            "{}",
            v.why
        );
        // Any rise beyond the slack is worse (`max_worse` 0): undone.
        let v = rule.judge(&before, &with_scores(10.0, 20.6));
        assert!(!v.kept, "{}", v.why);
        // Changes inside the slack are no change: nothing better, undone.
        let v = rule.judge(&before, &with_scores(39.7, 19.8));
        assert!(!v.kept, "{}", v.why);
        assert!(v.why.contains("no keypoint better"), "{}", v.why);
        // Better by less than `min_better` (15 %) is not better.
        let v = rule.judge(&before, &with_scores(35.0, 20.0));
        assert!(!v.kept, "{}", v.why);
        // A non-finite score is never kept.
        let v = rule.judge(&before, &with_scores(f64::NAN, 1.0));
        assert!(!v.kept);
        // The worst ratio over the keypoints.
        let r = rule.worst_ratio(&before, &with_scores(10.0, 30.0));
        assert!((r - 1.5).abs() < 1e-12, "{r}");
    }

    fn intercepts(width: f64, canonical: f64, disparity: [f64; 2]) -> Evidence {
        Evidence {
            vp_disparity_px: Some(10.0),
            flip_px: [0.0; 3],
            intercept_disparity_px: Some(disparity),
            base_width_px: width,
            canonical_base_width_px: Some(canonical),
        }
    }

    #[test]
    fn each_signal_and_each_side_can_veto_a_step() {
        let rule = EvidenceRule::default();
        let before = intercepts(150.0, 450.0, [18.0, 18.0]);
        // The sum of the widths falls a lot (600 -> 440), but the image width rises: undone.
        let after = intercepts(190.0, 250.0, [18.0, 18.0]);
        assert!(after.score()[1] < 0.8 * before.score()[1]);
        let v = rule.judge(&before, &after);
        assert!(!v.kept, "{}", v.why);
        assert!(
            v.why.contains("left base width 150.0 -> 190.0"),
            "{}",
            v.why
        );
        // Both widths fall, the left intercept's disparity falls, the right one's rises: undone,
        // and only the right intercept is named.
        let after = intercepts(120.0, 300.0, [12.0, 20.0]);
        let v = rule.judge(&before, &after);
        assert!(!v.kept, "{}", v.why);
        assert!(v.why.contains("right intercept disparity"), "{}", v.why);
        assert!(!v.why.contains("left"), "{}", v.why);
        // Every signal falls or stays within the slack: kept.
        let after = intercepts(120.0, 300.0, [12.0, 18.3]);
        let v = rule.judge(&before, &after);
        assert!(v.kept, "{}", v.why);
        // The worst ratio is over the signals: the right disparity's 20 / 18.
        let r = rule.worst_ratio(&before, &intercepts(120.0, 300.0, [12.0, 20.0]));
        assert!((r - 20.0 / 18.0).abs() < 1e-12, "{r}");
    }

    /// A step may give its VP when the VP's disparity fell by `min_better` and its flip rose
    /// by at most `vp_donor_max_flip_rise`, whatever its intercepts did; never on a monocular
    /// target.
    #[test]
    fn a_vp_donor_needs_a_better_vp_disparity_and_a_bounded_vp_flip() {
        let rule = EvidenceRule::default();
        let at = |vp: f64, width: f64, flip: [f64; 3]| Evidence {
            flip_px: flip,
            ..with_scores(vp, width)
        };
        let kept = at(40.0, 20.0, [30.0, 10.0, 10.0]);
        // VP 40 -> 20 px, flip unchanged, intercepts much worse: undone as a step, yet a donor.
        let step = at(20.0, 80.0, [30.0, 60.0, 60.0]);
        assert!(!rule.judge(&kept, &step).kept);
        assert!(rule.vp_donor(&kept, &step));
        // Fell by less than `min_better` (15 %): not a donor.
        assert!(!rule.vp_donor(&kept, &at(35.0, 20.0, [30.0, 10.0, 10.0])));
        assert!(rule.vp_donor(&kept, &at(34.0, 20.0, [30.0, 10.0, 10.0])));
        // The VP's flip rose by more than `vp_donor_max_flip_rise` (half): not a donor; by
        // half or less: a donor.
        assert!(!rule.vp_donor(&kept, &at(20.0, 20.0, [45.1, 10.0, 10.0])));
        assert!(rule.vp_donor(&kept, &at(20.0, 20.0, [45.0, 10.0, 10.0])));
        let strict = EvidenceRule {
            vp_donor_max_flip_rise: 0.0,
            ..rule
        };
        assert!(!strict.vp_donor(&kept, &at(20.0, 20.0, [31.0, 10.0, 10.0])));
        // A rise within the slack is none.
        assert!(strict.vp_donor(&kept, &at(20.0, 20.0, [30.4, 10.0, 10.0])));
        let tiny = at(10.0, 20.0, [0.2, 10.0, 10.0]);
        assert!(strict.vp_donor(&tiny, &at(5.0, 20.0, [0.6, 10.0, 10.0])));
        // The transfer's verdict is the donor test on the composition's evidence, and says
        // what moved.
        let vp_only = [Part::Donor { replaces: kept }, Part::Kept, Part::Kept];
        let (v, passed) = rule.judge_transfer(&kept, &step, vp_only);
        assert!(v.kept, "{}", v.why);
        assert_eq!(passed, [true; 3]);
        assert!(
            v.why.contains("VP stereo disparity 40.0 -> 20.0 px")
                && v.why.contains("left and right unchanged"),
            "{}",
            v.why
        );
        let (v, passed) = rule.judge_transfer(&kept, &at(39.0, 20.0, [30.0, 10.0, 10.0]), vp_only);
        assert!(!v.kept && v.why.starts_with("not better"), "{}", v.why);
        assert_eq!(passed, [false, true, true]);
        assert!(!rule.judge_transfer(&kept, &step, [Part::Kept; 3]).0.kept);
        // `vp_transfer` off: no VP is a donor's.
        let off = EvidenceRule {
            vp_transfer: false,
            ..rule
        };
        assert!(rule.donor(0, &kept, &step) && !off.donor(0, &kept, &step));
        // Donors rank by the larger of their stereo signal and their flip: a VP disparity of
        // 20 px with a flip of 30 px ranks behind 25 px with 10 px.
        assert_eq!(EvidenceRule::donor_rank(0, &step), Some(30.0));
        let tight = at(25.0, 20.0, [10.0, 10.0, 10.0]);
        assert_eq!(EvidenceRule::donor_rank(0, &tight), Some(25.0));
        assert_eq!(EvidenceRule::donor_rank(3, &tight), None);
        // A VP disparity within the slack of zero change is no change.
        let small = at(0.8, 20.0, [30.0, 10.0, 10.0]);
        assert!(!rule.vp_donor(&small, &at(0.4, 20.0, [30.0, 10.0, 10.0])));
        // Monocular evidence, or a non-finite value, gives no VP.
        let mono = |e: Evidence| Evidence {
            vp_disparity_px: None,
            ..e
        };
        assert!(!rule.vp_donor(&mono(kept), &mono(step)));
        assert!(!rule.vp_donor(&kept, &mono(step)));
        assert!(!rule.vp_donor(&kept, &at(f64::NAN, 20.0, [30.0, 10.0, 10.0])));
        assert!(!rule.vp_donor(&kept, &at(20.0, 20.0, [f64::NAN, 10.0, 10.0])));
    }

    /// A step may give one intercept when that intercept's own disparity fell by `min_better`
    /// and its flip rose by at most `intercept_donor_max_flip_rise`, whatever the VP, the base
    /// widths and the other intercept did; never without stereo intercept evidence.
    #[test]
    fn an_intercept_donor_needs_its_own_disparity_better_and_a_bounded_flip() {
        let rule = EvidenceRule::default();
        let at = |disparity: [f64; 2], flip: [f64; 3]| Evidence {
            flip_px: flip,
            ..intercepts(100.0, 200.0, disparity)
        };
        let kept = at([20.0, 20.0], [10.0, 10.0, 10.0]);
        // Left 20 -> 12 px, right and base widths much worse: undone as a step, a left donor.
        let step = Evidence {
            base_width_px: 300.0,
            ..at([12.0, 40.0], [10.0, 10.0, 30.0])
        };
        assert!(!rule.judge(&kept, &step).kept);
        assert!(rule.intercept_donor(0, &kept, &step) && rule.donor(1, &kept, &step));
        assert!(!rule.intercept_donor(1, &kept, &step) && !rule.donor(2, &kept, &step));
        assert!(!rule.intercept_donor(2, &kept, &step));
        // Fell by less than `min_better` (15 %): not a donor.
        assert!(!rule.intercept_donor(0, &kept, &at([17.5, 20.0], [10.0; 3])));
        assert!(rule.intercept_donor(0, &kept, &at([17.0, 20.0], [10.0; 3])));
        // Its own flip more than doubled: not a donor; the other side's flip is not its.
        assert!(!rule.intercept_donor(1, &kept, &at([20.0, 12.0], [10.0, 10.0, 20.1])));
        assert!(rule.intercept_donor(1, &kept, &at([20.0, 12.0], [10.0, 40.0, 20.0])));
        let off = EvidenceRule {
            intercept_transfer: false,
            ..rule
        };
        assert!(!off.donor(1, &kept, &step));
        assert_eq!(EvidenceRule::donor_rank(1, &step), Some(12.0));
        assert_eq!(EvidenceRule::donor_rank(2, &step), Some(40.0));
        // The verdict judges the transferred sides by the composition's evidence, and the
        // composition's image base width.
        let donor = Part::Donor { replaces: kept };
        let (v, passed) = rule.judge_transfer(&kept, &step, [Part::Kept, donor, Part::Kept]);
        assert!(
            !v.kept && v.why.contains("base width 100.0 -> 300.0 px (worse)"),
            "{}",
            v.why
        );
        // A risen base width fails the intercept from elsewhere, not the kept VP.
        assert_eq!(passed, [true, false, true]);
        let vp_and_left = [Part::Donor { replaces: kept }, donor, Part::Kept];
        let (v, passed) = rule.judge_transfer(&kept, &step, vp_and_left);
        assert!(!v.kept && passed == [false, false, true], "{}", v.why);
        let step = Evidence {
            base_width_px: 100.4,
            ..step
        };
        let (v, passed) = rule.judge_transfer(&kept, &step, [Part::Kept, donor, Part::Kept]);
        assert!(v.kept, "{}", v.why);
        assert_eq!(passed, [true; 3]);
        assert!(
            v.why.contains("left intercept disparity 20.0 -> 12.0 px")
                && v.why.contains("VP and right unchanged"),
            "{}",
            v.why
        );
        let (v, passed) = rule.judge_transfer(&kept, &step, [Part::Kept, donor, donor]);
        assert!(!v.kept && v.why.contains("right intercept disparity 20.0 -> 40.0 px"));
        // Only the right failed: a caller may try again with the left alone.
        assert_eq!(passed, [true, true, false]);
        // No stereo intercept evidence, or a non-finite value: no donor.
        let mono = |e: Evidence| Evidence {
            intercept_disparity_px: None,
            ..e
        };
        assert!(!rule.intercept_donor(0, &mono(kept), &mono(step)));
        assert!(!rule.intercept_donor(0, &kept, &at([f64::NAN, 20.0], [10.0; 3])));
        assert!(!rule.intercept_donor(0, &kept, &at([12.0, 20.0], [10.0, f64::NAN, 10.0])));
    }

    /// A kept step whose VP score rose within the slack leaves the VP held at its weights
    /// before; a score that fell or stayed is the step's; never on a monocular target or with
    /// `hold_unimproved` off. A composition with the held VP is kept when its VP score is below
    /// the kept model's.
    #[test]
    fn a_keypoint_whose_score_rose_within_the_slack_is_held() {
        let rule = EvidenceRule::default();
        let before = with_scores(4.3, 260.0);
        let after = with_scores(4.5, 217.0);
        assert!(
            rule.judge(&before, &after).kept,
            "the rise is within the slack"
        );
        assert!(rule.holds(0, &before, &after));
        assert!(!rule.holds(1, &before, &after) && !rule.holds(2, &before, &after));
        assert!(!rule.holds(0, &before, &with_scores(4.3, 217.0)));
        assert!(!rule.holds(3, &before, &after));
        let off = EvidenceRule {
            hold_unimproved: false,
            ..rule
        };
        assert!(!off.holds(0, &before, &after));
        let mono = |e: Evidence| Evidence {
            vp_disparity_px: None,
            ..e
        };
        assert!(!rule.holds(0, &mono(before), &mono(after)));
        // The composition: VP from the held weights, intercepts the kept model's.
        let composed = with_scores(4.3, 217.0);
        let (v, passed) =
            rule.judge_transfer(&after, &composed, [Part::Held, Part::Kept, Part::Kept]);
        assert!(v.kept, "{}", v.why);
        assert_eq!(passed, [true; 3]);
        assert!(
            v.why.contains("VP held, stereo disparity 4.5 -> 4.3 px"),
            "{}",
            v.why
        );
        let (v, passed) = rule.judge_transfer(&after, &after, [Part::Held, Part::Kept, Part::Kept]);
        assert!(!v.kept, "{}", v.why);
        assert_eq!(passed, [false, true, true]);
    }

    #[test]
    fn a_rising_flip_inconsistency_vetoes_a_step_the_stereo_signals_call_better() {
        let rule = EvidenceRule::default();
        let flips = |vp: f64, flip: [f64; 3]| Evidence {
            flip_px: flip,
            ..with_scores(vp, 20.0)
        };
        let before = flips(40.0, [50.0, 30.0, 30.0]);
        // The VP's disparity falls 4x and no stereo signal rises, but the VP's flip
        // inconsistency quadruples: undone, naming it.
        let after = flips(10.0, [200.0, 25.0, 25.0]);
        let v = rule.judge(&before, &after);
        assert!(!v.kept, "{}", v.why);
        assert!(
            v.why.contains("VP flip consistency 50.0 -> 200.0"),
            "{}",
            v.why
        );
        assert!((rule.worst_ratio(&before, &after) - 4.0).abs() < 1e-12);
        // An intercept's flip alone vetoes too, and only that side is named.
        let v = rule.judge(&before, &flips(10.0, [40.0, 25.0, 36.0]));
        assert!(!v.kept, "{}", v.why);
        assert!(v.why.contains("right flip consistency"), "{}", v.why);
        assert!(!v.why.contains("left"), "{}", v.why);
        // Flips that fall (or rise within the slack) let the better VP through.
        let v = rule.judge(&before, &flips(10.0, [40.0, 25.0, 30.4]));
        assert!(v.kept, "{}", v.why);
        // Without the flip veto the first step is kept, as the stereo signals say.
        let off = EvidenceRule {
            flip_veto: false,
            ..rule
        };
        let v = off.judge(&before, &after);
        assert!(v.kept, "{}", v.why);
        // A monocular VP is judged by its flip once, not twice.
        let mono = Evidence {
            vp_disparity_px: None,
            ..before
        };
        let names: Vec<_> = rule
            .veto_signals(&mono, 0)
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert_eq!(names, vec!["flip consistency"]);
        let names: Vec<_> = rule
            .veto_signals(&before, 2)
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert_eq!(
            names,
            vec![
                "base width",
                "canonical base width",
                "intercept disparity",
                "flip consistency"
            ]
        );
    }
}
