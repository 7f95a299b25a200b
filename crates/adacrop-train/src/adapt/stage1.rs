//! Stage 1: the gate on the source model's stereo VP disparity (and its optional horizon test,
//! `gate.horizon_fraction`), and the stereo vanishing-point loss (left vs right soft-argmax VP,
//! zero for a point at infinity in a rectified pair) with five guard terms: against the trivial
//! minimum (VP tether, VP sharpness, horizon) and against damage to the intercepts (border-point
//! and intercept tethers).

use adacrop_geometry::{Keypoint, KeypointTriple};
use adacrop_model::codec::HeatmapCodec;
use adacrop_model::decoder::KeypointDecoder;
use burn::tensor::{Tensor, TensorData};

use crate::adapt::report::GateDecision;
use adacrop_geometry::PseudoLabeler;
use adacrop_model::codec::DecodedKeypoints;

use super::Ctx;
use super::config::BorderReference;
use super::report::{
    self, AdaptReport, BorderCandidate, Stage1Report, Stage1Skip, Stage1Status, Stage1Step,
};
use super::run::Step;
use super::stage2::{self, TargetPair};
use super::target::predict_rows;
use crate::adapt::config::Method;
use crate::error::TrainError;
use crate::features::FeatureTable;
use crate::source::{INFERENCE_BATCH, epoch_order};
use crate::trainer::Trainer;
use adacrop_model::decoder::TrainableParts;
use burn::module::Module;
use burn::tensor::Device;

/// Euclidean distance of two points, px.
pub fn distance(a: Keypoint, b: Keypoint) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The gate: over the stereo pairs `(left, right)` of predicted keypoints, the fraction whose
/// VPs are more than `threshold_px` apart; stage 1 runs when it is more than `min_fraction`.
/// No pair at all gives fraction 0 and no adaptation.
pub fn gate(
    pairs: &[(KeypointTriple, KeypointTriple)],
    threshold_px: f64,
    min_fraction: f64,
) -> GateDecision {
    let d: Vec<f64> = pairs
        .iter()
        .map(|(l, r)| distance(l.vanishing_point, r.vanishing_point))
        .collect();
    // A non-finite disparity counts as over the threshold (the predictions disagree).
    let over = d.iter().filter(|x| !(**x <= threshold_px)).count();
    let fraction = if d.is_empty() {
        0.0
    } else {
        over as f64 / d.len() as f64
    };
    let finite: Vec<f64> = d.iter().copied().filter(|x| x.is_finite()).collect();
    GateDecision {
        pairs: d.len(),
        over_threshold: over,
        fraction,
        threshold_px,
        min_fraction,
        mean_disparity_px: if finite.is_empty() {
            0.0
        } else {
            finite.iter().sum::<f64>() / finite.len() as f64
        },
        adapt: !d.is_empty() && fraction > min_fraction,
        outside_horizon_fraction: None,
    }
}

/// The horizon test of the gate (`gate.horizon_fraction`): the fraction of `vp_rows` (one per
/// image, px) outside `band` (see [`horizon_band`]); a non-finite row counts as outside. 0 for
/// no image.
pub fn outside_horizon_fraction(vp_rows: &[f64], band: [f64; 2]) -> f64 {
    if vp_rows.is_empty() {
        return 0.0;
    }
    let outside = vp_rows
        .iter()
        .filter(|v| !(**v >= band[0] && **v <= band[1]))
        .count();
    outside as f64 / vp_rows.len() as f64
}

/// The source model's soft predictions of one image, the reference of the stage-1 guards.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SoftReference {
    /// Soft-argmax points `(u, v)` in image pixels: VP, left border point, right border point.
    pub points: [[f32; 2]; 3],
    /// Entropy (nats) of each channel's softmax distribution.
    pub entropy: [f32; 3],
}

/// Replace the two border points of each reference by `from`'s (same images, same order); the
/// VP and the entropies stay (`stage1.border_reference = source`).
pub fn take_border_points(references: &mut [SoftReference], from: &[SoftReference]) {
    for (r, f) in references.iter_mut().zip(from) {
        r.points[1] = f.points[1];
        r.points[2] = f.points[2];
    }
}

/// The soft-argmax points `[N, 3, 2]` and softmax entropies `[N, 3]` of every image of a
/// feature batch `[N, D, h, w]`.
pub fn soft_predictions(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    features: Tensor<4>,
) -> (Tensor<3>, Tensor<2>) {
    codec.soft_argmax_entropy(decoder.forward(features))
}

/// The weights of the stage-1 loss's guard terms (see [`stage1_loss`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage1Weights {
    /// VP tether (`stage1.tether_weight`).
    pub tether: f64,
    /// VP heatmap sharpness (`stage1.sharpness_weight`).
    pub sharpness: f64,
    /// Border-point tether (`stage1.border_tether_weight`).
    pub border_tether: f64,
    /// Intercept tether (`stage1.intercept_tether_weight`).
    pub intercept_tether: f64,
    /// Horizon band guard (`stage1.horizon_weight`).
    pub horizon: f64,
    /// The image rows `[v_min, v_max]` (px) between which the VP lies for robot pitch within
    /// `stage1.max_pitch_deg` (see [`horizon_band`]).
    pub horizon_band: [f64; 2],
}

/// The rows between which the vanishing point of the crop rows lies when the robot's pitch is
/// within `±max_pitch_deg`, for a camera with focal length `fy` and principal row `cy` (px),
/// tilted down by `tilt_down_deg`: the row direction projects to
/// `v = cy - fy * tan(tilt - pitch)` whatever the heading (a rotation about the vertical axis
/// keeps the direction horizontal); roll, at most a few degrees, is ignored (it moves the VP by
/// `(u - cx) * sin(roll)`, a few pixels near the image centre).
pub fn horizon_band(fy: f64, cy: f64, tilt_down_deg: f64, max_pitch_deg: f64) -> [f64; 2] {
    let row = |pitch_deg: f64| cy - fy * (tilt_down_deg - pitch_deg).to_radians().tan();
    let (a, b) = (row(-max_pitch_deg), row(max_pitch_deg));
    [a.min(b), a.max(b)]
}

/// The terms of the stage-1 loss of one batch.
pub struct Stage1Loss {
    /// `disparity + w_t * tether + w_s * sharpness + w_b * border_tether + w_i *
    /// intercept_tether + w_h * horizon`, `[1]`.
    pub total: Tensor<1>,
    /// Mean over pairs of the L1 distance (px) between the left and right soft-argmax VPs.
    pub disparity: Tensor<1>,
    /// Mean over images of the L1 distance (px) of the VP from the source model's.
    pub tether: Tensor<1>,
    /// Mean over images of how far (nats) the VP softmax entropy rose above the source
    /// model's: `max(0, H - H_source)`.
    pub sharpness: Tensor<1>,
    /// Mean over images of the L1 distance (px) of the two border points from the source
    /// model's.
    pub border_tether: Tensor<1>,
    /// Mean over images of how far (px) the VP row lies outside the horizon band.
    pub horizon: Tensor<1>,
    /// Mean over images of the L1 distance (px) of the two soft intercepts
    /// ([`soft_intercepts`]) from the source model's.
    pub intercept_tether: Tensor<1>,
    /// Per pair, the Euclidean soft-argmax VP disparity (px), detached.
    pub pair_disparity: Tensor<1>,
}

/// The intercepts implied by soft-argmax points `[N, 3, 2]` (VP, left and right border
/// points): the u (px) where the line from the VP through each border point meets the bottom
/// row `v = bottom_row`, `[N, 2]`. This is how the codec decodes intercepts, written with
/// tensors so that it is differentiable. The extension factor
/// `t = (bottom_row - VP_v) / (B_v - VP_v)` is capped at `max_extension` (the codec's
/// `max_line_extension`, as in its decode; a border point almost level with the VP), which
/// keeps the value and its gradient bounded.
pub fn soft_intercepts(points: Tensor<3>, bottom_row: f64, max_extension: f64) -> Tensor<2> {
    let [n, _, _] = points.dims();
    let vp = points.clone().narrow(1, 0, 1);
    let (vp_u, vp_v) = (
        vp.clone().narrow(2, 0, 1).reshape([n, 1]),
        vp.narrow(2, 1, 1).reshape([n, 1]),
    );
    let border = points.narrow(1, 1, 2);
    let (b_u, b_v) = (
        border.clone().narrow(2, 0, 1).reshape([n, 2]),
        border.narrow(2, 1, 1).reshape([n, 2]),
    );
    let below = vp_v.clone().neg().add_scalar(bottom_row);
    let rise = (b_v - vp_v).max_pair(below.clone().div_scalar(max_extension));
    let t = below / rise;
    vp_u.clone() + (b_u - vp_u) * t
}

/// The stage-1 loss of a batch of `B` pairs: one forward pass over the `2B` images (left images
/// first), so batch norms see both views.
///
/// Besides the stereo disparity of the soft-argmax VPs, five guard terms against the trivial
/// minimum (both images agreeing on a wrong point) and against damage to the intercepts; the
/// first four compare with the reference model's soft predictions of the same image (the model
/// after AdaBN, or for the border and intercept tethers the `stage1.border_reference` one):
/// - the VP tether: `0.5 * (|VP_L - VP_L,src|_1 + |VP_R - VP_R,src|_1)` per pair;
/// - sharpness: the rise of the VP softmax entropy above the source's (a network that flattens
///   its VP heatmap moves both soft-argmax points to the map centre and so lowers the
///   disparity without finding the VP; this term makes flattening cost);
/// - the border tether: `|B - B_src|_1` of the two border-point channels (the VP loss says
///   nothing about them, but the whole decoder is updated);
/// - the intercept tether: `|I - I_src|` of the two intercepts implied by the soft VP and
///   border points ([`soft_intercepts`]). The border tether alone lets the intercepts move when
///   the VP does: the codec continues the line from the VP through the border point to the
///   bottom row, so a border point on a side edge pivots the intercept with every VP move;
/// - the horizon guard: how far the VP row lies outside the band the rig and a bounded robot
///   pitch allow ([`horizon_band`]). The disparity is blind to a VP that is wrong by the same
///   amount in both images, e.g. too high; the rig's tilt and a pitch bound are not.
///
/// # Shapes
/// - `left`, `right`: `[B, D, h, w]`
/// - `source_left`, `source_right`: the references of the `B` left and right images
pub fn stage1_loss(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    left: Tensor<4>,
    right: Tensor<4>,
    source_left: &[SoftReference],
    source_right: &[SoftReference],
    weights: Stage1Weights,
) -> Stage1Loss {
    let (points, entropy) = soft_predictions(decoder, codec, Tensor::cat(vec![left, right], 0));
    stage1_terms(points, entropy, codec, source_left, source_right, weights)
}

/// The terms of [`stage1_loss`] from the soft predictions of the `2B` images (left images
/// first): `points` `[2B, 3, 2]` (soft-argmax VP and border points, px), `entropy` `[2B, 3]`
/// (their softmax entropies, nats).
pub fn stage1_terms(
    points: Tensor<3>,
    entropy: Tensor<2>,
    codec: &HeatmapCodec,
    source_left: &[SoftReference],
    source_right: &[SoftReference],
    weights: Stage1Weights,
) -> Stage1Loss {
    let [n2, _, _] = points.dims();
    let b = n2 / 2;
    let device = points.device();
    let refs: Vec<&SoftReference> = source_left.iter().chain(source_right).collect();
    let n = refs.len();
    let ref_points: Vec<f32> = refs
        .iter()
        .flat_map(|r| r.points.iter().flatten().copied())
        .collect();
    let ref_points: Tensor<3> = Tensor::from_data(TensorData::new(ref_points, [n, 3, 2]), &device);
    let ref_entropy: Vec<f32> = refs.iter().map(|r| r.entropy[0]).collect();
    let ref_entropy: Tensor<1> = Tensor::from_data(TensorData::new(ref_entropy, [n]), &device);

    let vp = points.clone().narrow(1, 0, 1).reshape([2 * b, 2]);
    let vl = vp.clone().narrow(0, 0, b);
    let vr = vp.narrow(0, b, b);
    let diff = vl - vr;
    let pair_disparity = diff
        .clone()
        .detach()
        .square()
        .sum_dim(1)
        .sqrt()
        .reshape([b]);
    let disparity = diff.abs().sum_dim(1).mean();
    let moved = (points.clone() - ref_points.clone())
        .abs()
        .sum_dim(2)
        .reshape([2 * b, 3]);
    // Per image, so that the mean over the 2B images is the per-pair half sum.
    let tether = moved.clone().narrow(1, 0, 1).mean();
    let border_tether = moved.narrow(1, 1, 2).sum_dim(1).mean();
    let vp_rows = points
        .clone()
        .narrow(1, 0, 1)
        .narrow(2, 1, 1)
        .reshape([2 * b]);
    let [v_min, v_max] = weights.horizon_band;
    let horizon = (vp_rows.clone().neg().add_scalar(v_min).clamp_min(0.0)
        + vp_rows.sub_scalar(v_max).clamp_min(0.0))
    .mean();
    let bottom_row = codec.bottom_row();
    let max_t = codec.config().max_line_extension;
    let intercept_tether = (soft_intercepts(points.clone(), bottom_row, max_t)
        - soft_intercepts(ref_points, bottom_row, max_t))
    .abs()
    .sum_dim(1)
    .mean();
    let vp_entropy = entropy.narrow(1, 0, 1).reshape([2 * b]);
    let sharpness = (vp_entropy - ref_entropy).clamp_min(0.0).mean();
    let total = disparity.clone()
        + tether.clone() * weights.tether
        + sharpness.clone() * weights.sharpness
        + border_tether.clone() * weights.border_tether
        + horizon.clone() * weights.horizon
        + intercept_tether.clone() * weights.intercept_tether;
    Stage1Loss {
        total,
        disparity,
        tether,
        sharpness,
        border_tether,
        horizon,
        intercept_tether,
        pair_disparity,
    }
}

/// The source model's soft predictions (points and entropies) of every row `0..rows`
/// (inference mode): the references of the stage-1 guards.
pub(super) fn soft_references(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    table: &FeatureTable,
    rows: usize,
    device: &Device,
) -> Result<Vec<SoftReference>, TrainError> {
    let model = decoder.valid();
    let items: Vec<(usize, bool)> = (0..rows).map(|i| (i, false)).collect();
    let mut out = Vec::with_capacity(rows);
    let to_vec = |t: burn::tensor::TensorData| t.convert::<f32>().try_into_vec::<f32>();
    for chunk in items.chunks(INFERENCE_BATCH) {
        let (points, entropy) = soft_predictions(&model, codec, table.batch(chunk, device)?);
        let points = to_vec(points.into_data())?;
        let entropy = to_vec(entropy.into_data())?;
        out.extend(
            points
                .chunks(6)
                .zip(entropy.chunks(3))
                .map(|(p, e)| SoftReference {
                    points: [[p[0], p[1]], [p[2], p[3]], [p[4], p[5]]],
                    entropy: [e[0], e[1], e[2]],
                }),
        );
    }
    Ok(out)
}

pub(super) fn stereo_predictions(
    pairs: &[TargetPair],
    predicted: &[DecodedKeypoints],
) -> Vec<(KeypointTriple, KeypointTriple)> {
    pairs
        .iter()
        .filter_map(|p| {
            p.right
                .map(|r| (predicted[p.left].keypoints, predicted[r].keypoints))
        })
        .collect()
}

pub(super) fn std_u(points: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = points.filter(|x| x.is_finite()).collect();
    if v.len() < 2 {
        return 0.0;
    }
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
}

/// The gate and stage 1; `decoder` is updated when stage 1 runs.
pub(super) fn run_stage1(
    ctx: &Ctx<'_>,
    labeler: &PseudoLabeler,
    decoder: &mut KeypointDecoder,
    pre_adabn: &KeypointDecoder,
    kept: Step,
    report: &mut AdaptReport,
) -> Result<Stage1Report, TrainError> {
    let config = ctx.config;
    let codec = &ctx.source.codec;
    let target = ctx.target;
    let skipped = |skip: Stage1Skip| Stage1Report {
        status: Stage1Status::Skipped(skip),
        steps: Vec::new(),
        after: None,
        vp_spread_px: [0.0; 2],
        vp_shift_px: 0.0,
        border_candidates: Vec::new(),
        seconds: 0.0,
    };
    if !target.stereo {
        return Ok(skipped(Stage1Skip::Monocular));
    }
    let predicted = predict_rows(decoder, codec, &target.table, ctx.rows(), &ctx.infer)?;
    let mut gate = self::gate(
        &stereo_predictions(&target.pairs, &predicted),
        config.gate.vp_disparity_px,
        config.gate.min_fraction,
    );
    let cam = &target.dataset.rig.camera;
    let horizon_band = horizon_band(
        cam.fy,
        cam.cy,
        target.dataset.rig.mount.tilt_down_deg,
        config.stage1.max_pitch_deg,
    );
    if let Some(limit) = config.gate.horizon_fraction {
        let rows: Vec<f64> = predicted
            .iter()
            .map(|p| p.keypoints.vanishing_point[1])
            .collect();
        let outside = outside_horizon_fraction(&rows, horizon_band);
        gate.outside_horizon_fraction = Some(outside);
        if !gate.adapt && gate.pairs > 0 && outside > limit {
            gate.adapt = true;
            report.notes.push(format!(
                "gate: the VPs agree between the views ({:.1} % of pairs over {} px) but {:.1} % of \
                 the VP rows lie outside the horizon band [{:.1}, {:.1}] px (more than {:.0} %): \
                 stage 1 runs",
                100.0 * gate.fraction,
                gate.threshold_px,
                100.0 * outside,
                horizon_band[0],
                horizon_band[1],
                100.0 * limit
            ));
        }
    }
    report.gate = Some(gate.clone());
    match config.method {
        Method::None => return Ok(skipped(Stage1Skip::MethodNone)),
        Method::Oracle => return Ok(skipped(Stage1Skip::MethodOracle)),
        _ => {}
    }
    if !gate.adapt {
        let skip = Stage1Skip::Gate {
            fraction: gate.fraction,
            over_threshold: gate.over_threshold,
            pairs: gate.pairs,
            threshold_px: gate.threshold_px,
            min_fraction: gate.min_fraction,
        };
        report.notes.push(Stage1Status::Skipped(skip).to_string());
        return Ok(skipped(skip));
    }
    if config.stage1.steps == 0 {
        return Ok(skipped(Stage1Skip::NoSteps));
    }
    let spread_before = std_u(
        target
            .pairs
            .iter()
            .map(|p| predicted[p.left].keypoints.vanishing_point[0]),
    );
    let adapted = soft_references(decoder, codec, &target.table, ctx.rows(), &ctx.infer)?;
    let candidates: &[BorderReference] = match config.stage1.border_reference {
        BorderReference::BestFit => &[BorderReference::Adapted, BorderReference::Source],
        BorderReference::Adapted => &[BorderReference::Adapted],
        BorderReference::Source => &[BorderReference::Source],
    };
    let judging = ctx.judges();
    let run_candidate = |reference: BorderReference,
                         protect: f64,
                         report: &mut AdaptReport|
     -> Result<Stage1Run, TrainError> {
        let mut references = adapted.clone();
        if reference == BorderReference::Source {
            let before_adabn =
                soft_references(pre_adabn, codec, &target.table, ctx.rows(), &ctx.infer)?;
            take_border_points(&mut references, &before_adabn);
        }
        let (model, steps) =
            train_stage1(ctx, decoder, &references, horizon_band, reference, protect)?;
        let predicted = predict_rows(&model, codec, &target.table, ctx.rows(), &ctx.infer)?;
        let label = if protect > 1.0 {
            format!("{}, intercepts protected", reference.name())
        } else {
            reference.name().to_string()
        };
        let name = format!("stage 1 ({label})");
        let fit = (candidates.len() > 1)
            .then(|| stage2::prior_fit(labeler, &target.pairs, &predicted, &name));
        let (worst_ratio, kept_by_evidence) = if judging {
            let after = ctx.evidence_of(labeler, &model, &name, report)?;
            let before = ctx.evidence_of(labeler, decoder, &kept.to_string(), report)?;
            let rule = &ctx.config.stage2.evidence;
            (
                Some(rule.worst_ratio(&before, &after)),
                rule.judge(&before, &after).kept,
            )
        } else {
            (None, true)
        };
        Ok(Stage1Run {
            model,
            steps,
            predicted,
            kept_by_evidence,
            candidate: BorderCandidate {
                border_reference: label,
                fit,
                worst_ratio,
                chosen: false,
            },
        })
    };
    let mut tried: Vec<Stage1Run> = Vec::new();
    for &reference in candidates {
        tried.push(run_candidate(reference, 1.0, report)?);
    }
    // Protection: where the evidence rejects every candidate (typically a VP that moved while an
    // intercept got worse), stage 1 runs once more from each border reference with the border
    // and intercept tethers `STAGE1_PROTECT` times stronger.
    if judging && !tried.iter().any(|t| t.kept_by_evidence) {
        report.notes.push(format!(
            "stage 1: every candidate worse on a keypoint by the evidence; running again with the \
             border and intercept tethers x{STAGE1_PROTECT}"
        ));
        for &reference in candidates {
            tried.push(run_candidate(reference, STAGE1_PROTECT, report)?);
        }
    }
    // With `stage2.keep = evidence`, the candidate whose worst veto signal changed least (or
    // improved most) by the evidence wins; otherwise the lowest median prior misfit. The first
    // candidate (`adapted`) on a tie or where nothing could be measured.
    let score = |c: &BorderCandidate| {
        c.worst_ratio
            .or_else(|| c.fit.as_ref().and_then(|f| f.median_px))
            .filter(|v| v.is_finite())
            .unwrap_or(f64::INFINITY)
    };
    let mut chosen = 0;
    for (i, t) in tried.iter().enumerate().skip(1) {
        if score(&t.candidate) < score(&tried[chosen].candidate) {
            chosen = i;
        }
    }
    tried[chosen].candidate.chosen = true;
    let border_candidates: Vec<BorderCandidate> = if tried.len() > 1 {
        tried.iter().map(|t| t.candidate.clone()).collect()
    } else {
        Vec::new()
    };
    if let Some(choice) = report::border_choice(&border_candidates) {
        report.notes.push(format!(
            "stage 1: border reference chosen by the label-free evidence: {choice}"
        ));
    }
    let Stage1Run {
        model,
        steps,
        predicted: after_pred,
        ..
    } = tried.swap_remove(chosen);
    *decoder = model;
    let after = self::gate(
        &stereo_predictions(&target.pairs, &after_pred),
        config.gate.vp_disparity_px,
        config.gate.min_fraction,
    );
    let spread_after = std_u(
        target
            .pairs
            .iter()
            .map(|p| after_pred[p.left].keypoints.vanishing_point[0]),
    );
    let shift: Vec<f64> = target
        .pairs
        .iter()
        .map(|p| {
            distance(
                predicted[p.left].keypoints.vanishing_point,
                after_pred[p.left].keypoints.vanishing_point,
            )
        })
        .filter(|d| d.is_finite())
        .collect();
    Ok(Stage1Report {
        status: Stage1Status::Ran,
        steps,
        border_candidates,
        after: Some(after),
        vp_spread_px: [spread_before, spread_after],
        vp_shift_px: shift.iter().sum::<f64>() / shift.len().max(1) as f64,
        seconds: 0.0,
    })
}

/// One stage-1 run of a border-reference candidate: the trained model, its step log, its
/// predictions on the adapt rows and its report entry.
pub(super) struct Stage1Run {
    model: KeypointDecoder,
    steps: Vec<Stage1Step>,
    predicted: Vec<DecodedKeypoints>,
    /// Whether the evidence rule would keep it over the model stage 1 starts from (`true` when
    /// the run does not judge).
    kept_by_evidence: bool,
    candidate: BorderCandidate,
}

/// How much stronger the border and intercept tethers are in stage 1's protected run.
pub(super) const STAGE1_PROTECT: f64 = 10.0;

/// Stage 1's optimiser steps from `start` with the tethers' `references` (one per feature
/// row); returns the trained model and the per-step log.
pub(super) fn train_stage1(
    ctx: &Ctx<'_>,
    start: &KeypointDecoder,
    source: &[SoftReference],
    horizon_band: [f64; 2],
    reference: BorderReference,
    protect: f64,
) -> Result<(KeypointDecoder, Vec<Stage1Step>), TrainError> {
    let config = ctx.config;
    let codec = &ctx.source.codec;
    let target = ctx.target;
    let stereo: Vec<&TargetPair> = target.pairs.iter().filter(|p| p.right.is_some()).collect();
    let n = stereo.len();
    let batch = config.stage1.batch_pairs.min(n).max(1);
    let per_epoch = n.div_ceil(batch);
    let s1 = &config.stage1;
    let mut trainer = Trainer::new(
        start
            .clone()
            .with_trainable(TrainableParts::from(s1.parts))
            .with_batch_statistics(s1.batch_statistics),
        &s1.optimizer,
        s1.schedule,
        s1.steps,
    );
    let mut steps = Vec::with_capacity(s1.steps);
    ctx.opts.progress.start(
        s1.steps as u64,
        &format!("stage 1 (stereo VP, border reference {})", reference.name()),
    );
    for step in 0..s1.steps {
        let order = epoch_order(n, config.seed, step / per_epoch, false);
        let chunk: Vec<usize> = order
            .chunks(batch)
            .nth(step % per_epoch)
            .map(|c| c.iter().map(|x| x.0).collect())
            .unwrap_or_default();
        let left_rows: Vec<usize> = chunk.iter().map(|&i| stereo[i].left).collect();
        let right_rows: Vec<usize> = chunk.iter().filter_map(|&i| stereo[i].right).collect();
        let li: Vec<(usize, bool)> = left_rows.iter().map(|&r| (r, false)).collect();
        let ri: Vec<(usize, bool)> = right_rows.iter().map(|&r| (r, false)).collect();
        let fl = target.table.batch(&li, &ctx.device)?;
        let fr = target.table.batch(&ri, &ctx.device)?;
        let sl: Vec<SoftReference> = left_rows.iter().map(|&r| source[r]).collect();
        let sr: Vec<SoftReference> = right_rows.iter().map(|&r| source[r]).collect();
        let weights = Stage1Weights {
            tether: s1.tether_weight,
            sharpness: s1.sharpness_weight,
            border_tether: s1.border_tether_weight * protect,
            intercept_tether: s1.intercept_tether_weight * protect,
            horizon: s1.horizon_weight,
            horizon_band,
        };
        let mut terms = None;
        let loss = trainer
            .step(|m| {
                let l = stage1_loss(m, codec, fl, fr, &sl, &sr, weights);
                terms = Some((
                    l.disparity.detach(),
                    l.tether.detach(),
                    l.sharpness.detach(),
                    l.border_tether.detach(),
                    l.horizon.detach(),
                    l.intercept_tether.detach(),
                    l.pair_disparity,
                ));
                l.total
            })
            .map_err(|e| match e {
                TrainError::NonFiniteLoss { step, value } => {
                    TrainError::Stage1NotFinite { step, value }
                }
                other => other,
            })?;
        let (disparity, tether, sharpness, border, horizon, intercepts, per_pair) =
            terms.ok_or(TrainError::NothingToTrain)?;
        let per_pair: Vec<f32> = per_pair.into_data().try_into_vec_as::<f32>()?;
        let over = per_pair
            .iter()
            .filter(|d| !(f64::from(**d) <= config.gate.vp_disparity_px))
            .count();
        steps.push(Stage1Step {
            step: step + 1,
            loss,
            disparity_px: f64::from(disparity.into_scalar::<f32>()),
            tether_px: f64::from(tether.into_scalar::<f32>()),
            sharpness_nats: f64::from(sharpness.into_scalar::<f32>()),
            border_tether_px: f64::from(border.into_scalar::<f32>()),
            horizon_px: f64::from(horizon.into_scalar::<f32>()),
            intercept_tether_px: f64::from(intercepts.into_scalar::<f32>()),
            fraction_over_threshold: over as f64 / per_pair.len().max(1) as f64,
        });
        ctx.opts.progress.inc(1);
        ctx.opts.progress.status(&format!("loss {loss:.3}"));
    }
    ctx.opts.progress.finish();
    Ok((trainer.into_model(), steps))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `take_border_points` swaps in the two border points only.
    #[test]
    fn border_points_come_from_the_other_reference() {
        let r = |base: f32| SoftReference {
            points: [
                [base, base + 1.0],
                [base + 2.0, base + 3.0],
                [base + 4.0, base + 5.0],
            ],
            entropy: [base, base, base],
        };
        let mut refs = vec![r(0.0), r(10.0)];
        take_border_points(&mut refs, &[r(100.0), r(200.0)]);
        assert_eq!(refs[0].points, [[0.0, 1.0], [102.0, 103.0], [104.0, 105.0]]);
        assert_eq!(
            refs[1].points,
            [[10.0, 11.0], [202.0, 203.0], [204.0, 205.0]]
        );
        assert_eq!(refs[1].entropy, [10.0; 3]);
    }

    /// Each term of the stage-1 loss, and the total, on hand-built soft predictions of one pair
    /// (border points on the bottom row, so that each intercept is its border point's u).
    #[test]
    fn stage1_terms_have_their_documented_values() -> Result<(), Box<dyn std::error::Error>> {
        use adacrop_model::codec::HeatmapCodecConfig;
        let device = adacrop_model::backend::default_device();
        let codec = HeatmapCodec::new(HeatmapCodecConfig::new((320, 224), (64, 88)))?;
        let points = |rows: [[f32; 2]; 6]| {
            let flat: Vec<f32> = rows.iter().flatten().copied().collect();
            Tensor::<3>::from_data(TensorData::new(flat, [2, 3, 2]), &device)
        };
        // Left image: VP (100, 90); right: VP (104, 93).
        let predicted = points([
            [100.0, 90.0],
            [10.0, 223.0],
            [300.0, 223.0],
            [104.0, 93.0],
            [20.0, 223.0],
            [290.0, 223.0],
        ]);
        let entropy = Tensor::<2>::from_data(
            TensorData::new(vec![2.0f32, 0.0, 0.0, 1.0, 0.0, 0.0], [2, 3]),
            &device,
        );
        let reference = |vp: [f32; 2], l: f32, r: f32, h: f32| SoftReference {
            points: [vp, [l, 223.0], [r, 223.0]],
            entropy: [h, 0.0, 0.0],
        };
        let left = [reference([100.0, 95.0], 12.0, 297.0, 1.5)];
        let right = [reference([110.0, 93.0], 20.0, 294.0, 1.2)];
        let weights = Stage1Weights {
            tether: 0.5,
            sharpness: 10.0,
            border_tether: 0.5,
            intercept_tether: 0.5,
            horizon: 1.0,
            horizon_band: [95.0, 100.0],
        };
        let value = |t: &Tensor<1>| t.clone().into_scalar::<f32>();
        let loss = stage1_terms(predicted, entropy.clone(), &codec, &left, &right, weights);
        // |100 - 104| + |90 - 93|.
        assert!((value(&loss.disparity) - 7.0).abs() < 1e-4);
        // Mean over the two images of |VP - VP_ref|_1: (0 + 5 + 6 + 0) / 2.
        assert!((value(&loss.tether) - 5.5).abs() < 1e-4);
        // Entropy rises only above the reference: max(0, 2 - 1.5), max(0, 1 - 1.2).
        assert!((value(&loss.sharpness) - 0.25).abs() < 1e-4);
        // Border points: (2 + 3) and (0 + 4) px.
        assert!((value(&loss.border_tether) - 4.5).abs() < 1e-4);
        assert!((value(&loss.intercept_tether) - 4.5).abs() < 1e-4);
        // Both VP rows lie above the band [95, 100]: by 5 and 2 px.
        assert!((value(&loss.horizon) - 3.5).abs() < 1e-4);
        let total = 7.0 + 0.5 * 5.5 + 10.0 * 0.25 + 0.5 * 4.5 + 0.5 * 4.5 + 3.5;
        assert!((value(&loss.total) - total).abs() < 1e-3);
        assert!((value(&loss.pair_disparity) - 5.0).abs() < 1e-4);

        // VPs inside the band, on their references: no horizon, tether or disparity cost.
        let inside = points([
            [100.0, 97.0],
            [12.0, 223.0],
            [297.0, 223.0],
            [100.0, 97.0],
            [20.0, 223.0],
            [294.0, 223.0],
        ]);
        let on_refs = [reference([100.0, 97.0], 12.0, 297.0, 2.0)];
        let on_refs_right = [reference([100.0, 97.0], 20.0, 294.0, 1.0)];
        let loss = stage1_terms(inside, entropy, &codec, &on_refs, &on_refs_right, weights);
        for term in [
            &loss.disparity,
            &loss.tether,
            &loss.sharpness,
            &loss.border_tether,
            &loss.intercept_tether,
            &loss.horizon,
            &loss.total,
        ] {
            assert!(value(term).abs() < 1e-4, "{}", value(term));
        }
        Ok(())
    }

    fn triple(vp: Keypoint) -> KeypointTriple {
        KeypointTriple {
            vanishing_point: vp,
            left_intercept: [0.0, 223.0],
            right_intercept: [319.0, 223.0],
        }
    }

    /// The soft intercepts continue VP -> border point to the bottom row, as the codec's decode
    /// does, with the extension capped for a border point level with the VP.
    #[test]
    fn soft_intercepts_continue_the_row_lines_to_the_bottom_row() {
        let device = adacrop_model::backend::default_device();
        let points = Tensor::<3>::from_data(
            TensorData::new(
                vec![
                    // VP, left border point on the left edge, right one on the bottom row.
                    160.0f32, 100.0, 0.0, 150.0, 300.0, 223.0, //
                    // Right border point 1 px below the VP: the extension is capped at 10.
                    160.0, 100.0, 0.0, 223.0, 319.0, 101.0,
                ],
                [2, 3, 2],
            ),
            &device,
        );
        let got: Vec<f32> = soft_intercepts(points, 223.0, 10.0)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        let want = [
            160.0 - 160.0 * 123.0 / 50.0,
            300.0,
            0.0,
            160.0 + 159.0 * 10.0,
        ];
        assert_eq!(got.len(), 4);
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-3, "{got:?} vs {want:?}");
        }
    }

    /// On sharp heatmaps `soft_intercepts` of the soft-argmax points agrees with the codec's
    /// decode, including a capped line (both use the codec's `max_line_extension`).
    #[test]
    fn soft_intercepts_agree_with_the_codec_decode() -> Result<(), Box<dyn std::error::Error>> {
        use adacrop_model::codec::HeatmapCodecConfig;
        let codec = HeatmapCodec::new(HeatmapCodecConfig {
            sigma: 1.0,
            ..HeatmapCodecConfig::new((320, 224), (64, 88))
        })?;
        let hw = 64 * 88;
        let triple = |vp: Keypoint, l: f64, r: f64| KeypointTriple {
            vanishing_point: vp,
            left_intercept: [l, 223.0],
            right_intercept: [r, 223.0],
        };
        // In-image and off-image intercepts, then a left border point almost level with the VP
        // (spliced in from another triple's VP channel: t = 163 / 6 > 10, capped).
        let mut maps = codec.encode(&triple([150.0, 70.0], 40.0, 420.0))?.heatmaps;
        maps.extend(
            codec
                .encode(&triple([160.0, 60.0], -120.0, 290.0))?
                .heatmaps,
        );
        let mut capped = codec.encode(&triple([160.0, 60.0], 30.0, 300.0))?.heatmaps;
        let level = codec.encode(&triple([20.0, 66.0], 10.0, 300.0))?.heatmaps;
        capped[hw..2 * hw].copy_from_slice(&level[..hw]);
        maps.extend(capped);
        let device = adacrop_model::backend::default_device();
        let heatmaps = Tensor::<4>::from_data(TensorData::new(maps, [3, 3, 64, 88]), &device);
        let decoded = codec.decode_batch(heatmaps.clone())?;
        assert_eq!(decoded[2].capped_lines, [true, false]);
        let soft: Vec<f32> = soft_intercepts(
            codec.soft_argmax(heatmaps),
            codec.bottom_row(),
            codec.config().max_line_extension,
        )
        .into_data()
        .try_to_vec::<f32>()?;
        for (i, d) in decoded.iter().enumerate() {
            let want = [
                d.keypoints.left_intercept[0],
                d.keypoints.right_intercept[0],
            ];
            for side in 0..2 {
                let got = f64::from(soft[2 * i + side]);
                // The soft-argmax is biased by up to ~1.3 px next to the border, and the
                // extension multiplies that (at most 10x on the capped line).
                let tol = if d.capped_lines[side] { 15.0 } else { 4.0 };
                assert!(
                    (got - want[side]).abs() < tol,
                    "image {i} side {side}: soft {got} vs decoded {}",
                    want[side]
                );
            }
        }
        Ok(())
    }

    #[test]
    fn gate_counts_pairs_over_the_threshold_strictly() {
        // Disparities 0, 5, 10 (not over), 10.5, 30, NaN (over): 3 of 6.
        let pairs: Vec<_> = [0.0, 5.0, 10.0, 10.5, 30.0, f64::NAN]
            .iter()
            .map(|&d| (triple([160.0, 80.0]), triple([160.0 + d, 80.0])))
            .collect();
        let g = gate(&pairs, 10.0, 0.5);
        assert_eq!(g.pairs, 6);
        assert_eq!(g.over_threshold, 3);
        assert!((g.fraction - 0.5).abs() < 1e-12);
        // Exactly half is not "more than 50 %".
        assert!(!g.adapt);
        assert!((g.mean_disparity_px - 55.5 / 5.0).abs() < 1e-9);
        // One more inconsistent pair tips it.
        let mut more = pairs.clone();
        more.push((triple([160.0, 80.0]), triple([160.0, 100.0])));
        let g = gate(&more, 10.0, 0.5);
        assert_eq!(g.over_threshold, 4);
        assert!(g.adapt);
        // A laxer threshold turns it off again.
        assert!(!gate(&more, 25.0, 0.5).adapt);
        // No stereo pair: no adaptation.
        let g = gate(&[], 10.0, 0.5);
        assert!(!g.adapt);
        assert_eq!(g.fraction, 0.0);
    }

    #[test]
    fn outside_horizon_fraction_counts_rows_outside_the_band() {
        let band = [40.0, 80.0];
        assert_eq!(outside_horizon_fraction(&[], band), 0.0);
        let rows = [39.9, 40.0, 60.0, 80.0, 80.1, f64::NAN, 100.0, 50.0];
        assert!((outside_horizon_fraction(&rows, band) - 4.0 / 8.0).abs() < 1e-12);
    }

    #[test]
    fn horizon_band_brackets_the_canonical_vp_row() {
        // Default rig: fy 177, cy 112, tilt 5 deg: the canonical VP row is 96.51 (the prior's).
        let [lo, hi] = horizon_band(177.0, 112.0, 5.0, 5.0);
        let canonical = 112.0 - 177.0 * 5f64.to_radians().tan();
        assert!((canonical - 96.51).abs() < 0.01);
        assert!(lo < canonical && canonical < hi);
        // Pitch +5 deg (nose up, cancelling the 5 deg tilt) puts the VP on the principal row;
        // the band is fy tan(10 deg) = 31.2 px.
        assert!((hi - 112.0).abs() < 1e-9, "{hi}");
        assert!(
            (hi - lo - 177.0 * 10f64.to_radians().tan()).abs() < 1e-9,
            "{}",
            hi - lo
        );
        // A zero bound collapses it onto the canonical row.
        let [a, b] = horizon_band(177.0, 112.0, 5.0, 0.0);
        assert!((a - canonical).abs() < 1e-9 && (b - canonical).abs() < 1e-9);
    }
}
