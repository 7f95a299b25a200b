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
//! **VP transfer** ([`EvidenceRule::vp_transfer`]): a step undone for its intercepts may still
//! give its VP ([`EvidenceRule::vp_donor`]: VP disparity lower by `min_better`, VP flip risen by
//! at most `vp_donor_max_flip_rise`); the run then composes the kept model's intercepts with
//! that VP and keeps the composition when its VP is still a donor's for the kept model
//! ([`EvidenceRule::judge_vp_transfer`]). The intercepts of the composition are the kept
//! model's, so they are not judged again.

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
    /// model's intercepts are composed with that step's VP (a decoder with a VP trunk) when
    /// that VP is still better than the kept model's ([`EvidenceRule::judge_vp_transfer`]).
    /// Stereo targets only.
    pub vp_transfer: bool,
    /// VP transfer: the largest rise of the VP's flip inconsistency a donor may have, as a
    /// fraction of the kept model's (rises within `slack_px` count as none).
    pub vp_donor_max_flip_rise: f64,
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
        }
    }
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
    /// (`vp_transfer`): stereo evidence on both, the VP's stereo disparity lower by at least
    /// `min_better` (and `slack_px`), and the VP's flip inconsistency risen by at most
    /// `vp_donor_max_flip_rise` of the kept model's (or `slack_px`). The intercepts' evidence is
    /// not looked at: the composition keeps `kept`'s intercepts, bit for bit.
    pub fn vp_donor(&self, kept: &Evidence, donor: &Evidence) -> bool {
        let (Some(b), Some(a)) = (kept.vp_disparity_px, donor.vp_disparity_px) else {
            return false;
        };
        let fell = b - a;
        let (fb, fa) = (kept.flip_px[0], donor.flip_px[0]);
        let flip_rise = fa - fb;
        a.is_finite()
            && fa.is_finite()
            && fell > self.slack_px
            && fell / b.max(self.slack_px) >= self.min_better
            && (flip_rise <= self.slack_px
                || flip_rise / fb.max(self.slack_px) <= self.vp_donor_max_flip_rise)
    }

    /// The decision on a VP transfer: the composition (`composed`, whose VP evidence is the
    /// donor's and whose intercepts are the kept model's) replaces the kept model (`kept`)
    /// when its VP is a donor's for it ([`Self::vp_donor`]). Its intercept signals are not
    /// judged: the intercepts are unchanged, and the signals that go through the VP (the
    /// canonical base width) would judge the VP a second time.
    pub fn judge_vp_transfer(&self, kept: &Evidence, composed: &Evidence) -> Verdict {
        let change = |name: &str, b: Option<f64>, a: Option<f64>| match (b, a) {
            (Some(b), Some(a)) => format!("VP {name} {b:.1} -> {a:.1} px"),
            _ => format!("VP {name} not measured"),
        };
        let what = format!(
            "{}, {}; intercepts unchanged",
            change(
                "stereo disparity",
                kept.vp_disparity_px,
                composed.vp_disparity_px
            ),
            change(
                "flip consistency",
                Some(kept.flip_px[0]),
                Some(composed.flip_px[0])
            ),
        );
        let kept_now = self.vp_donor(kept, composed);
        Verdict {
            kept: kept_now,
            why: if kept_now {
                format!("better VP by the evidence: {what}")
            } else {
                format!("VP not better by the evidence: {what}")
            },
        }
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
        let v = rule.judge_vp_transfer(&kept, &step);
        assert!(v.kept, "{}", v.why);
        assert!(
            v.why.contains("VP stereo disparity 40.0 -> 20.0 px"),
            "{}",
            v.why
        );
        let v = rule.judge_vp_transfer(&kept, &at(39.0, 20.0, [30.0, 10.0, 10.0]));
        assert!(!v.kept && v.why.starts_with("VP not better"), "{}", v.why);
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
