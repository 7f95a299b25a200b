//! The three semantic keypoints of one image, and of a stereo pair.

use serde::{Deserialize, Serialize};

/// A pixel position `[u, v]` (u right, v down, pixel centres at integer coordinates).
pub type Keypoint = [f64; 2];

/// The semantic keypoints of one image, in this order everywhere (heatmap channels included):
/// vanishing point, left intercept, right intercept.
///
/// Intercepts lie on the bottom image row `v = height - 1` and may be far outside the image
/// (`u < 0` or `u > width - 1`); they are never clamped.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KeypointTriple {
    /// Vanishing point of the crop-row direction.
    pub vanishing_point: Keypoint,
    /// Where the left crop row's image line meets the bottom image row.
    pub left_intercept: Keypoint,
    /// Where the right crop row's image line meets the bottom image row.
    pub right_intercept: Keypoint,
}

impl KeypointTriple {
    /// The keypoints as an array in channel order (VP, left, right).
    pub fn to_array(&self) -> [Keypoint; 3] {
        [
            self.vanishing_point,
            self.left_intercept,
            self.right_intercept,
        ]
    }

    /// Build from an array in channel order (VP, left, right).
    pub fn from_array(points: [Keypoint; 3]) -> Self {
        Self {
            vanishing_point: points[0],
            left_intercept: points[1],
            right_intercept: points[2],
        }
    }

    /// Whether every coordinate is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().flatten().all(|x| x.is_finite())
    }
}

/// Keypoints of a rectified stereo pair: the left camera's and, where present, the right camera's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StereoKeypoints {
    /// Keypoints in the left image.
    pub left: KeypointTriple,
    /// Keypoints in the right image (`None` for a monocular recording).
    pub right: Option<KeypointTriple>,
}
