//! Stage 1: the gate on the source model's stereo VP disparity, and the stereo vanishing-point
//! loss (left vs right soft-argmax VP, zero for a point at infinity in a rectified pair) with the
//! tether that guards it against the trivial minimum.

use adacrop_geometry::{Keypoint, KeypointTriple};
use adacrop_model::codec::HeatmapCodec;
use adacrop_model::decoder::KeypointDecoder;
use burn::tensor::{Device, Tensor, TensorData};

use crate::adapt::report::GateDecision;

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
    }
}

/// The soft-argmax VP of every image of a feature batch.
///
/// # Shapes
/// - `features`: `[N, D, h, w]`
/// - returns: `[N, 2]` (u, v) in image pixels
pub fn soft_vp(decoder: &KeypointDecoder, codec: &HeatmapCodec, features: Tensor<4>) -> Tensor<2> {
    let points = codec.soft_argmax(decoder.forward(features));
    let [n, _, _] = points.dims();
    points.narrow(1, 0, 1).reshape([n, 2])
}

/// The terms of the stage-1 loss of one batch.
pub struct Stage1Loss {
    /// `disparity + tether_weight * tether`, `[1]`.
    pub total: Tensor<1>,
    /// Mean over pairs of the L1 distance (px) between the left and right soft-argmax VPs.
    pub disparity: Tensor<1>,
    /// Mean over images of the L1 distance (px) of the VP from the source model's.
    pub tether: Tensor<1>,
    /// Per pair, the Euclidean soft-argmax VP disparity (px), detached.
    pub pair_disparity: Tensor<1>,
}

/// The stage-1 loss of a batch of `B` pairs: one forward pass over the `2B` images (left images
/// first), so batch norms see both views.
///
/// # Shapes
/// - `left`, `right`: `[B, D, h, w]`
/// - `source_left`, `source_right`: `[B, 2]`, the source model's soft-argmax VPs
pub fn stage1_loss(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    left: Tensor<4>,
    right: Tensor<4>,
    source_left: Tensor<2>,
    source_right: Tensor<2>,
    tether_weight: f64,
) -> Stage1Loss {
    let [b, _, _, _] = left.dims();
    let vp = soft_vp(decoder, codec, Tensor::cat(vec![left, right], 0));
    let vl = vp.clone().narrow(0, 0, b);
    let vr = vp.narrow(0, b, b);
    let diff = vl.clone() - vr.clone();
    let pair_disparity = diff
        .clone()
        .detach()
        .square()
        .sum_dim(1)
        .sqrt()
        .reshape([b]);
    let disparity = diff.abs().sum_dim(1).mean();
    let tether =
        ((vl - source_left).abs().sum_dim(1) + (vr - source_right).abs().sum_dim(1)).mean() * 0.5;
    let total = disparity.clone() + tether.clone() * tether_weight;
    Stage1Loss {
        total,
        disparity,
        tether,
        pair_disparity,
    }
}

/// Rows `rows` of a `[*, 2]` table of points as a tensor `[rows.len(), 2]`.
pub fn points_tensor(points: &[[f32; 2]], rows: &[usize], device: &Device) -> Tensor<2> {
    let data: Vec<f32> = rows.iter().flat_map(|&r| points[r]).collect();
    Tensor::from_data(TensorData::new(data, [rows.len(), 2]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn triple(vp: Keypoint) -> KeypointTriple {
        KeypointTriple {
            vanishing_point: vp,
            left_intercept: [0.0, 223.0],
            right_intercept: [319.0, 223.0],
        }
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
}
