//! Keypoint accuracy metrics: per-keypoint mean and median L1 error (`|du| + |dv|` in the
//! dataset's pixels, intercepts on the bottom row) and PCK at 5 / 10 / 20 px, as in the paper's
//! Table I.

use adacrop_geometry::{Keypoint, KeypointTriple};
use serde::{Deserialize, Serialize};

use crate::error::TrainError;

/// Keypoint names in channel order (vanishing point, left intercept, right intercept), as they
/// appear in tables and JSON.
pub const KEYPOINT_NAMES: [&str; 3] = ["vanishing_point", "left_intercept", "right_intercept"];

/// Human-readable keypoint names in channel order, for tables.
pub const KEYPOINT_LABELS: [&str; 3] = ["Vanishing point", "Left intercept", "Right intercept"];

/// The PCK thresholds in pixels (L1 distance).
pub const PCK_THRESHOLDS_PX: [f64; 3] = [5.0, 10.0, 20.0];

/// The L1 error of one keypoint, `|du| + |dv|`, in pixels.
pub fn l1_px(predicted: Keypoint, truth: Keypoint) -> f64 {
    (predicted[0] - truth[0]).abs() + (predicted[1] - truth[1]).abs()
}

/// Collects per-keypoint L1 errors over a split; [`ErrorAccumulator::summary`] turns them into
/// [`Metrics`].
#[derive(Debug, Clone, Default)]
pub struct ErrorAccumulator {
    errors: [Vec<f64>; 3],
}

impl ErrorAccumulator {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add one image's prediction and its label. Returns the three L1 errors (channel order).
    ///
    /// Non-finite keypoints are an error (a metric silently skipping them would flatter a model).
    pub fn push(
        &mut self,
        predicted: &KeypointTriple,
        truth: &KeypointTriple,
    ) -> Result<[f64; 3], TrainError> {
        if !predicted.is_finite() {
            return Err(TrainError::NonFinite {
                what: "predicted keypoint",
            });
        }
        if !truth.is_finite() {
            return Err(TrainError::NonFinite {
                what: "label keypoint",
            });
        }
        let p = predicted.to_array();
        let t = truth.to_array();
        let mut out = [0.0; 3];
        for k in 0..3 {
            out[k] = l1_px(p[k], t[k]);
            self.errors[k].push(out[k]);
        }
        Ok(out)
    }

    /// Number of images added.
    pub fn len(&self) -> usize {
        self.errors[0].len()
    }

    /// Whether nothing was added.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The raw errors of keypoint `k` (channel order), in insertion order.
    pub fn errors(&self, k: usize) -> &[f64] {
        self.errors.get(k).map(Vec::as_slice).unwrap_or(&[])
    }

    /// Mean L1 per keypoint (channel order); `NaN` when empty.
    pub fn mean_l1(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| mean(&self.errors[k]))
    }

    /// Summary statistics per keypoint. Fails on an empty accumulator.
    pub fn summary(&self) -> Result<Metrics, TrainError> {
        if self.is_empty() {
            return Err(TrainError::NothingToEvaluate);
        }
        let keypoints = (0..3)
            .map(|k| {
                let errors = &self.errors[k];
                KeypointMetrics {
                    name: KEYPOINT_NAMES[k].to_string(),
                    mean_l1_px: mean(errors),
                    median_l1_px: median(errors),
                    max_l1_px: errors.iter().copied().fold(0.0, f64::max),
                    pck: PCK_THRESHOLDS_PX
                        .iter()
                        .map(|&threshold_px| Pck {
                            threshold_px,
                            fraction: errors.iter().filter(|&&e| e <= threshold_px).count() as f64
                                / errors.len() as f64,
                        })
                        .collect(),
                }
            })
            .collect();
        Ok(Metrics {
            images: self.len(),
            keypoints,
        })
    }
}

/// Metrics of one keypoint over a split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeypointMetrics {
    /// Keypoint name (one of [`KEYPOINT_NAMES`]).
    pub name: String,
    /// Mean L1 error, pixels.
    pub mean_l1_px: f64,
    /// Median L1 error, pixels.
    pub median_l1_px: f64,
    /// Largest L1 error, pixels.
    pub max_l1_px: f64,
    /// Fraction of images whose L1 error is at most each threshold of [`PCK_THRESHOLDS_PX`].
    pub pck: Vec<Pck>,
}

/// One PCK entry: the fraction of images within `threshold_px` (L1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pck {
    /// Threshold, pixels.
    pub threshold_px: f64,
    /// Fraction in `[0, 1]`.
    pub fraction: f64,
}

/// Metrics of a split: one entry per keypoint, in channel order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Metrics {
    /// Number of images evaluated.
    pub images: usize,
    /// Per keypoint, channel order (VP, left, right).
    pub keypoints: Vec<KeypointMetrics>,
}

impl Metrics {
    /// Mean L1 per keypoint in channel order.
    pub fn mean_l1(&self) -> [f64; 3] {
        let mut out = [f64::NAN; 3];
        for (slot, k) in out.iter_mut().zip(&self.keypoints) {
            *slot = k.mean_l1_px;
        }
        out
    }
}

/// The median, 99th percentile and maximum of a sample (e.g. per-frame latencies in ms).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Percentiles {
    /// 50th percentile (nearest rank).
    pub p50: f64,
    /// 99th percentile (nearest rank): the maximum for fewer than 100 values.
    pub p99: f64,
    /// Largest value.
    pub max: f64,
}

/// The `q`-th percentile (`0 < q <= 100`) of `sorted` (ascending) by the nearest-rank method: the
/// smallest value with at least `q` % of the sample at or below it, so always a sample value.
/// `None` for an empty sample or a `q` outside `(0, 100]`.
pub fn nearest_rank(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() || !(q > 0.0 && q <= 100.0) {
        return None;
    }
    let rank = (q / 100.0 * sorted.len() as f64).ceil() as usize;
    sorted.get(rank.clamp(1, sorted.len()) - 1).copied()
}

/// [`Percentiles`] of `values` (any order). `None` when empty or when a value is not finite.
/// Nearest rank keeps `p50 <= p99 <= max`.
pub fn percentiles(values: &[f64]) -> Option<Percentiles> {
    if values.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    Some(Percentiles {
        p50: nearest_rank(&sorted, 50.0)?,
        p99: nearest_rank(&sorted, 99.0)?,
        max: *sorted.last()?,
    })
}

fn mean(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.iter().sum::<f64>() / values.len() as f64
}

fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn triple(vp: Keypoint, l: Keypoint, r: Keypoint) -> KeypointTriple {
        KeypointTriple::from_array([vp, l, r])
    }

    #[test]
    fn l1_sums_absolute_components() {
        assert_relative_eq!(l1_px([10.0, 20.0], [13.0, 16.0]), 7.0, epsilon = 1e-12);
        assert_relative_eq!(
            l1_px([-400.0, 223.0], [-390.5, 223.0]),
            9.5,
            epsilon = 1e-12
        );
    }

    #[test]
    fn summary_on_constructed_predictions() -> Result<(), TrainError> {
        let truth = triple([160.0, 100.0], [-50.0, 223.0], [380.0, 223.0]);
        let mut acc = ErrorAccumulator::new();
        // VP errors 2, 6, 30, 12 ; left 0, 4, 8, 16 ; right 100, 1, 1, 1.
        let offsets = [
            ([1.0, -1.0], 0.0, 100.0),
            ([3.0, 3.0], 4.0, -1.0),
            ([-10.0, 20.0], -8.0, 1.0),
            ([12.0, 0.0], 16.0, 1.0),
        ];
        for (dvp, dl, dr) in offsets {
            let pred = triple(
                [
                    truth.vanishing_point[0] + dvp[0],
                    truth.vanishing_point[1] + dvp[1],
                ],
                [truth.left_intercept[0] + dl, 223.0],
                [truth.right_intercept[0] + dr, 223.0],
            );
            acc.push(&pred, &truth)?;
        }
        let m = acc.summary()?;
        assert_eq!(m.images, 4);
        let [vp, l, r] = [&m.keypoints[0], &m.keypoints[1], &m.keypoints[2]];
        assert_eq!(vp.name, "vanishing_point");
        assert_relative_eq!(
            vp.mean_l1_px,
            (2.0 + 6.0 + 30.0 + 12.0) / 4.0,
            epsilon = 1e-12
        );
        assert_relative_eq!(vp.median_l1_px, (6.0 + 12.0) / 2.0, epsilon = 1e-12);
        assert_relative_eq!(vp.max_l1_px, 30.0, epsilon = 1e-12);
        // PCK@5: {2}; @10: {2, 6}; @20: {2, 6, 12}.
        assert_relative_eq!(vp.pck[0].fraction, 0.25, epsilon = 1e-12);
        assert_relative_eq!(vp.pck[1].fraction, 0.5, epsilon = 1e-12);
        assert_relative_eq!(vp.pck[2].fraction, 0.75, epsilon = 1e-12);
        assert_relative_eq!(l.mean_l1_px, 7.0, epsilon = 1e-12);
        assert_relative_eq!(l.median_l1_px, 6.0, epsilon = 1e-12);
        // The threshold is inclusive: 5 px errors count at PCK@5.
        assert_relative_eq!(l.pck[0].fraction, 0.5, epsilon = 1e-12);
        assert_relative_eq!(r.mean_l1_px, 103.0 / 4.0, epsilon = 1e-12);
        assert_relative_eq!(r.median_l1_px, 1.0, epsilon = 1e-12);
        assert_relative_eq!(r.pck[0].fraction, 0.75, epsilon = 1e-12);
        assert_eq!(m.mean_l1(), [vp.mean_l1_px, l.mean_l1_px, r.mean_l1_px]);
        Ok(())
    }

    #[test]
    fn odd_count_median_is_the_middle_value() {
        assert_relative_eq!(median(&[9.0, 1.0, 4.0]), 4.0, epsilon = 1e-12);
    }

    #[test]
    fn empty_and_non_finite_are_errors() {
        let acc = ErrorAccumulator::new();
        assert!(matches!(acc.summary(), Err(TrainError::NothingToEvaluate)));
        let mut acc = ErrorAccumulator::new();
        let t = triple([0.0, 0.0], [0.0, 0.0], [0.0, 0.0]);
        let bad = triple([f64::NAN, 0.0], [0.0, 0.0], [0.0, 0.0]);
        assert!(matches!(
            acc.push(&bad, &t),
            Err(TrainError::NonFinite { .. })
        ));
        assert!(acc.is_empty());
    }

    #[test]
    fn percentiles_by_nearest_rank() {
        assert_eq!(percentiles(&[]), None);
        assert_eq!(percentiles(&[1.0, f64::NAN]), None);
        assert_eq!(percentiles(&[1.0, f64::INFINITY]), None);
        let one = percentiles(&[4.5]);
        assert_eq!(
            one,
            Some(Percentiles {
                p50: 4.5,
                p99: 4.5,
                max: 4.5
            })
        );
        // Unsorted input; four values: p50 is the 2nd smallest, p99 the largest.
        let four = percentiles(&[3.0, 1.0, 4.0, 2.0]);
        assert_eq!(
            four,
            Some(Percentiles {
                p50: 2.0,
                p99: 4.0,
                max: 4.0
            })
        );
        // 1..=200: p50 = 100, p99 = 198 (rank ceil(0.99 * 200)), max = 200.
        let many: Vec<f64> = (1..=200).rev().map(f64::from).collect();
        assert_eq!(
            percentiles(&many),
            Some(Percentiles {
                p50: 100.0,
                p99: 198.0,
                max: 200.0
            })
        );
        let sorted: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(nearest_rank(&sorted, 100.0), Some(10.0));
        assert_eq!(nearest_rank(&sorted, 10.0), Some(1.0));
        assert_eq!(nearest_rank(&sorted, 11.0), Some(2.0));
        assert_eq!(nearest_rank(&sorted, 0.0), None);
        assert_eq!(nearest_rank(&sorted, 101.0), None);
        assert_eq!(nearest_rank(&[], 50.0), None);
    }
}
