//! Pseudo-label selection with the geometric prior: per-image checks, the pair's disparity check, and transfer to the mate image.
//!
//! For one stereo pair of predicted keypoints and the IMU roll ([`PseudoLabeler::select`]):
//! 1. **Shared VP.** A rectified pair sees the rows' vanishing point at the same pixel in both
//!    images, so the pair uses one VP: the mean of the two predicted VPs (the left one on a
//!    monocular pair). If the two predictions are more than
//!    [`PseudoLabelTolerances::vanishing_point_disparity_px`] apart, the pair is rejected.
//! 2. **Attitude.** Pitch and heading are recovered from the shared VP and the roll
//!    ([`recover_pitch_heading`]); |heading| and |pitch| beyond the tolerances reject the pair.
//! 3. **Per image.** Each image's triple, with its VP replaced by the shared VP, is brought to the
//!    canonical frame ([`canonical_from_image_triple`]) and checked against the prior: each
//!    intercept inside its canonical range (with slack), and the base width.
//! 4. **Pair disparity.** When both images were canonicalised, the canonical disparity of each
//!    intercept (left-image u minus right-image u) must match the prior's.
//! 5. **Decision**, by the labeler's [`SelectionRule`]. With [`SelectionRule::Image`] (the
//!    paper's per-image reading):
//!    - both images pass and the disparity matches: both predictions become pseudo-labels;
//!    - both pass but the disparity does not match: **no label** for either image. One of them is
//!      wrong and nothing tells which, and a wrong pseudo-label costs more than a skipped pair;
//!    - exactly one image passes: it is kept, and its intercepts are transferred to the mate
//!      through the prior (canonical shift by the disparity, mapped back with the mate's
//!      homography); the disparity check is then reported but does not gate;
//!    - neither passes, or a pair-level check failed: no label.
//!
//!    With [`SelectionRule::Intercept`] each intercept is judged on its own, across the pair:
//!    - an intercept is accepted when both images' canonical predictions of it lie in its range
//!      (with slack) and their canonical disparity matches the prior's. When both intercepts are
//!      accepted, both images must also have the prior's base width, or neither is accepted;
//!    - an accepted intercept labels **both** images: the two canonical estimates are averaged
//!      (the right one shifted by the prior's disparity) and mapped back to each image, so the
//!      two labels are exactly stereo-consistent;
//!    - an intercept that is not accepted carries no label ([`PseudoLabel::intercepts`]); the
//!      image is still labelled when its other intercept is.
//!
//!    [`SelectionRule::InterceptWidth`] (opt-in, not in the paper) is `Intercept` plus: where
//!    exactly one intercept of the pair is accepted, the other is completed from it through the
//!    prior's canonical base width and labels both images too ([`PseudoLabel::completed`]).
//!
//!    [`SelectionRule::Fit`] (not in the paper; the rule `configs/adapt.json` ships, while this
//!    crate's default stays [`SelectionRule::Intercept`]) labels every pair that passed the
//!    pair-level checks (shared VP, attitude) with the prior's triangle that fits its four
//!    intercept predictions best. In the left camera's canonical frame the prior leaves one
//!    unknown, the canonical left intercept `c` (the lateral offset): the right intercept is
//!    `c + W` (base width) and the right camera sees both shifted by `-d` (disparity). The four
//!    predictions give four estimates of `c` (`l_L`, `r_L + d`, `l_R - W`, `r_R + d - W`); their
//!    mean, clamped to the prior's range, is mapped back to each image. A pair whose estimates
//!    scatter by more than [`PseudoLabelTolerances::fit_residual_px`] (mean absolute deviation)
//!    carries no label. The fit removes the predictions' width and stereo errors, not their
//!    common lateral error, and it needs a good VP (the canonical frame comes from it).
//!
//!    The disparity test is the discriminating one: a single image's intercepts pass the range
//!    and base-width tests by chance far more often (see `docs/adaptation.md`).
//!
//!    Every pseudo-label uses the shared VP, and its intercepts lie on the bottom row `v = H - 1`.
//!
//! A monocular pair (rig without baseline, or no right prediction) has only steps 1-3 and labels
//! the left image alone when it passes them (under either rule); no transfer.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::error::GeometryError;
use crate::homography::{
    canonical_from_image_triple, image_from_canonical_triple, recover_pitch_heading,
};
use crate::keypoints::{Keypoint, KeypointTriple, StereoKeypoints};
use crate::pose::Attitude;
use crate::prior::{CameraPrior, GeometricPrior};
use crate::projection::Camera;
use crate::rig::Rig;

/// Pixel and angle tolerances of the pseudo-label test. All pixel values are in the canonical
/// frame. The defaults suit the default rig (320x224, base width ~274 px, disparity ~43 px); scale
/// the pixel values with the image width for other resolutions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PseudoLabelTolerances {
    /// Slack (px) beyond each canonical intercept range `[min, max]` of the prior. Default 10.
    /// Raise it when the robot may drive closer to a row than `s/2 - robot_width/2` (wide leaves).
    pub intercept_range_px: f64,
    /// Largest |canonical base width - prior base width| (px). Default 15 (~5 % of the width,
    /// the row-spacing uncertainty of a planted field). Raise it for irregular rows.
    pub base_width_px: f64,
    /// Largest |canonical intercept disparity - prior disparity| (px), per intercept. Default 8.
    /// The check is exact for exact keypoints (the right camera's displaced centre is corrected
    /// exactly), so this only absorbs prediction noise.
    pub disparity_px: f64,
    /// Largest distance (px) between the left and right predicted VPs. Default 10, the VP
    /// disparity the paper uses to decide whether VP adaptation is needed.
    pub vanishing_point_disparity_px: f64,
    /// Largest |heading| (degrees) recovered from the VP. Default 30.
    pub max_heading_deg: f64,
    /// Largest |pitch| (degrees) recovered from the VP. Default 10.
    pub max_pitch_deg: f64,
    /// [`SelectionRule::Fit`] only: largest mean absolute deviation (px) of a pair's four
    /// canonical estimates of the lateral offset from their mean. Default 40.
    pub fit_residual_px: f64,
}

impl Default for PseudoLabelTolerances {
    fn default() -> Self {
        Self {
            intercept_range_px: 10.0,
            base_width_px: 15.0,
            disparity_px: 8.0,
            vanishing_point_disparity_px: 10.0,
            max_heading_deg: 30.0,
            max_pitch_deg: 10.0,
            fit_residual_px: 40.0,
        }
    }
}

impl PseudoLabelTolerances {
    /// Check that every tolerance is finite and non-negative; the error names the field.
    pub fn validate(&self) -> Result<(), GeometryError> {
        for (field, value) in [
            ("intercept_range_px", self.intercept_range_px),
            ("base_width_px", self.base_width_px),
            ("disparity_px", self.disparity_px),
            (
                "vanishing_point_disparity_px",
                self.vanishing_point_disparity_px,
            ),
            ("max_heading_deg", self.max_heading_deg),
            ("max_pitch_deg", self.max_pitch_deg),
            ("fit_residual_px", self.fit_residual_px),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(GeometryError::InvalidTolerance { field, value });
            }
        }
        Ok(())
    }
}

/// Which of the two intercepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Intercept {
    /// The left crop row's intercept.
    Left,
    /// The right crop row's intercept.
    Right,
}

/// How [`PseudoLabeler::select`] turns a stereo pair's checks into pseudo-labels (module docs,
/// step 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SelectionRule {
    /// Per image: an image passing the range and base-width tests is labelled with its own
    /// prediction and labels its mate through the prior; both passing needs the disparity too.
    Image,
    /// Per intercept, across the pair: an intercept whose two predictions are in range and at the
    /// prior's disparity labels both images (averaged through the prior).
    #[default]
    Intercept,
    /// As [`SelectionRule::Intercept`]; where only one intercept of a pair is accepted, the
    /// other is completed from it through the prior's canonical base width (`u_R - u_L = W` in
    /// the canonical frame, at any lateral offset) and labels both images too (*not in the
    /// paper*: it uses the base-width bound the way the paper uses the disparity to label a
    /// mate). Marked in [`PseudoLabel::completed`].
    InterceptWidth,
    /// Every pair that passed the pair-level checks is labelled with the prior's triangle fitted
    /// to its four intercept predictions (the lateral offset by least squares, base width and
    /// disparity from the prior); a pair whose predictions scatter by more than
    /// [`PseudoLabelTolerances::fit_residual_px`] is rejected (*not in the paper*; module docs,
    /// step 5).
    Fit,
}

/// One violated constraint, with the measured value, the expected one and by how much it misses.
#[derive(Debug, Clone, PartialEq)]
pub enum Violation {
    /// The keypoints are degenerate (non-finite, VP with no pose, row line parallel to the
    /// bottom row ...).
    Geometry(GeometryError),
    /// The left and right predicted VPs are too far apart.
    VanishingPointDisparity {
        /// Distance between the two VPs, px.
        distance_px: f64,
        /// The tolerance, px.
        tolerance_px: f64,
    },
    /// The heading recovered from the VP is implausibly large.
    Heading {
        /// Recovered heading, degrees.
        heading_deg: f64,
        /// The limit, degrees.
        max_deg: f64,
    },
    /// The pitch recovered from the VP is implausibly large.
    Pitch {
        /// Recovered pitch, degrees.
        pitch_deg: f64,
        /// The limit, degrees.
        max_deg: f64,
    },
    /// A canonical intercept lies outside the prior's range by more than the slack.
    InterceptRange {
        /// Which intercept.
        intercept: Intercept,
        /// Its canonical u, px.
        u: f64,
        /// The prior's range `[min, max]`, px.
        range: [f64; 2],
        /// Distance outside the range, px (> the tolerance).
        outside_px: f64,
        /// The slack, px.
        tolerance_px: f64,
    },
    /// The canonical base width differs from the prior's by more than the tolerance.
    BaseWidth {
        /// Measured canonical width, px.
        width_px: f64,
        /// The prior's width, px.
        expected_px: f64,
        /// `width_px - expected_px`.
        error_px: f64,
        /// The tolerance, px.
        tolerance_px: f64,
    },
    /// [`SelectionRule::Fit`]: the pair's four canonical estimates of the lateral offset scatter
    /// by more than the tolerance.
    FitResidual {
        /// Mean absolute deviation of the four estimates from their mean, px.
        residual_px: f64,
        /// The tolerance, px.
        tolerance_px: f64,
    },
    /// A canonical intercept disparity differs from the prior's by more than the tolerance.
    Disparity {
        /// Which intercept.
        intercept: Intercept,
        /// Measured canonical disparity (left-image u minus right-image u), px.
        disparity_px: f64,
        /// The prior's disparity, px.
        expected_px: f64,
        /// `disparity_px - expected_px`.
        error_px: f64,
        /// The tolerance, px.
        tolerance_px: f64,
    },
}

impl Violation {
    /// A short stable name of the constraint, for counting rejections.
    pub fn kind(&self) -> &'static str {
        match self {
            Violation::Geometry(_) => "geometry",
            Violation::VanishingPointDisparity { .. } => "vanishing_point_disparity",
            Violation::Heading { .. } => "heading",
            Violation::Pitch { .. } => "pitch",
            Violation::InterceptRange { .. } => "intercept_range",
            Violation::BaseWidth { .. } => "base_width",
            Violation::Disparity { .. } => "disparity",
            Violation::FitResidual { .. } => "fit_residual",
        }
    }
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Violation::Geometry(e) => write!(f, "degenerate keypoints: {e}"),
            Violation::VanishingPointDisparity {
                distance_px,
                tolerance_px,
            } => write!(
                f,
                "left and right VPs {distance_px:.2} px apart (tolerance {tolerance_px} px)"
            ),
            Violation::Heading {
                heading_deg,
                max_deg,
            } => write!(f, "heading {heading_deg:.2} deg beyond +-{max_deg} deg"),
            Violation::Pitch { pitch_deg, max_deg } => {
                write!(f, "pitch {pitch_deg:.2} deg beyond +-{max_deg} deg")
            }
            Violation::InterceptRange {
                intercept,
                u,
                range,
                outside_px,
                tolerance_px,
            } => write!(
                f,
                "canonical {intercept:?} intercept u = {u:.2} is {outside_px:.2} px outside \
                 [{:.2}, {:.2}] (slack {tolerance_px} px)",
                range[0], range[1]
            ),
            Violation::BaseWidth {
                width_px,
                expected_px,
                error_px,
                tolerance_px,
            } => write!(
                f,
                "canonical base width {width_px:.2} px, expected {expected_px:.2} \
                 (off by {error_px:+.2}, tolerance {tolerance_px} px)"
            ),
            Violation::FitResidual {
                residual_px,
                tolerance_px,
            } => write!(
                f,
                "the pair's intercepts fit the prior's triangle to {residual_px:.2} px \
                 (tolerance {tolerance_px} px)"
            ),
            Violation::Disparity {
                intercept,
                disparity_px,
                expected_px,
                error_px,
                tolerance_px,
            } => write!(
                f,
                "canonical {intercept:?} intercept disparity {disparity_px:.2} px, expected \
                 {expected_px:.2} (off by {error_px:+.2}, tolerance {tolerance_px} px)"
            ),
        }
    }
}

/// The per-image verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageCheck {
    /// The prediction (with the shared VP) in the canonical frame, when it could be mapped.
    pub canonical: Option<KeypointTriple>,
    /// Violated per-image constraints; empty when the image passes.
    pub violations: Vec<Violation>,
}

impl ImageCheck {
    /// Whether the image satisfies every per-image constraint.
    pub fn passed(&self) -> bool {
        self.canonical.is_some() && self.violations.is_empty()
    }
}

/// Where a pseudo-label's intercepts come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelSource {
    /// The image's own prediction passed the prior.
    Predicted,
    /// Transferred from the mate image through the prior.
    Transferred,
}

/// A pseudo-label for one image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PseudoLabel {
    /// The keypoints (shared VP; intercepts on the bottom row).
    pub keypoints: KeypointTriple,
    /// Where the intercepts come from.
    pub source: LabelSource,
    /// Which intercepts (left, right) are labels; an intercept marked `false` holds the
    /// prediction for completeness and must not be trained on. Always both under
    /// [`SelectionRule::Image`].
    pub intercepts: [bool; 2],
    /// Which intercepts (left, right) were completed through the base width from the other
    /// ([`SelectionRule::InterceptWidth`]); always a subset of `intercepts`.
    #[serde(default)]
    pub completed: [bool; 2],
}

/// The outcome of [`PseudoLabeler::select`] for one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct PairSelection {
    /// The VP both pseudo-labels use (mean of the two predictions; the left one if monocular).
    pub shared_vanishing_point: Keypoint,
    /// The attitude recovered from the shared VP and the roll, when it could be.
    pub attitude: Option<Attitude>,
    /// Violated pair-level constraints (VP disparity, attitude, degenerate VP, intercept
    /// disparity).
    pub pair_violations: Vec<Violation>,
    /// The left image's verdict.
    pub left: ImageCheck,
    /// The right image's verdict (`None` if monocular).
    pub right: Option<ImageCheck>,
    /// The left image's pseudo-label, if any.
    pub left_label: Option<PseudoLabel>,
    /// The right image's pseudo-label, if any.
    pub right_label: Option<PseudoLabel>,
}

impl PairSelection {
    /// Whether any pseudo-label was produced.
    pub fn has_label(&self) -> bool {
        self.left_label.is_some() || self.right_label.is_some()
    }

    /// Every violation of the pair and its images, for logging.
    pub fn all_violations(&self) -> impl Iterator<Item = &Violation> {
        self.pair_violations
            .iter()
            .chain(self.left.violations.iter())
            .chain(self.right.iter().flat_map(|r| r.violations.iter()))
    }
}

/// The pseudo-label test of one rig: its prior and tolerances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PseudoLabeler {
    rig: Rig,
    prior: GeometricPrior,
    tolerances: PseudoLabelTolerances,
    rule: SelectionRule,
}

impl PseudoLabeler {
    /// The test for `rig` (validated) with `tolerances` and the default rule
    /// ([`SelectionRule::Intercept`]).
    pub fn new(rig: &Rig, tolerances: PseudoLabelTolerances) -> Result<Self, GeometryError> {
        tolerances.validate()?;
        Ok(Self {
            rig: *rig,
            prior: GeometricPrior::from_rig(rig)?,
            tolerances,
            rule: SelectionRule::default(),
        })
    }

    /// The same test with another selection rule.
    pub fn with_rule(self, rule: SelectionRule) -> Self {
        Self { rule, ..self }
    }

    /// The selection rule.
    pub fn rule(&self) -> SelectionRule {
        self.rule
    }

    /// The rig's geometric prior.
    pub fn prior(&self) -> &GeometricPrior {
        &self.prior
    }

    /// The tolerances.
    pub fn tolerances(&self) -> &PseudoLabelTolerances {
        &self.tolerances
    }

    /// Select pseudo-labels for one pair of predicted keypoints and the IMU roll (radians); see
    /// the module documentation for the rules. On a monocular rig `predicted.right` is ignored.
    pub fn select(&self, predicted: &StereoKeypoints, roll: f64) -> PairSelection {
        let right_pred = predicted.right.filter(|_| self.rig.camera.is_stereo());
        let tol = &self.tolerances;
        let mut pair_violations = Vec::new();

        // 1. The shared VP.
        let vl = predicted.left.vanishing_point;
        let shared = match right_pred {
            Some(r) => {
                let vr = r.vanishing_point;
                let distance_px = (vl[0] - vr[0]).hypot(vl[1] - vr[1]);
                if !(distance_px <= tol.vanishing_point_disparity_px) {
                    pair_violations.push(Violation::VanishingPointDisparity {
                        distance_px,
                        tolerance_px: tol.vanishing_point_disparity_px,
                    });
                }
                [0.5 * (vl[0] + vr[0]), 0.5 * (vl[1] + vr[1])]
            }
            None => vl,
        };

        // 2. The attitude.
        let attitude = match recover_pitch_heading(shared, roll, &self.rig) {
            Ok(a) => Some(a),
            Err(e) => {
                pair_violations.push(Violation::Geometry(e));
                None
            }
        };
        let Some(att) = attitude else {
            let failed = ImageCheck {
                canonical: None,
                violations: Vec::new(),
            };
            return PairSelection {
                shared_vanishing_point: shared,
                attitude,
                pair_violations,
                left: failed.clone(),
                right: right_pred.map(|_| failed),
                left_label: None,
                right_label: None,
            };
        };
        let heading_deg = att.heading.to_degrees();
        if heading_deg.abs() > tol.max_heading_deg {
            pair_violations.push(Violation::Heading {
                heading_deg,
                max_deg: tol.max_heading_deg,
            });
        }
        let pitch_deg = att.pitch.to_degrees();
        if pitch_deg.abs() > tol.max_pitch_deg {
            pair_violations.push(Violation::Pitch {
                pitch_deg,
                max_deg: tol.max_pitch_deg,
            });
        }

        // 3. Per image, with the shared VP.
        let with_vp = |t: &KeypointTriple| KeypointTriple {
            vanishing_point: shared,
            ..*t
        };
        let left = self.check_image(&with_vp(&predicted.left), &att, Camera::Left);
        let right = right_pred.map(|r| self.check_image(&with_vp(&r), &att, Camera::Right));

        // 4. The pair's disparity.
        let mut disparity_violations = Vec::new();
        if let (Some(cl), Some(Some(cr)), Some(d)) = (
            left.canonical,
            right.as_ref().map(|r| r.canonical),
            self.prior.intercept_disparity_px,
        ) {
            for (intercept, ul, ur) in [
                (Intercept::Left, cl.left_intercept[0], cr.left_intercept[0]),
                (
                    Intercept::Right,
                    cl.right_intercept[0],
                    cr.right_intercept[0],
                ),
            ] {
                let disparity_px = ul - ur;
                let error_px = disparity_px - d;
                if !(error_px.abs() <= tol.disparity_px) {
                    disparity_violations.push(Violation::Disparity {
                        intercept,
                        disparity_px,
                        expected_px: d,
                        error_px,
                        tolerance_px: tol.disparity_px,
                    });
                }
            }
        }

        // 5. Decision.
        let label = |t: &KeypointTriple, source| self.whole_label(shared, t, source);
        let pair_ok = pair_violations.is_empty();
        let (mut left_label, mut right_label) = (None, None);
        match (&right, right_pred) {
            (Some(rc), Some(_)) if pair_ok && self.rule == SelectionRule::Fit => {
                match self.label_fit(&left, rc, &att, shared) {
                    Ok(Some((l, r))) => {
                        left_label = Some(l);
                        right_label = Some(r);
                    }
                    Ok(None) => {}
                    Err(v) => pair_violations.push(v),
                }
            }
            (Some(rc), Some(rp))
                if pair_ok
                    && matches!(
                        self.rule,
                        SelectionRule::Intercept | SelectionRule::InterceptWidth
                    ) =>
            {
                if let Some((l, r)) = self.label_intercepts(
                    &left,
                    rc,
                    &disparity_violations,
                    &att,
                    shared,
                    [&predicted.left, &rp],
                ) {
                    left_label = Some(l);
                    right_label = Some(r);
                }
            }
            (Some(rc), Some(rp)) if pair_ok => match (left.passed(), rc.passed()) {
                (true, true) => {
                    if disparity_violations.is_empty() {
                        left_label = Some(label(&predicted.left, LabelSource::Predicted));
                        right_label = Some(label(&rp, LabelSource::Predicted));
                    }
                }
                (true, false) => {
                    if let Some(t) = left
                        .canonical
                        .and_then(|c| self.transfer(&c, &att, Camera::Left).ok())
                    {
                        left_label = Some(label(&predicted.left, LabelSource::Predicted));
                        right_label = Some(label(&t, LabelSource::Transferred));
                    }
                }
                (false, true) => {
                    if let Some(t) = rc
                        .canonical
                        .and_then(|c| self.transfer(&c, &att, Camera::Right).ok())
                    {
                        left_label = Some(label(&t, LabelSource::Transferred));
                        right_label = Some(label(&rp, LabelSource::Predicted));
                    }
                }
                (false, false) => {}
            },
            _ if pair_ok && left.passed() => {
                left_label = Some(label(&predicted.left, LabelSource::Predicted));
            }
            _ => {}
        }
        pair_violations.extend(disparity_violations);
        PairSelection {
            shared_vanishing_point: shared,
            attitude,
            pair_violations,
            left,
            right,
            left_label,
            right_label,
        }
    }

    /// [`SelectionRule::Intercept`] (and `InterceptWidth`) on a pair that passed the pair-level
    /// checks: the accepted intercepts, averaged through the prior (under `InterceptWidth` a
    /// single accepted one completes the other through the base width) and mapped back to each
    /// image, and the two labels (`None` when no intercept is accepted). `predicted` is the pair's predictions (left,
    /// right); their VP is replaced by the shared one.
    fn label_intercepts(
        &self,
        left: &ImageCheck,
        right: &ImageCheck,
        disparity_violations: &[Violation],
        attitude: &Attitude,
        shared: Keypoint,
        predicted: [&KeypointTriple; 2],
    ) -> Option<(PseudoLabel, PseudoLabel)> {
        let (cl, cr) = (left.canonical?, right.canonical?);
        let d = self.prior.intercept_disparity_px?;
        let in_range = |check: &ImageCheck, which: Intercept| {
            !check.violations.iter().any(
                |v| matches!(v, Violation::InterceptRange { intercept, .. } if *intercept == which),
            )
        };
        let disparity_ok = |which: Intercept| {
            !disparity_violations
                .iter()
                .any(|v| matches!(v, Violation::Disparity { intercept, .. } if *intercept == which))
        };
        let mut ok = [Intercept::Left, Intercept::Right]
            .map(|k| in_range(left, k) && in_range(right, k) && disparity_ok(k));
        let width_ok = |check: &ImageCheck| {
            !check
                .violations
                .iter()
                .any(|v| matches!(v, Violation::BaseWidth { .. }))
        };
        if ok == [true, true] && !(width_ok(left) && width_ok(right)) {
            ok = [false, false];
        }
        if ok == [false, false] {
            return None;
        }
        // The left camera's canonical estimate of each intercept, from both images.
        let mean = |l: f64, r: f64| 0.5 * (l + r + d);
        let mut canonical_left = KeypointTriple {
            vanishing_point: cl.vanishing_point,
            left_intercept: [
                mean(cl.left_intercept[0], cr.left_intercept[0]),
                cl.left_intercept[1],
            ],
            right_intercept: [
                mean(cl.right_intercept[0], cr.right_intercept[0]),
                cl.right_intercept[1],
            ],
        };
        // InterceptWidth: the missing intercept from the accepted one and the base width. The
        // prior's two intercept ranges are the same interval shifted by the base width, so the
        // completed intercept is in range whenever the accepted one is.
        let mut completed = [false, false];
        if self.rule == SelectionRule::InterceptWidth {
            let w = self.prior.base_width_px;
            match ok {
                [false, true] => {
                    canonical_left.left_intercept[0] = canonical_left.right_intercept[0] - w;
                    completed = [true, false];
                }
                [true, false] => {
                    canonical_left.right_intercept[0] = canonical_left.left_intercept[0] + w;
                    completed = [false, true];
                }
                _ => {}
            }
            if completed != [false, false] {
                ok = [true, true];
            }
        }
        let (to_left, to_right) = self.both_images_of(&canonical_left, attitude)?;
        let v_b = self.prior.intercept_row_v;
        let make = |fitted: &KeypointTriple, own: &KeypointTriple| {
            let pick = |i: usize, f: Keypoint, o: Keypoint| if ok[i] { f } else { o };
            PseudoLabel {
                keypoints: KeypointTriple {
                    vanishing_point: shared,
                    left_intercept: [pick(0, fitted.left_intercept, own.left_intercept)[0], v_b],
                    right_intercept: [pick(1, fitted.right_intercept, own.right_intercept)[0], v_b],
                },
                source: LabelSource::Predicted,
                intercepts: ok,
                completed,
            }
        };
        Some((make(&to_left, predicted[0]), make(&to_right, predicted[1])))
    }

    /// [`SelectionRule::Fit`] on a pair that passed the pair-level checks: the prior's triangle
    /// fitted to the four canonical intercept predictions, mapped back to each image (`Ok(None)`
    /// when an image could not be canonicalised or the fit not mapped back; `Err` when the
    /// predictions scatter beyond the tolerance).
    fn label_fit(
        &self,
        left: &ImageCheck,
        right: &ImageCheck,
        attitude: &Attitude,
        shared: Keypoint,
    ) -> Result<Option<(PseudoLabel, PseudoLabel)>, Violation> {
        let (Some(cl), Some(cr), Some(d)) = (
            left.canonical,
            right.canonical,
            self.prior.intercept_disparity_px,
        ) else {
            return Ok(None);
        };
        let w = self.prior.base_width_px;
        // Four estimates of the left camera's canonical left intercept.
        let estimates = [
            cl.left_intercept[0],
            cr.left_intercept[0] + d,
            cl.right_intercept[0] - w,
            cr.right_intercept[0] + d - w,
        ];
        let mean = estimates.iter().sum::<f64>() / 4.0;
        let residual_px = estimates.iter().map(|e| (e - mean).abs()).sum::<f64>() / 4.0;
        let tolerance_px = self.tolerances.fit_residual_px;
        if !(residual_px <= tolerance_px) {
            return Err(Violation::FitResidual {
                residual_px,
                tolerance_px,
            });
        }
        let range = self.prior.left.left_intercept_u;
        let u = mean.clamp(range[0], range[1]);
        let fitted = KeypointTriple {
            vanishing_point: cl.vanishing_point,
            left_intercept: [u, cl.left_intercept[1]],
            right_intercept: [u + w, cl.right_intercept[1]],
        };
        Ok(self.both_images_of(&fitted, attitude).map(|(l, r)| {
            (
                self.whole_label(shared, &l, LabelSource::Predicted),
                self.whole_label(shared, &r, LabelSource::Predicted),
            )
        }))
    }

    /// A pseudo-label of both intercepts of `t` (on the bottom row) with the pair's shared VP.
    fn whole_label(
        &self,
        shared: Keypoint,
        t: &KeypointTriple,
        source: LabelSource,
    ) -> PseudoLabel {
        let v_b = self.prior.intercept_row_v;
        PseudoLabel {
            keypoints: KeypointTriple {
                vanishing_point: shared,
                left_intercept: [t.left_intercept[0], v_b],
                right_intercept: [t.right_intercept[0], v_b],
            },
            source,
            intercepts: [true, true],
            completed: [false, false],
        }
    }

    /// A triple in the left camera's canonical frame mapped to the left image and, shifted by
    /// the prior's disparity, to the right image; `None` when either mapping fails.
    fn both_images_of(
        &self,
        canonical_left: &KeypointTriple,
        attitude: &Attitude,
    ) -> Option<(KeypointTriple, KeypointTriple)> {
        let left =
            image_from_canonical_triple(canonical_left, attitude, &self.rig, Camera::Left).ok()?;
        let right = self.transfer(canonical_left, attitude, Camera::Left).ok()?;
        Some((left, right))
    }

    /// Check one image's triple (whose VP is the one `attitude` was recovered from) against the
    /// prior of `camera`: canonical intercept ranges and base width.
    pub fn check_image(
        &self,
        triple: &KeypointTriple,
        attitude: &Attitude,
        camera: Camera,
    ) -> ImageCheck {
        let Some(cam_prior) = self.prior.camera(camera) else {
            return ImageCheck {
                canonical: None,
                violations: vec![Violation::Geometry(GeometryError::NoRightCamera)],
            };
        };
        let canonical = match canonical_from_image_triple(triple, attitude, &self.rig, camera) {
            Ok(c) => c,
            Err(e) => {
                return ImageCheck {
                    canonical: None,
                    violations: vec![Violation::Geometry(e)],
                };
            }
        };
        ImageCheck {
            canonical: Some(canonical),
            violations: self.check_canonical(&canonical, cam_prior),
        }
    }

    /// The per-image constraints on a canonical triple.
    fn check_canonical(&self, c: &KeypointTriple, cam_prior: &CameraPrior) -> Vec<Violation> {
        let tol = &self.tolerances;
        let mut violations = Vec::new();
        for (intercept, u, range) in [
            (
                Intercept::Left,
                c.left_intercept[0],
                cam_prior.left_intercept_u,
            ),
            (
                Intercept::Right,
                c.right_intercept[0],
                cam_prior.right_intercept_u,
            ),
        ] {
            let outside_px = (range[0] - u).max(u - range[1]).max(0.0);
            if !(outside_px <= tol.intercept_range_px) {
                violations.push(Violation::InterceptRange {
                    intercept,
                    u,
                    range,
                    outside_px,
                    tolerance_px: tol.intercept_range_px,
                });
            }
        }
        let width_px = c.right_intercept[0] - c.left_intercept[0];
        let error_px = width_px - self.prior.base_width_px;
        if !(error_px.abs() <= tol.base_width_px) {
            violations.push(Violation::BaseWidth {
                width_px,
                expected_px: self.prior.base_width_px,
                error_px,
                tolerance_px: tol.base_width_px,
            });
        }
        violations
    }

    /// Transfer a canonical triple of camera `from` to the image of its mate: shift the canonical
    /// intercepts by the prior's disparity (`-d` from left to right, `+d` from right to left) and
    /// map back with the mate's inverse homography. The VP is shared and does not move.
    ///
    /// For exact keypoints the result equals the mate's exact keypoints (to ~1e-9 px).
    pub fn transfer(
        &self,
        canonical: &KeypointTriple,
        attitude: &Attitude,
        from: Camera,
    ) -> Result<KeypointTriple, GeometryError> {
        let d = self
            .prior
            .intercept_disparity_px
            .ok_or(GeometryError::NoRightCamera)?;
        let (shift, mate) = match from {
            Camera::Left => (-d, Camera::Right),
            Camera::Right => (d, Camera::Left),
        };
        let shifted = KeypointTriple {
            vanishing_point: canonical.vanishing_point,
            left_intercept: [
                canonical.left_intercept[0] + shift,
                canonical.left_intercept[1],
            ],
            right_intercept: [
                canonical.right_intercept[0] + shift,
                canonical.right_intercept[1],
            ],
        };
        image_from_canonical_triple(&shifted, attitude, &self.rig, mate)
    }

    /// How far a selected pair's predictions are from the prior, whether or not they passed:
    /// the pass/fail test of [`select`](Self::select) read as continuous residuals. `None`
    /// where the pair's predictions could not be brought to the canonical frame (degenerate VP,
    /// no attitude), which is the worst fit.
    ///
    /// A label-free measure of how well a model's intercepts agree with the rig's geometry on
    /// a target: summed over pairs, it falls as predictions approach keypoints the prior
    /// allows (it is 0 for exact keypoints of any pose within the prior).
    pub fn misfit(&self, selection: &PairSelection) -> Option<PriorMisfit> {
        let left = selection.left.canonical?;
        let right = match &selection.right {
            Some(check) => Some(check.canonical?),
            None => None,
        };
        let mut m = PriorMisfit::default();
        let mut per_image = |c: &KeypointTriple, cam_prior: &CameraPrior| {
            for (u, range) in [
                (c.left_intercept[0], cam_prior.left_intercept_u),
                (c.right_intercept[0], cam_prior.right_intercept_u),
            ] {
                m.intercept_range_px += (range[0] - u).max(u - range[1]).max(0.0);
            }
            let width = c.right_intercept[0] - c.left_intercept[0];
            m.base_width_px += (width - self.prior.base_width_px).abs();
        };
        per_image(&left, &self.prior.left);
        if let (Some(r), Some(cam_prior)) = (&right, &self.prior.right) {
            per_image(r, cam_prior);
        }
        if let (Some(r), Some(d)) = (&right, self.prior.intercept_disparity_px) {
            m.disparity_px = (left.left_intercept[0] - r.left_intercept[0] - d).abs()
                + (left.right_intercept[0] - r.right_intercept[0] - d).abs();
        }
        Some(m)
    }
}

/// One pair's residuals against the prior ([`PseudoLabeler::misfit`]), px, in the canonical
/// frame. Each is 0 for keypoints the prior allows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PriorMisfit {
    /// Sum over images and intercepts of the distance outside the intercept's canonical range.
    pub intercept_range_px: f64,
    /// Sum over images of `|canonical base width - prior's|`.
    pub base_width_px: f64,
    /// Sum over the two intercepts of `|canonical disparity - prior's|` (0 for a monocular pair).
    pub disparity_px: f64,
}

impl PriorMisfit {
    /// The three residuals summed.
    pub fn total_px(&self) -> f64 {
        self.intercept_range_px + self.base_width_px + self.disparity_px
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::Pose;
    use crate::projection::stereo_keypoints;
    use crate::test_util::random_pose;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    /// The per-image rule (most tests below were written for it).
    fn labeler() -> Result<PseudoLabeler, GeometryError> {
        Ok(
            PseudoLabeler::new(&Rig::default_rig(), PseudoLabelTolerances::default())?
                .with_rule(SelectionRule::Image),
        )
    }

    fn intercept_labeler() -> Result<PseudoLabeler, GeometryError> {
        let l = PseudoLabeler::new(&Rig::default_rig(), PseudoLabelTolerances::default())?;
        assert_eq!(l.rule(), SelectionRule::Intercept, "the default rule");
        Ok(l)
    }

    fn fit_labeler() -> Result<PseudoLabeler, GeometryError> {
        Ok(
            PseudoLabeler::new(&Rig::default_rig(), PseudoLabelTolerances::default())?
                .with_rule(SelectionRule::Fit),
        )
    }

    /// The pair's two labels (an error naming the missing one).
    fn both_labels(s: &PairSelection) -> Result<(PseudoLabel, PseudoLabel), &'static str> {
        Ok((
            s.left_label.ok_or("left label")?,
            s.right_label.ok_or("right label")?,
        ))
    }

    fn select_pair(
        sel: &PseudoLabeler,
        l: KeypointTriple,
        r: KeypointTriple,
        roll: f64,
    ) -> PairSelection {
        sel.select(
            &StereoKeypoints {
                left: l,
                right: Some(r),
            },
            roll,
        )
    }

    /// The `intercept` and `fit` rules accept exact pairs with exact labels in both images.
    #[test]
    fn intercept_and_fit_rules_accept_exact_pairs_with_exact_labels() -> TestResult {
        for (sel, seed) in [(intercept_labeler()?, 17), (fit_labeler()?, 29)] {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            for i in 0..500 {
                let pose = random_pose(&mut rng);
                let (l, r) = exact(&pose)?;
                let s = select_pair(&sel, l, r, pose.roll);
                let (ll, rl) = both_labels(&s)?;
                assert_eq!((ll.intercepts, rl.intercepts), ([true; 2], [true; 2]));
                assert!(
                    close(&ll.keypoints, &l, 1e-6) && close(&rl.keypoints, &r, 1e-6),
                    "{:?} pose {i}: {ll:?} {rl:?} vs {l:?} {r:?}",
                    sel.rule()
                );
            }
        }
        Ok(())
    }

    /// Exact pairs fit the prior exactly; an intercept moved in one image shows in the
    /// disparity and base-width residuals by the amount it moved (to first order: the canonical
    /// map is close to a translation near the canonical pose).
    #[test]
    fn misfit_is_zero_for_exact_pairs_and_grows_with_an_error() -> TestResult {
        let sel = intercept_labeler()?;
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        for i in 0..200 {
            let pose = random_pose(&mut rng);
            let (l, r) = exact(&pose)?;
            let m = sel
                .misfit(&select_pair(&sel, l, r, pose.roll))
                .ok_or("exact pair not mapped")?;
            assert!(m.total_px() < 1e-6, "pose {i}: {m:?}");
        }
        let pose = Pose::from_degrees(0.0, 0.0, 0.0, 0.0);
        let (l, r) = exact(&pose)?;
        let m = sel
            .misfit(&select_pair(&sel, shift(&l, 30.0, 0.0), r, pose.roll))
            .ok_or("not mapped")?;
        assert!((m.disparity_px - 30.0).abs() < 1e-6, "{m:?}");
        assert!((m.base_width_px - 30.0).abs() < 1e-6, "{m:?}");
        assert!(m.intercept_range_px < 1e-6, "30 px stays in range: {m:?}");
        let far = sel
            .misfit(&select_pair(&sel, shift(&l, 300.0, 0.0), r, pose.roll))
            .ok_or("not mapped")?;
        assert!(far.intercept_range_px > 100.0, "{far:?}");
        assert!(far.total_px() > m.total_px() + 500.0, "{far:?} vs {m:?}");
        // A camera mounted 6 cm left of the robot centre line (a centred ZED 2): exact pairs
        // still fit its rig's prior exactly; the centred rig's prior misses some of them.
        let mut zed = Rig::default_rig();
        zed.mount.lateral_offset_m = Some(-0.06);
        let zed_sel = PseudoLabeler::new(&zed, PseudoLabelTolerances::default())?;
        let mut missed_by_the_centred_prior = 0;
        for i in 0..200 {
            let pose = random_pose(&mut rng);
            let kp = stereo_keypoints(&zed, &pose)?;
            let (zl, zr) = (kp.left, kp.right.ok_or(GeometryError::NoRightCamera)?);
            let m = zed_sel
                .misfit(&select_pair(&zed_sel, zl, zr, pose.roll))
                .ok_or("exact pair not mapped")?;
            assert!(m.total_px() < 1e-6, "off-centre pose {i}: {m:?}");
            let centred = sel
                .misfit(&select_pair(&sel, zl, zr, pose.roll))
                .ok_or("not mapped")?;
            missed_by_the_centred_prior += usize::from(centred.intercept_range_px > 0.0);
        }
        assert!(missed_by_the_centred_prior > 0);
        // A VP with no attitude: no fit at all.
        let mut up = l;
        up.vanishing_point[1] = 1e6;
        let mut up_r = r;
        up_r.vanishing_point[1] = 1e6;
        assert_eq!(sel.misfit(&select_pair(&sel, up, up_r, 0.0)), None);
        Ok(())
    }

    /// One image's left intercept 60 px off: the left intercept is labelled in neither image,
    /// the right intercept in both, exactly.
    #[test]
    fn intercept_rule_labels_only_the_consistent_intercept() -> TestResult {
        let sel = intercept_labeler()?;
        let pose = Pose::from_degrees(0.05, 6.0, 1.0, 3.0);
        let (l, r) = exact(&pose)?;
        let s = select_pair(&sel, shift(&l, 60.0, 0.0), r, pose.roll);
        let (ll, rl) = both_labels(&s)?;
        assert_eq!(ll.intercepts, [false, true]);
        assert_eq!(rl.intercepts, [false, true]);
        assert!((ll.keypoints.right_intercept[0] - l.right_intercept[0]).abs() < 1e-6);
        assert!((rl.keypoints.right_intercept[0] - r.right_intercept[0]).abs() < 1e-6);
        assert!(s.all_violations().any(|v| matches!(
            v,
            Violation::Disparity {
                intercept: Intercept::Left,
                ..
            }
        )));
        // Both intercepts of the left image off: nothing consistent, no label.
        let s = select_pair(&sel, shift(&l, 60.0, -70.0), r, pose.roll);
        assert!(!s.has_label());
        Ok(())
    }

    /// `InterceptWidth`: the same spoilt left intercept is completed from the right one through
    /// the base width, in both images and exactly (the pose's row lines are the rig's), and marked
    /// as completed; a pair that passes both intercepts is labelled as under `Intercept`.
    #[test]
    fn intercept_width_rule_completes_the_rejected_intercept() -> TestResult {
        let sel = intercept_labeler()?.with_rule(SelectionRule::InterceptWidth);
        let plain = intercept_labeler()?;
        for pose in [
            Pose::from_degrees(0.05, 6.0, 1.0, 3.0),
            Pose::from_degrees(-0.1, -4.0, -2.0, -1.5),
        ] {
            let (l, r) = exact(&pose)?;
            let s = select_pair(&sel, shift(&l, 60.0, 0.0), r, pose.roll);
            let (ll, rl) = both_labels(&s)?;
            assert_eq!((ll.intercepts, rl.intercepts), ([true; 2], [true; 2]));
            assert_eq!((ll.completed, rl.completed), ([true, false], [true, false]));
            assert!(close(&ll.keypoints, &l, 1e-6), "{ll:?} vs {l:?}");
            assert!(close(&rl.keypoints, &r, 1e-6), "{rl:?} vs {r:?}");
            // The right intercept spoilt instead: completed from the left one.
            let s = select_pair(&sel, l, shift(&r, 0.0, -50.0), pose.roll);
            let (ll, rl) = both_labels(&s)?;
            assert_eq!((ll.completed, rl.completed), ([false, true], [false, true]));
            assert!(close(&ll.keypoints, &l, 1e-6), "{ll:?} vs {l:?}");
            assert!(close(&rl.keypoints, &r, 1e-6), "{rl:?} vs {r:?}");
            // Nothing consistent: nothing to complete from.
            assert!(!select_pair(&sel, shift(&l, 60.0, -70.0), r, pose.roll).has_label());
            // Both consistent: the same labels as the `Intercept` rule, nothing completed.
            let a = select_pair(&sel, shift(&l, 3.0, -2.0), r, pose.roll);
            let b = select_pair(&plain, shift(&l, 3.0, -2.0), r, pose.roll);
            assert_eq!((a.left_label, a.right_label), (b.left_label, b.right_label));
            assert_eq!(both_labels(&a)?.0.completed, [false, false]);
        }
        Ok(())
    }

    /// Small opposite errors in the two images pass the disparity test and average out.
    #[test]
    fn intercept_rule_averages_the_two_views() -> TestResult {
        let sel = intercept_labeler()?;
        let pose = Pose::from_degrees(-0.05, -4.0, 0.5, -2.0);
        let (l, r) = exact(&pose)?;
        let s = select_pair(&sel, shift(&l, 3.0, -2.0), shift(&r, -3.0, 2.0), pose.roll);
        let (ll, rl) = both_labels(&s)?;
        assert_eq!((ll.intercepts, rl.intercepts), ([true; 2], [true; 2]));
        assert!(close(&ll.keypoints, &l, 0.5), "{ll:?} vs {l:?}");
        assert!(close(&rl.keypoints, &r, 0.5), "{rl:?} vs {r:?}");
        // The labels are stereo-consistent exactly.
        let att =
            recover_pitch_heading(ll.keypoints.vanishing_point, pose.roll, &Rig::default_rig())?;
        let cl =
            canonical_from_image_triple(&ll.keypoints, &att, &Rig::default_rig(), Camera::Left)?;
        let cr =
            canonical_from_image_triple(&rl.keypoints, &att, &Rig::default_rig(), Camera::Right)?;
        let d = sel.prior().intercept_disparity_px.ok_or("d")?;
        assert!((cl.left_intercept[0] - cr.left_intercept[0] - d).abs() < 1e-6);
        assert!((cl.right_intercept[0] - cr.right_intercept[0] - d).abs() < 1e-6);
        Ok(())
    }

    /// Both intercepts stereo-consistent but the triangle too wide in both images: rejected.
    #[test]
    fn intercept_rule_needs_the_base_width_when_both_pass() -> TestResult {
        let sel = intercept_labeler()?;
        let pose = Pose::from_degrees(0.0, 2.0, 0.0, 1.0);
        let (l, r) = exact(&pose)?;
        let s = select_pair(&sel, shift(&l, 0.0, 30.0), shift(&r, 0.0, 30.0), pose.roll);
        assert!(!s.has_label(), "{s:?}");
        assert!(s.all_violations().any(|v| v.kind() == "base_width"));
        Ok(())
    }

    fn exact(pose: &Pose) -> Result<(KeypointTriple, KeypointTriple), GeometryError> {
        let kp = stereo_keypoints(&Rig::default_rig(), pose)?;
        Ok((kp.left, kp.right.ok_or(GeometryError::NoRightCamera)?))
    }

    fn close(a: &KeypointTriple, b: &KeypointTriple, eps: f64) -> bool {
        a.to_array()
            .iter()
            .zip(b.to_array())
            .all(|(p, q)| (p[0] - q[0]).abs() <= eps && (p[1] - q[1]).abs() <= eps)
    }

    fn shift(t: &KeypointTriple, dl: f64, dr: f64) -> KeypointTriple {
        KeypointTriple {
            left_intercept: [t.left_intercept[0] + dl, t.left_intercept[1]],
            right_intercept: [t.right_intercept[0] + dr, t.right_intercept[1]],
            ..*t
        }
    }

    #[test]
    fn exact_keypoints_are_accepted_over_the_sweep() -> TestResult {
        let sel = labeler()?;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for i in 0..1000 {
            let pose = random_pose(&mut rng);
            let (l, r) = exact(&pose)?;
            let s = sel.select(
                &StereoKeypoints {
                    left: l,
                    right: Some(r),
                },
                pose.roll,
            );
            let v: Vec<String> = s.all_violations().map(|v| v.to_string()).collect();
            assert!(v.is_empty(), "pose {i} {pose:?}: {v:?}");
            let (ll, rl) = both_labels(&s)?;
            assert_eq!(
                (ll.source, rl.source),
                (LabelSource::Predicted, LabelSource::Predicted)
            );
            assert!(close(&ll.keypoints, &l, 1e-9) && close(&rl.keypoints, &r, 1e-9));
            // Canonical disparity of exact keypoints equals the prior's exactly.
            let (cl, cr) = (
                s.left.canonical.ok_or("cl")?,
                s.right.and_then(|r| r.canonical).ok_or("cr")?,
            );
            let d = sel.prior().intercept_disparity_px.ok_or("d")?;
            assert!((cl.left_intercept[0] - cr.left_intercept[0] - d).abs() < 1e-6);
            assert!((cl.right_intercept[0] - cr.right_intercept[0] - d).abs() < 1e-6);
        }
        Ok(())
    }

    #[test]
    fn transfer_of_exact_keypoints_reproduces_the_mate() -> TestResult {
        let sel = labeler()?;
        let rig = Rig::default_rig();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for i in 0..1000 {
            let pose = random_pose(&mut rng);
            let (l, r) = exact(&pose)?;
            let att = pose.attitude();
            let cl = canonical_from_image_triple(&l, &att, &rig, Camera::Left)?;
            let cr = canonical_from_image_triple(&r, &att, &rig, Camera::Right)?;
            let to_right = sel.transfer(&cl, &att, Camera::Left)?;
            let to_left = sel.transfer(&cr, &att, Camera::Right)?;
            assert!(
                close(&to_right, &r, 1e-6),
                "pose {i}: {to_right:?} vs {r:?}"
            );
            assert!(close(&to_left, &l, 1e-6), "pose {i}: {to_left:?} vs {l:?}");
        }
        Ok(())
    }

    /// A bad left prediction (left intercept 60 px off) fails the base width; the right image
    /// passes, and its transfer gives the exact left keypoints.
    #[test]
    fn one_bad_image_is_replaced_by_the_transfer() -> TestResult {
        let sel = labeler()?;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..200 {
            let pose = random_pose(&mut rng);
            let (l, r) = exact(&pose)?;
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let bad = shift(&l, sign * 60.0, 0.0);
            let s = sel.select(
                &StereoKeypoints {
                    left: bad,
                    right: Some(r),
                },
                pose.roll,
            );
            assert!(
                !s.left.passed() && s.right.as_ref().is_some_and(ImageCheck::passed),
                "{s:?}"
            );
            assert!(
                s.left
                    .violations
                    .iter()
                    .any(|v| matches!(v, Violation::BaseWidth { error_px, .. }
                    if error_px.abs() > 15.0 && error_px.signum() == -sign)),
                "{:?}",
                s.left.violations
            );
            let ll = s.left_label.ok_or("left label")?;
            assert_eq!(ll.source, LabelSource::Transferred);
            assert!(close(&ll.keypoints, &l, 1e-6), "{ll:?} vs {l:?}");
            assert_eq!(
                s.right_label.map(|x| x.source),
                Some(LabelSource::Predicted)
            );
        }
        Ok(())
    }

    /// At the canonical pose the homography is the identity, so the numbers are exact.
    #[test]
    fn out_of_range_intercept_is_reported_with_its_excess() -> TestResult {
        let sel = labeler()?;
        let (l, r) = exact(&Pose::from_degrees(0.22, 0.0, 0.0, 0.0))?;
        // Both intercepts of the left image 30 px further left (as if o = 0.30 m): the width is
        // fine, both intercepts lie 30 px below their range minima (-56.0 and 217.6).
        let s = sel.select(
            &StereoKeypoints {
                left: shift(&l, -30.0, -30.0),
                right: Some(r),
            },
            0.0,
        );
        let outside: Vec<(Intercept, f64, f64)> = s
            .left
            .violations
            .iter()
            .filter_map(|v| match v {
                Violation::InterceptRange {
                    intercept,
                    outside_px,
                    range,
                    ..
                } => Some((*intercept, *outside_px, range[0])),
                _ => None,
            })
            .collect();
        assert_eq!(outside.len(), 2, "{:?}", s.left.violations);
        assert_eq!(s.left.violations.len(), 2, "{:?}", s.left.violations);
        assert_eq!(
            (outside[0].0, outside[1].0),
            (Intercept::Left, Intercept::Right)
        );
        assert!(
            outside.iter().all(|o| (o.1 - 30.0).abs() < 1e-6),
            "{outside:?}"
        );
        assert!((outside[0].2 + 56.007).abs() < 1e-3 && (outside[1].2 - 217.602).abs() < 1e-3);
        let ll = s.left_label.ok_or("left label")?;
        assert_eq!(ll.source, LabelSource::Transferred);
        assert!(close(&ll.keypoints, &l, 1e-6));
        // The pair-level disparity check fails (reported) but does not gate the transfer.
        assert!(s.pair_violations.iter().any(|v| v.kind() == "disparity"));
        Ok(())
    }

    /// Both images pass on their own but disagree in disparity: no label for either.
    #[test]
    fn disparity_mismatch_rejects_both() -> TestResult {
        let sel = labeler()?;
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let rig = Rig::default_rig();
        for _ in 0..200 {
            let mut pose = random_pose(&mut rng);
            pose.lateral_offset_m *= 0.5; // keep the shifted intercepts inside their ranges
            let (l, r) = exact(&pose)?;
            // The right image's intercepts 20 px further right in the canonical frame.
            let att = pose.attitude();
            let cr = canonical_from_image_triple(&r, &att, &rig, Camera::Right)?;
            let moved =
                image_from_canonical_triple(&shift(&cr, 20.0, 20.0), &att, &rig, Camera::Right)?;
            let s = sel.select(
                &StereoKeypoints {
                    left: l,
                    right: Some(moved),
                },
                pose.roll,
            );
            assert!(
                s.left.passed() && s.right.as_ref().is_some_and(ImageCheck::passed),
                "{s:?}"
            );
            assert!(!s.has_label());
            let errs: Vec<f64> = s
                .pair_violations
                .iter()
                .filter_map(|v| match v {
                    Violation::Disparity { error_px, .. } => Some(*error_px),
                    _ => None,
                })
                .collect();
            assert_eq!(errs.len(), 2, "{:?}", s.pair_violations);
            assert!(errs.iter().all(|e| (e + 20.0).abs() < 1e-6), "{errs:?}");
        }
        Ok(())
    }

    #[test]
    fn pair_level_rejections() -> TestResult {
        let sel = labeler()?;
        let pose = Pose::from_degrees(0.05, 5.0, 2.0, 3.0);
        let (l, r) = exact(&pose)?;
        // VPs 15 px apart.
        let mut r2 = r;
        r2.vanishing_point[0] += 15.0;
        let s = sel.select(
            &StereoKeypoints {
                left: l,
                right: Some(r2),
            },
            pose.roll,
        );
        assert!(!s.has_label());
        assert!(matches!(s.pair_violations.first(),
            Some(Violation::VanishingPointDisparity { distance_px, .. }) if (distance_px - 15.0).abs() < 1e-9));
        // A heading of 35 degrees is beyond the 30 degree limit.
        let pose = Pose::from_degrees(0.0, 35.0, 0.0, 0.0);
        let (l, r) = exact(&pose)?;
        let s = sel.select(
            &StereoKeypoints {
                left: l,
                right: Some(r),
            },
            0.0,
        );
        assert!(!s.has_label());
        assert!(matches!(s.pair_violations.as_slice(),
            [Violation::Heading { heading_deg, .. }] if (heading_deg - 35.0).abs() < 1e-9));
        // Garbage: NaN keypoints are a typed rejection, never a panic.
        let nan = KeypointTriple {
            vanishing_point: [f64::NAN, 0.0],
            ..l
        };
        let s = sel.select(
            &StereoKeypoints {
                left: nan,
                right: None,
            },
            0.0,
        );
        assert!(!s.has_label());
        assert!(matches!(
            s.pair_violations.as_slice(),
            [Violation::Geometry(GeometryError::NonFinite { .. })]
        ));
        Ok(())
    }

    /// At the canonical pose the image is the canonical frame: width and stereo errors whose
    /// four lateral-offset estimates average out are removed exactly; a lateral error common to
    /// the four predictions stays in the labels.
    #[test]
    fn fit_rule_removes_width_and_stereo_errors_not_a_common_offset() -> TestResult {
        let sel = fit_labeler()?;
        let pose = Pose::from_degrees(0.05, 0.0, 0.0, 0.0);
        let (l, r) = exact(&pose)?;
        // Left image 10 px too wide, right image 5 px too narrow: estimates +10, -10, -5, +5.
        let s = select_pair(
            &sel,
            shift(&l, -10.0, 10.0),
            shift(&r, 5.0, -5.0),
            pose.roll,
        );
        let (ll, rl) = both_labels(&s)?;
        assert!(
            close(&ll.keypoints, &l, 1e-6) && close(&rl.keypoints, &r, 1e-6),
            "{ll:?} {rl:?} vs {l:?} {r:?}"
        );
        // Every intercept 8 px to the right: the fit keeps the 8 px.
        let s = select_pair(&sel, shift(&l, 8.0, 8.0), shift(&r, 8.0, 8.0), pose.roll);
        let (ll, rl) = both_labels(&s)?;
        assert!(
            close(&ll.keypoints, &shift(&l, 8.0, 8.0), 1e-6)
                && close(&rl.keypoints, &shift(&r, 8.0, 8.0), 1e-6),
            "{ll:?} {rl:?}"
        );
        // One intercept 30 px off moves the labels by a quarter of it.
        let s = select_pair(&sel, shift(&l, 30.0, 0.0), r, pose.roll);
        let (ll, _) = both_labels(&s)?;
        assert!((ll.keypoints.left_intercept[0] - l.left_intercept[0] - 7.5).abs() < 1e-6);
        assert!((ll.keypoints.right_intercept[0] - l.right_intercept[0] - 7.5).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn fit_rule_rejects_scattered_pairs_and_pair_failures() -> TestResult {
        let sel = fit_labeler()?;
        let pose = Pose::from_degrees(0.0, 3.0, 1.0, 2.0);
        let (l, r) = exact(&pose)?;
        // One intercept 200 px off: estimates 200, 0, 0, 0 scatter by 75 px (> 40).
        let s = select_pair(&sel, shift(&l, 200.0, 0.0), r, pose.roll);
        assert!(!s.has_label());
        let kinds: Vec<&str> = s.all_violations().map(|v| v.kind()).collect();
        assert!(kinds.contains(&"fit_residual"), "{kinds:?}");
        // Within a looser tolerance the same pair is labelled.
        let loose = PseudoLabeler::new(
            &Rig::default_rig(),
            PseudoLabelTolerances {
                fit_residual_px: 80.0,
                ..PseudoLabelTolerances::default()
            },
        )?
        .with_rule(SelectionRule::Fit);
        assert!(select_pair(&loose, shift(&l, 200.0, 0.0), r, pose.roll).has_label());
        // Left and right VPs 30 px apart: no label, whatever the intercepts.
        let mut far = r;
        far.vanishing_point[0] += 30.0;
        let s = select_pair(&sel, l, far, pose.roll);
        assert!(!s.has_label());
        assert!(
            s.all_violations()
                .any(|v| v.kind() == "vanishing_point_disparity")
        );
        Ok(())
    }

    #[test]
    fn monocular_path_labels_without_disparity_or_transfer() -> TestResult {
        let mut rig = Rig::default_rig();
        rig.camera.baseline_m = None;
        let sel = PseudoLabeler::new(&rig, PseudoLabelTolerances::default())?;
        let pose = Pose::from_degrees(-0.1, -12.0, 3.0, -6.0);
        let kp = stereo_keypoints(&rig, &pose)?;
        assert!(kp.right.is_none());
        let s = sel.select(&kp, pose.roll);
        assert_eq!(s.left_label.map(|x| x.source), Some(LabelSource::Predicted));
        assert!(s.right_label.is_none() && s.right.is_none());
        let bad = sel.select(
            &StereoKeypoints {
                left: shift(&kp.left, 40.0, 0.0),
                right: None,
            },
            pose.roll,
        );
        assert!(!bad.has_label());
        assert_eq!(
            bad.left
                .violations
                .iter()
                .map(Violation::kind)
                .collect::<Vec<_>>(),
            ["base_width"]
        );
        let c = bad.left.canonical.ok_or("canonical")?;
        assert_eq!(
            sel.transfer(&c, &pose.attitude(), Camera::Left),
            Err(GeometryError::NoRightCamera)
        );
        Ok(())
    }

    #[test]
    fn tolerances_serde_and_validation() -> TestResult {
        let t: PseudoLabelTolerances = serde_json::from_str(r#"{"disparity_px": 4.0}"#)?;
        assert_eq!(t.disparity_px, 4.0);
        assert_eq!(
            t.base_width_px,
            PseudoLabelTolerances::default().base_width_px
        );
        let err = serde_json::from_str::<PseudoLabelTolerances>(r#"{"disparity": 4.0}"#)
            .err()
            .ok_or("unknown field accepted")?;
        assert!(err.to_string().contains("disparity"), "{err}");
        let bad = PseudoLabelTolerances {
            base_width_px: -1.0,
            ..t
        };
        let e = PseudoLabeler::new(&Rig::default_rig(), bad)
            .err()
            .ok_or("accepted")?;
        assert!(e.to_string().contains("base_width_px"), "{e}");
        let nan = PseudoLabelTolerances {
            max_pitch_deg: f64::NAN,
            ..t
        };
        assert!(matches!(
            nan.validate(),
            Err(GeometryError::InvalidTolerance {
                field: "max_pitch_deg",
                ..
            })
        ));
        Ok(())
    }

    proptest::proptest! {
        /// One intercept of one image moved by `delta` in the canonical frame: that image fails
        /// the base width by exactly `delta`, the mate passes, and the transfer restores the
        /// exact keypoints.
        #[test]
        fn perturbed_intercept_is_rejected_and_replaced(
            o in -0.22f64..0.22, psi in -20f64..20.0, th in -5f64..5.0, ph in -8f64..8.0,
            magnitude in 20f64..60.0, negative in proptest::bool::ANY,
            right_image in proptest::bool::ANY, right_intercept in proptest::bool::ANY,
        ) {
            let fail = |e: &dyn std::fmt::Display| proptest::test_runner::TestCaseError::fail(e.to_string());
            let rig = Rig::default_rig();
            let sel = labeler().map_err(|e| fail(&e))?;
            let pose = Pose::from_degrees(o, psi, th, ph);
            let (l, r) = exact(&pose).map_err(|e| fail(&e))?;
            let delta = if negative { -magnitude } else { magnitude };
            let (camera, target) = if right_image { (Camera::Right, r) } else { (Camera::Left, l) };
            let att = pose.attitude();
            let c = canonical_from_image_triple(&target, &att, &rig, camera).map_err(|e| fail(&e))?;
            let moved_c = if right_intercept { shift(&c, 0.0, delta) } else { shift(&c, delta, 0.0) };
            let moved = image_from_canonical_triple(&moved_c, &att, &rig, camera).map_err(|e| fail(&e))?;
            let pair = if right_image {
                StereoKeypoints { left: l, right: Some(moved) }
            } else {
                StereoKeypoints { left: moved, right: Some(r) }
            };
            let s = sel.select(&pair, pose.roll);
            let (bad, good, label, exact_bad) = if right_image {
                (s.right.clone(), Some(s.left.clone()), s.right_label, r)
            } else {
                (Some(s.left.clone()), s.right.clone(), s.left_label, l)
            };
            let bad = bad.ok_or_else(|| fail(&"no check"))?;
            let want = if right_intercept { delta } else { -delta };
            proptest::prop_assert!(
                bad.violations.iter().any(|v| matches!(v,
                    Violation::BaseWidth { error_px, .. } if (error_px - want).abs() < 1e-6)),
                "{:?}", bad.violations
            );
            proptest::prop_assert!(good.is_some_and(|g| g.passed()));
            let label = label.ok_or_else(|| fail(&"no label"))?;
            proptest::prop_assert_eq!(label.source, LabelSource::Transferred);
            proptest::prop_assert!(close(&label.keypoints, &exact_bad, 1e-6));
        }
    }
}
