//! Stage 2 pseudo-labelling: which images get which labels in one iteration — the geometric
//! prior (`PseudoLabeler::select` per pair, with transfer to the mate), the entropy baseline
//! (heatmap-confidence threshold per image) or the oracle (true labels) — and the counts logged
//! per iteration.

use std::collections::BTreeSet;

use adacrop_geometry::pseudo_label::LabelSource;
use adacrop_geometry::{KeypointTriple, PseudoLabeler, StereoKeypoints};
use adacrop_model::codec::{DecodedKeypoints, HeatmapCodec};

use crate::adapt::report::{FIT_CAP_PX, LabelCounts, StepFit};

use adacrop_data::flip_triple_horizontal;
use adacrop_model::decoder::{KeypointDecoder, TrainableParts};
use burn::tensor::{Tensor, TensorData};

use super::Ctx;
use super::config::Method;
use crate::config::{ScheduleConfig, ScheduleKind};
use crate::error::TrainError;
use crate::loss::weighted_heatmap_mse;
use crate::source::epoch_order;
use crate::trainer::Trainer;

/// One adapt pair: its images' feature rows and the IMU roll.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetPair {
    /// Frame index in the dataset.
    pub frame: usize,
    /// Feature row of the left image.
    pub left: usize,
    /// Feature row of the right image (`None`: monocular).
    pub right: Option<usize>,
    /// IMU roll, radians (0 when the frame has none).
    pub roll: f64,
}

/// A training sample: a feature row and its (pseudo-)label.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Feature row.
    pub row: usize,
    /// The label, in image pixels.
    pub label: KeypointTriple,
    /// Which keypoints (VP, left, right intercept) of `label` are labels; the loss ignores the
    /// others.
    pub mask: [bool; 3],
    /// Index of its pair in the pair list.
    pub pair: usize,
    /// Which intercepts (left, right) of the label were completed through the prior's base
    /// width rather than accepted (`intercept_width`); a subset of `mask[1..]`.
    pub completed: [bool; 2],
}

impl Sample {
    /// The sample's keypoint mask after a horizontal flip (the intercepts swap).
    pub fn flipped_mask(&self) -> [bool; 3] {
        [self.mask[0], self.mask[2], self.mask[1]]
    }
}

/// Fill the image and intercept counts from the samples.
fn finish_counts(out: &mut Selection) {
    out.counts.images = out.samples.len();
    out.counts.intercepts = out
        .samples
        .iter()
        .map(|s| usize::from(s.mask[1]) + usize::from(s.mask[2]))
        .sum();
    out.counts.partial = out
        .samples
        .iter()
        .filter(|s| s.mask[1] != s.mask[2])
        .count();
    out.counts.left_intercepts = out.samples.iter().filter(|s| s.mask[1]).count();
    out.counts.right_intercepts = out.samples.iter().filter(|s| s.mask[2]).count();
    out.counts.completed = out
        .samples
        .iter()
        .map(|s| s.completed.iter().filter(|c| **c).count())
        .sum();
}

/// Drop the samples whose label the codec cannot encode as target heatmaps (a decoded prediction
/// can be such a triangle: a row line that leaves the image only beyond the VP, a VP below the
/// bottom row). A horizontal flip maps the image rectangle onto itself, so a label that encodes
/// encodes flipped too. Records the number in `counts.unencodable` and recounts the images and
/// intercepts; returns it.
pub fn drop_unencodable(selection: &mut Selection, codec: &HeatmapCodec) -> usize {
    let before = selection.samples.len();
    selection
        .samples
        .retain(|s| codec.target_points(&s.label).is_ok());
    let dropped = before - selection.samples.len();
    selection.counts.unencodable = dropped;
    finish_counts(selection);
    dropped
}

/// The pseudo-labels of one iteration.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Selection {
    /// Training samples, in pair order (left before right).
    pub samples: Vec<Sample>,
    /// The counts.
    pub counts: LabelCounts,
}

fn count_pair(counts: &mut LabelCounts, left: bool, right: bool, transferred: usize) {
    counts.pairs += 1;
    counts.transferred += transferred;
    match (left, right) {
        (true, true) if transferred == 0 => counts.both += 1,
        (true, true) => {}
        (true, false) => counts.left_only += 1,
        (false, true) => counts.right_only += 1,
        (false, false) => counts.rejected += 1,
    }
}

/// Geometric-prior pseudo-labels: per pair, `labeler.select` on the predictions (`predicted[row]`)
/// with the pair's roll, under the labeler's rule. Accepted images keep their prediction (with
/// the pair's shared VP as VP label), a mate completed through the prior gets the transferred
/// label, and an intercept the rule did not accept is masked out. A pair whose left image alone
/// passed counts as `left_only` (and its right label as `transferred`).
pub fn select_geometric(
    labeler: &PseudoLabeler,
    pairs: &[TargetPair],
    predicted: &[DecodedKeypoints],
) -> Selection {
    let mut out = Selection::default();
    for (p, pair) in pairs.iter().enumerate() {
        let stereo = StereoKeypoints {
            left: predicted[pair.left].keypoints,
            right: pair.right.map(|r| predicted[r].keypoints),
        };
        let sel = labeler.select(&stereo, pair.roll);
        let own = |l: &Option<adacrop_geometry::PseudoLabel>| {
            l.is_some_and(|l| l.source == LabelSource::Predicted)
        };
        let transferred = [sel.left_label, sel.right_label]
            .iter()
            .filter(|l| l.is_some_and(|l| l.source == LabelSource::Transferred))
            .count();
        let (lp, rp) = (own(&sel.left_label), own(&sel.right_label));
        out.counts.pairs += 1;
        out.counts.transferred += transferred;
        match (lp, rp) {
            (true, true) => out.counts.both += 1,
            (true, false) => out.counts.left_only += 1,
            (false, true) => out.counts.right_only += 1,
            (false, false) => {
                out.counts.rejected += 1;
                let kinds: BTreeSet<&str> = sel.all_violations().map(|v| v.kind()).collect();
                if kinds.is_empty() {
                    // Only possible when a transfer failed after a single image passed.
                    *out.counts.rejections.entry("transfer".into()).or_default() += 1;
                }
                for k in kinds {
                    *out.counts.rejections.entry(k.to_string()).or_default() += 1;
                }
            }
        }
        let mask = |l: &adacrop_geometry::PseudoLabel| [true, l.intercepts[0], l.intercepts[1]];
        if let Some(l) = sel.left_label {
            out.samples.push(Sample {
                row: pair.left,
                label: l.keypoints,
                mask: mask(&l),
                pair: p,
                completed: l.completed,
            });
        }
        if let (Some(l), Some(row)) = (sel.right_label, pair.right) {
            out.samples.push(Sample {
                row,
                label: l.keypoints,
                mask: mask(&l),
                pair: p,
                completed: l.completed,
            });
        }
    }
    finish_counts(&mut out);
    out
}

/// The label-free prior fit ([`StepFit`]) of predictions `predicted[row]` on the pairs: each
/// pair through `labeler.select` and [`PseudoLabeler::misfit`].
pub fn prior_fit(
    labeler: &PseudoLabeler,
    pairs: &[TargetPair],
    predicted: &[DecodedKeypoints],
    step: &str,
) -> StepFit {
    let mut totals = Vec::with_capacity(pairs.len());
    let mut terms: [Vec<f64>; 3] = Default::default();
    for pair in pairs {
        let stereo = StereoKeypoints {
            left: predicted[pair.left].keypoints,
            right: pair.right.map(|r| predicted[r].keypoints),
        };
        let misfit = labeler.misfit(&labeler.select(&stereo, pair.roll));
        match misfit {
            Some(m) if m.total_px().is_finite() => {
                totals.push(m.total_px());
                for (t, v) in
                    terms
                        .iter_mut()
                        .zip([m.intercept_range_px, m.base_width_px, m.disparity_px])
                {
                    t.push(v);
                }
            }
            _ => totals.push(f64::INFINITY),
        }
    }
    let unmapped = totals.iter().filter(|t| t.is_infinite()).count();
    let mean_capped_px = if totals.is_empty() {
        0.0
    } else {
        totals.iter().map(|t| t.min(FIT_CAP_PX)).sum::<f64>() / totals.len() as f64
    };
    StepFit {
        step: step.to_string(),
        pairs: pairs.len(),
        unmapped,
        median_px: median(&mut totals).filter(|m| m.is_finite()),
        mean_capped_px,
        median_terms_px: terms.map(|mut t| median(&mut t).unwrap_or(0.0)),
    }
}

/// The median (mean of the two middle values for an even count); `None` when empty.
fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    Some(if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    })
}

/// Entropy-baseline pseudo-labels, per keypoint (FixMatch-style): each keypoint whose heatmap
/// peak reaches `min_confidence` keeps its own decoded prediction as label (no prior, no
/// transfer); an image is labelled when at least one of its intercepts is.
pub fn select_confident(
    pairs: &[TargetPair],
    predicted: &[DecodedKeypoints],
    min_confidence: f64,
) -> Selection {
    let mut out = Selection::default();
    let mask = |d: &DecodedKeypoints| -> Option<[bool; 3]> {
        let m = d.confidence.map(|c| f64::from(c) >= min_confidence);
        (d.keypoints.is_finite() && (m[1] || m[2])).then_some(m)
    };
    for (p, pair) in pairs.iter().enumerate() {
        let ml = mask(&predicted[pair.left]);
        let mr = pair.right.and_then(|r| mask(&predicted[r]));
        let (l, r) = (ml.is_some(), mr.is_some());
        count_pair(&mut out.counts, l, r, 0);
        if !(l || r) {
            *out.counts
                .rejections
                .entry("low_confidence".into())
                .or_default() += 1;
        }
        if let Some(mask) = ml {
            out.samples.push(Sample {
                row: pair.left,
                label: predicted[pair.left].keypoints,
                mask,
                pair: p,
                completed: [false; 2],
            });
        }
        if let (Some(mask), Some(row)) = (mr, pair.right) {
            out.samples.push(Sample {
                row,
                label: predicted[row].keypoints,
                mask,
                pair: p,
                completed: [false; 2],
            });
        }
    }
    finish_counts(&mut out);
    out
}

/// Oracle labels: every image with a true label (`truth[row]`).
pub fn select_oracle(pairs: &[TargetPair], truth: &[Option<KeypointTriple>]) -> Selection {
    let mut out = Selection::default();
    for (p, pair) in pairs.iter().enumerate() {
        let l = truth[pair.left];
        let r = pair.right.and_then(|r| truth[r]);
        count_pair(&mut out.counts, l.is_some(), r.is_some(), 0);
        if let Some(label) = l {
            out.samples.push(Sample {
                row: pair.left,
                label,
                mask: [true; 3],
                pair: p,
                completed: [false; 2],
            });
        }
        if let (Some(label), Some(row)) = (r, pair.right) {
            out.samples.push(Sample {
                row,
                label,
                mask: [true; 3],
                pair: p,
                completed: [false; 2],
            });
        }
    }
    if out.counts.rejected > 0 {
        out.counts
            .rejections
            .insert("unlabelled".into(), out.counts.rejected);
    }
    finish_counts(&mut out);
    out
}

/// Mean L1 per keypoint of the samples' labels against `truth[row]` (diagnostics only), over the
/// samples whose image is labelled and whose mask keeps the keypoint; `None` if no image is
/// labelled, and `None` for a keypoint no such sample labels.
pub fn label_errors(
    samples: &[Sample],
    truth: &[Option<KeypointTriple>],
) -> Option<[Option<f64>; 3]> {
    let mut sums = [0.0; 3];
    let mut n = [0usize; 3];
    for s in samples {
        if let Some(t) = truth[s.row] {
            let (p, t) = (s.label.to_array(), t.to_array());
            for k in (0..3).filter(|&k| s.mask[k]) {
                sums[k] += crate::metrics::l1_px(p[k], t[k]);
                n[k] += 1;
            }
        }
    }
    n.iter()
        .any(|&c| c > 0)
        .then(|| std::array::from_fn(|k| (n[k] > 0).then(|| sums[k] / n[k] as f64)))
}

/// The method's pseudo-label selection over the target pairs' predictions.
pub(super) fn select(
    ctx: &Ctx<'_>,
    labeler: &PseudoLabeler,
    predicted: &[DecodedKeypoints],
) -> Selection {
    let (config, target) = (ctx.config, ctx.target);
    match config.method {
        Method::Geometric => select_geometric(labeler, &target.pairs, predicted),
        Method::Entropy => {
            select_confident(&target.pairs, predicted, config.entropy.min_confidence)
        }
        Method::Oracle => select_oracle(&target.pairs, &target.truth),
        Method::None => Selection::default(),
    }
}

/// One stage-2 fine-tuning pass over `samples`; returns the mean loss per epoch.
pub(super) fn run_stage2_iteration(
    ctx: &Ctx<'_>,
    decoder: &mut KeypointDecoder,
    samples: &[Sample],
    iteration: usize,
) -> Result<Vec<f64>, TrainError> {
    let s2 = &ctx.config.stage2;
    let codec = &ctx.source.codec;
    let width = codec.config().image_width;
    let n = samples.len();
    let per_epoch = n.div_ceil(s2.batch_size);
    let mut trainer = Trainer::new(
        decoder
            .clone()
            .with_trainable(TrainableParts::from(s2.parts))
            .with_batch_statistics(s2.batch_statistics),
        &s2.optimizer,
        ScheduleConfig {
            kind: ScheduleKind::Constant,
            warmup_fraction: 0.0,
            min_lr_ratio: 1.0,
        },
        per_epoch * s2.epochs_per_iteration,
    );
    let seed = ctx.config.seed ^ (iteration as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    let mut losses = Vec::with_capacity(s2.epochs_per_iteration);
    ctx.opts.progress.start(
        (per_epoch * s2.epochs_per_iteration) as u64,
        &format!("stage 2 iteration {iteration} ({n} images)"),
    );
    for epoch in 0..s2.epochs_per_iteration {
        let order = epoch_order(n, seed, epoch, s2.flip);
        let mut sum = 0.0;
        for chunk in order.chunks(s2.batch_size) {
            let items: Vec<(usize, bool)> =
                chunk.iter().map(|&(i, f)| (samples[i].row, f)).collect();
            let labels: Vec<KeypointTriple> = chunk
                .iter()
                .map(|&(i, f)| {
                    if f {
                        flip_triple_horizontal(&samples[i].label, width)
                    } else {
                        samples[i].label
                    }
                })
                .collect();
            // Keypoints the selection did not label (a masked-out intercept) get weight 0.
            let mask: Vec<f32> = chunk
                .iter()
                .flat_map(|&(i, f)| {
                    let m = if f {
                        samples[i].flipped_mask()
                    } else {
                        samples[i].mask
                    };
                    m.map(f32::from)
                })
                .collect();
            let features = ctx.target.table.batch(&items, &ctx.device)?;
            let (targets, weights) = codec.encode_batch(&labels, &ctx.device)?;
            let mask = Tensor::<2>::from_data(TensorData::new(mask, [chunk.len(), 3]), &ctx.device);
            let weights = weights * mask;
            sum += trainer.step(|m| weighted_heatmap_mse(m.forward(features), targets, weights))?;
            ctx.opts.progress.inc(1);
        }
        losses.push(sum / per_epoch as f64);
        ctx.opts
            .progress
            .status(&format!("loss {:.4}", sum / per_epoch as f64));
    }
    ctx.opts.progress.finish();
    *decoder = trainer.into_model();
    Ok(losses)
}

#[cfg(test)]
mod tests {
    use super::*;
    use adacrop_geometry::projection::stereo_keypoints;
    use adacrop_geometry::{Pose, PseudoLabelTolerances, Rig, SelectionRule};

    type TestResult<T = ()> = Result<T, Box<dyn std::error::Error>>;

    /// A plain in-image triangle.
    fn plain_triple() -> KeypointTriple {
        KeypointTriple {
            vanishing_point: [160.0, 80.0],
            left_intercept: [20.0, 223.0],
            right_intercept: [300.0, 223.0],
        }
    }

    fn decoded(k: KeypointTriple, c: f32) -> DecodedKeypoints {
        DecodedKeypoints {
            keypoints: k,
            confidence: [c; 3],
            heatmap_points: k.to_array(),
            degenerate_lines: [false; 2],
            capped_lines: [false; 2],
        }
    }

    fn shifted(k: KeypointTriple, du: f64) -> KeypointTriple {
        KeypointTriple {
            left_intercept: [k.left_intercept[0] + du, k.left_intercept[1]],
            ..k
        }
    }

    /// The default-tolerance labeler of `rig` with `rule`.
    fn labeler(rig: &Rig, rule: SelectionRule) -> TestResult<PseudoLabeler> {
        Ok(PseudoLabeler::new(rig, PseudoLabelTolerances::default())?.with_rule(rule))
    }

    /// The poses, pairs, predictions and true labels of three pairs from exact projections:
    /// intact; the right image's left intercept 120 px off; that and the left image's left
    /// intercept 150 px off.
    #[allow(clippy::type_complexity)]
    fn three_pairs(
        rig: &Rig,
    ) -> TestResult<(
        [Pose; 3],
        Vec<TargetPair>,
        Vec<DecodedKeypoints>,
        Vec<Option<KeypointTriple>>,
    )> {
        let poses = [
            Pose::from_degrees(0.05, 4.0, 1.0, 2.0),
            Pose::from_degrees(-0.1, -6.0, -1.0, -3.0),
            Pose::from_degrees(0.0, 2.0, 0.5, 1.0),
        ];
        let (mut predicted, mut pairs, mut truth) = (Vec::new(), Vec::new(), Vec::new());
        for (i, pose) in poses.iter().enumerate() {
            let sk = stereo_keypoints(rig, pose)?;
            let right = sk.right.ok_or("stereo rig")?;
            let (l, r) = match i {
                0 => (sk.left, right),
                1 => (sk.left, shifted(right, 120.0)),
                _ => (shifted(sk.left, -150.0), shifted(right, 120.0)),
            };
            pairs.push(TargetPair {
                frame: i,
                left: predicted.len(),
                right: Some(predicted.len() + 1),
                roll: pose.roll,
            });
            predicted.push(decoded(l, 1.0));
            predicted.push(decoded(r, 1.0));
            truth.push(Some(sk.left));
            truth.push(Some(right));
        }
        Ok((poses, pairs, predicted, truth))
    }

    /// The prior fit of the three pairs: the intact one fits exactly, the spoilt ones by about
    /// what was spoilt (the disparity and base-width residuals each see the shifted intercept),
    /// and the summary is what the geometry crate's `misfit` gives per pair.
    #[test]
    fn prior_fit_summarises_the_geometry_crate_misfit() -> TestResult {
        let rig = Rig::default_rig();
        let labeler = labeler(&rig, SelectionRule::Intercept)?;
        let (_, pairs, predicted, _) = three_pairs(&rig)?;
        let fit = prior_fit(&labeler, &pairs, &predicted, "before");
        let totals: Vec<f64> = pairs
            .iter()
            .map(|p| {
                let stereo = StereoKeypoints {
                    left: predicted[p.left].keypoints,
                    right: p.right.map(|r| predicted[r].keypoints),
                };
                labeler
                    .misfit(&labeler.select(&stereo, p.roll))
                    .map(|m| m.total_px())
                    .ok_or("unmapped")
            })
            .collect::<Result<_, _>>()?;
        assert!(totals[0] < 1e-6, "{totals:?}");
        // Right image's left intercept 120 px off: the disparity and one base width each see
        // it, scaled by the pose's homography (heading 4 deg, pitch 1 deg; 289 px measured).
        assert!(totals[1] > 200.0 && totals[1] < 400.0, "{totals:?}");
        assert!(totals[2] > totals[0], "{totals:?}");
        assert_eq!(
            (fit.step.as_str(), fit.pairs, fit.unmapped),
            ("before", 3, 0)
        );
        let mut sorted = totals.clone();
        sorted.sort_by(f64::total_cmp);
        assert_eq!(fit.median_px, Some(sorted[1]));
        let mean = totals.iter().map(|t| t.min(FIT_CAP_PX)).sum::<f64>() / 3.0;
        assert!((fit.mean_capped_px - mean).abs() < 1e-9);
        let exact = prior_fit(&labeler, &pairs[..1], &predicted, "x");
        assert!(exact.mean_capped_px < 1e-6 && exact.median_terms_px.iter().all(|t| *t < 1e-6));
        Ok(())
    }

    /// A label the codec cannot encode (its left row line leaves the image only beyond the VP)
    /// is dropped and counted; the encodable one stays, and the image counts follow.
    #[test]
    fn unencodable_labels_are_dropped_and_counted() -> TestResult {
        let codec = HeatmapCodec::new(adacrop_model::codec::HeatmapCodecConfig::new(
            (320, 224),
            (56, 80),
        ))?;
        let good = plain_triple();
        let mut bad = good;
        // VP above the image's top-left corner, left intercept just left of the image: the
        // segment between them never enters the image.
        bad.vanishing_point = [-40.0, -30.0];
        bad.left_intercept = [-2.9, 223.0];
        assert!(codec.target_points(&good).is_ok());
        assert!(codec.target_points(&bad).is_err());
        let sample = |row, label| Sample {
            row,
            label,
            mask: [true; 3],
            pair: 0,
            completed: [false; 2],
        };
        let mut sel = Selection {
            samples: vec![sample(0, good), sample(1, bad)],
            counts: LabelCounts::default(),
        };
        finish_counts(&mut sel);
        assert_eq!((sel.counts.images, sel.counts.intercepts), (2, 4));
        assert_eq!(drop_unencodable(&mut sel, &codec), 1);
        assert_eq!(sel.samples.len(), 1);
        assert_eq!(sel.samples[0].row, 0);
        assert_eq!(
            (
                sel.counts.images,
                sel.counts.intercepts,
                sel.counts.unencodable
            ),
            (1, 2, 1)
        );
        assert_eq!(
            (sel.counts.left_intercepts, sel.counts.right_intercepts),
            (1, 1)
        );
        Ok(())
    }

    /// Three pairs from exact projections: intact, right image spoilt, both spoilt. The counts
    /// and labels must be exactly what the geometry crate's `select` decides on each pair.
    #[test]
    fn geometric_selection_agrees_with_the_geometry_crate() -> TestResult {
        let rig = Rig::default_rig();
        let labeler = labeler(&rig, SelectionRule::Image)?;
        let (poses, pairs, predicted, _) = three_pairs(&rig)?;
        let sel = select_geometric(&labeler, &pairs, &predicted);
        assert_eq!(sel.counts.pairs, 3);
        assert_eq!(sel.counts.both, 1);
        assert_eq!(sel.counts.left_only, 1);
        assert_eq!(sel.counts.right_only, 0);
        assert_eq!(sel.counts.transferred, 1);
        assert_eq!(sel.counts.rejected, 1);
        assert_eq!(sel.counts.images, 4);
        assert!(
            sel.counts.rejections.contains_key("intercept_range")
                || sel.counts.rejections.contains_key("base_width")
        );
        // Labels are exactly the geometry crate's.
        for s in &sel.samples {
            let pair = &pairs[s.pair];
            let g = labeler.select(
                &StereoKeypoints {
                    left: predicted[pair.left].keypoints,
                    right: pair.right.map(|r| predicted[r].keypoints),
                },
                pair.roll,
            );
            let want = if s.row == pair.left {
                g.left_label
            } else {
                g.right_label
            };
            assert_eq!(Some(s.label), want.map(|l| l.keypoints));
        }
        // The transferred right label of pair 1 restores the spoilt intercept.
        let sk = stereo_keypoints(&rig, &poses[1])?;
        let truth = sk.right.ok_or("stereo rig")?;
        let t = sel
            .samples
            .iter()
            .find(|s| s.row == 3)
            .ok_or("transferred label")?;
        assert!((t.label.left_intercept[0] - truth.left_intercept[0]).abs() < 1.0);
        Ok(())
    }

    /// The same three pairs under the per-intercept rule: a spoilt intercept is masked out in
    /// both images of its pair, the other intercept still labels both.
    #[test]
    fn intercept_rule_masks_the_inconsistent_intercept() -> TestResult {
        let rig = Rig::default_rig();
        let labeler = labeler(&rig, SelectionRule::Intercept)?;
        let (_, pairs, predicted, truth) = three_pairs(&rig)?;
        let sel = select_geometric(&labeler, &pairs, &predicted);
        let masks: Vec<[bool; 3]> = sel.samples.iter().map(|s| s.mask).collect();
        let (all, no_left) = ([true; 3], [true, false, true]);
        assert_eq!(masks, [all, all, no_left, no_left, no_left, no_left]);
        assert_eq!(sel.counts.both, 3);
        assert_eq!(sel.counts.images, 6);
        assert_eq!(sel.counts.intercepts, 8);
        assert_eq!(sel.counts.partial, 4);
        // Pairs 1 and 2 have a spoilt left intercept (in one image or both): only pair 0's
        // two images label it; all six images label the right one.
        assert_eq!(
            (sel.counts.left_intercepts, sel.counts.right_intercepts),
            (2, 6)
        );
        // Every kept label is exact (the spoilt ones are masked out).
        let e = label_errors(&sel.samples, &truth).ok_or("labelled")?;
        for k in 0..3 {
            assert!(e[k].is_some_and(|e| e < 1e-6), "{e:?}");
        }
        // A flipped sample swaps the intercept mask.
        assert_eq!(sel.samples[2].flipped_mask(), [true, true, false]);
        Ok(())
    }

    /// The same three pairs under `intercept_width`: the spoilt left intercepts are completed
    /// from the right ones through the base width, so every image labels both, exactly.
    #[test]
    fn intercept_width_rule_completes_the_masked_intercept() -> TestResult {
        let rig = Rig::default_rig();
        let labeler = labeler(&rig, SelectionRule::InterceptWidth)?;
        let (_, pairs, predicted, truth) = three_pairs(&rig)?;
        let sel = select_geometric(&labeler, &pairs, &predicted);
        assert!(sel.samples.iter().all(|s| s.mask == [true; 3]));
        assert_eq!(sel.counts.images, 6);
        assert_eq!(
            (sel.counts.left_intercepts, sel.counts.right_intercepts),
            (6, 6)
        );
        assert_eq!((sel.counts.intercepts, sel.counts.partial), (12, 0));
        // Pair 1 (right image spoilt) and pair 2 (both spoilt) complete their left intercept
        // in both images: 4 of the 12 are completed, 8 accepted (as under `intercept`).
        assert_eq!(sel.counts.completed, 4);
        assert_eq!(sel.counts.accepted_intercepts(), 8);
        let e = label_errors(&sel.samples, &truth).ok_or("labelled")?;
        for k in 0..3 {
            assert!(e[k].is_some_and(|e| e < 1e-6), "{e:?}");
        }
        Ok(())
    }

    #[test]
    fn confidence_selection_masks_each_keypoint() {
        let k = plain_triple();
        let mut a = decoded(k, 0.9);
        a.confidence = [0.9, 0.2, 0.8];
        let mut b = decoded(k, 0.9);
        b.confidence = [0.9, 0.1, 0.1];
        let pairs = [TargetPair {
            frame: 0,
            left: 0,
            right: Some(1),
            roll: 0.0,
        }];
        let sel = select_confident(&pairs, &[a, b], 0.5);
        assert_eq!(sel.samples.len(), 1);
        assert_eq!(sel.samples[0].mask, [true, false, true]);
        assert_eq!(sel.counts.left_only, 1);
        assert_eq!((sel.counts.intercepts, sel.counts.partial), (1, 1));
        assert_eq!(
            (sel.counts.left_intercepts, sel.counts.right_intercepts),
            (0, 1)
        );
    }

    #[test]
    fn confidence_selection_thresholds_each_image() {
        let k = plain_triple();
        let predicted = vec![
            decoded(k, 0.9),
            decoded(k, 0.3),
            decoded(k, 0.2),
            decoded(k, 0.1),
        ];
        let pairs = [
            TargetPair {
                frame: 0,
                left: 0,
                right: Some(1),
                roll: 0.0,
            },
            TargetPair {
                frame: 1,
                left: 2,
                right: Some(3),
                roll: 0.0,
            },
        ];
        let sel = select_confident(&pairs, &predicted, 0.5);
        assert_eq!(sel.counts.left_only, 1);
        assert_eq!(sel.counts.rejected, 1);
        assert_eq!(sel.counts.rejections.get("low_confidence"), Some(&1));
        assert_eq!(sel.samples.len(), 1);
        assert_eq!(sel.samples[0].row, 0);
        let sel = select_confident(&pairs, &predicted, 0.15);
        assert_eq!(sel.counts.both, 1);
        assert_eq!(sel.counts.left_only, 1);
        assert_eq!(sel.samples.len(), 3);
    }
}
