//! Training losses on decoder heatmaps.

use burn::tensor::Tensor;

/// Weighted heatmap MSE: per image and keypoint the squared error summed over the heatmap,
/// multiplied by the keypoint's weight, then averaged over images and keypoints.
/// Summing over cells (rather than averaging) keeps the loss of order 1 for Gaussian targets
/// whatever the heatmap size.
///
/// # Shapes
/// - `predicted`, `target`: `[N, K, H, W]`
/// - `weights`: `[N, K]` (0 drops a keypoint, e.g. a target point outside the image)
/// - returns: `[1]`
pub fn weighted_heatmap_mse(
    predicted: Tensor<4>,
    target: Tensor<4>,
    weights: Tensor<2>,
) -> Tensor<1> {
    let [n, k, h, w] = predicted.dims();
    let per_map = (predicted - target)
        .square()
        .reshape([n, k, h * w])
        .sum_dim(2)
        .reshape([n, k]);
    (per_map * weights).mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn weights_select_keypoints_and_sum_over_cells() {
        let device = adacrop_model::backend::default_device();
        // Two images, two keypoints, 1x2 maps.
        let p = Tensor::<4>::from_data(
            TensorData::new(
                vec![1.0f32, 0.0, 0.0, 0.0, 2.0, 2.0, 0.0, 3.0],
                [2, 2, 1, 2],
            ),
            &device,
        );
        let t = Tensor::<4>::zeros([2, 2, 1, 2], &device);
        let w = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 1.0, 0.0, 1.0], [2, 2]),
            &device,
        );
        let v = weighted_heatmap_mse(p, t, w).into_scalar::<f32>();
        // Per map sums: [1, 0, 8, 9]; weighted: [1, 0, 0, 9]; mean over 4 = 2.5.
        assert!((v - 2.5).abs() < 1e-6, "{v}");
    }
}
