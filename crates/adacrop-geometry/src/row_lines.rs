//! Crop-row lines drawn by a person: a total-least-squares line through the points of each row,
//! and the keypoints of two such lines (their intersection, and their crossings of the bottom
//! image row).
//!
//! This is how labels are made from rows a labelling tool drew (`adacrop labels import`): the
//! intercepts usually lie outside the image, so nobody clicks them; they follow from the rows.
//! The keypoints are those [`crate::CameraView::keypoints`] defines for a posed camera, so rows
//! drawn along the true ground lines give the synthetic labels exactly.

use thiserror::Error;

use crate::keypoints::{Keypoint, KeypointTriple};

/// An image line: a point on it and a unit direction, in pixels (u right, v down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageLine {
    /// A point on the line (for a fit: the centroid of the points).
    pub point: Keypoint,
    /// Unit direction of the line (its sign carries no meaning).
    pub direction: [f64; 2],
}

/// Why a row line or the keypoints of two row lines could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RowLineError {
    /// A coordinate is NaN or infinite.
    #[error("a point has a non-finite coordinate")]
    NonFinite,
    /// A line needs two distinct points.
    #[error("{distinct} distinct point(s), a line needs at least 2")]
    TooFewPoints {
        /// How many distinct points there were.
        distinct: usize,
    },
    /// The two row lines are (nearly) parallel, so they have no vanishing point.
    #[error("the left and right rows are parallel: they have no vanishing point")]
    ParallelRows,
    /// A row line is (nearly) parallel to the bottom image row, so it has no intercept.
    #[error("the {which} row is parallel to the bottom image row v = {bottom_v}")]
    RowParallelToBottomRow {
        /// `left` or `right`.
        which: &'static str,
        /// The bottom row's v.
        bottom_v: f64,
    },
    /// The rows meet on or below the bottom image row: that is no vanishing point of rows on the
    /// ground in front of the camera.
    #[error(
        "the rows meet at ({u:.2}, {v:.2}), on or below the bottom image row v = {bottom_v}: no valid vanishing point"
    )]
    VanishingPointNotAboveBottomRow {
        /// The intersection's u.
        u: f64,
        /// The intersection's v.
        v: f64,
        /// The bottom row's v.
        bottom_v: f64,
    },
    /// The left row crosses the bottom row right of the right row (the rows are swapped).
    #[error(
        "the left row crosses the bottom row at u = {left_u:.2}, right of the right row (u = {right_u:.2}): are the rows swapped?"
    )]
    RowsSwapped {
        /// The left row's intercept u.
        left_u: f64,
        /// The right row's intercept u.
        right_u: f64,
    },
}

/// Relative tolerance below which two directions count as parallel (sine of the angle).
const PARALLEL_SINE: f64 = 1e-12;

impl ImageLine {
    /// The total-least-squares line of `points`: through their centroid, along the principal
    /// axis of their scatter (it minimises the sum of squared perpendicular distances, so it
    /// does not depend on how the image is rotated). Exact for collinear points.
    ///
    /// Errors: a non-finite coordinate, or fewer than two distinct points.
    pub fn fit(points: &[Keypoint]) -> Result<Self, RowLineError> {
        if points.iter().flatten().any(|x| !x.is_finite()) {
            return Err(RowLineError::NonFinite);
        }
        let distinct = count_distinct(points);
        if distinct < 2 {
            return Err(RowLineError::TooFewPoints { distinct });
        }
        let n = points.len() as f64;
        let cu = points.iter().map(|p| p[0]).sum::<f64>() / n;
        let cv = points.iter().map(|p| p[1]).sum::<f64>() / n;
        let (mut suu, mut svv, mut suv) = (0.0, 0.0, 0.0);
        for p in points {
            let (du, dv) = (p[0] - cu, p[1] - cv);
            suu += du * du;
            svv += dv * dv;
            suv += du * dv;
        }
        // The principal axis of the 2x2 scatter [[suu, suv], [suv, svv]] is at angle
        // theta = atan2(2 suv, suu - svv) / 2 (closed form of its largest eigenvector).
        let theta = 0.5 * (2.0 * suv).atan2(suu - svv);
        Ok(Self {
            point: [cu, cv],
            direction: [theta.cos(), theta.sin()],
        })
    }

    /// The line through two distinct points.
    pub fn through(a: Keypoint, b: Keypoint) -> Result<Self, RowLineError> {
        Self::fit(&[a, b])
    }

    /// The u at which the line crosses image row `v`, `None` when it is (nearly) parallel to it.
    pub fn u_at_row(&self, v: f64) -> Option<f64> {
        let [du, dv] = self.direction;
        if dv.abs() <= PARALLEL_SINE {
            return None;
        }
        Some(self.point[0] + (v - self.point[1]) / dv * du)
    }

    /// Where this line meets `other`, `None` when they are (nearly) parallel.
    pub fn intersection(&self, other: &ImageLine) -> Option<Keypoint> {
        let [a, b] = self.direction;
        let [c, d] = other.direction;
        let cross = a * d - b * c;
        if cross.abs() <= PARALLEL_SINE {
            return None;
        }
        // self.point + s * self.direction = other.point + t * other.direction, solved for s.
        let (wu, wv) = (
            other.point[0] - self.point[0],
            other.point[1] - self.point[1],
        );
        let s = (wu * d - wv * c) / cross;
        Some([self.point[0] + s * a, self.point[1] + s * b])
    }
}

/// The keypoints of a left and a right crop-row line: the vanishing point is their intersection,
/// each intercept the crossing of its line with the bottom image row `bottom_v`
/// ([`crate::Intrinsics::bottom_row_v`], `height - 1`).
///
/// Errors: parallel rows; a row parallel to the bottom row; rows meeting on or below the bottom
/// row (the dataset requires the VP above it); the left row's intercept right of the right
/// row's (swapped rows).
pub fn keypoints_from_rows(
    left: &ImageLine,
    right: &ImageLine,
    bottom_v: f64,
) -> Result<KeypointTriple, RowLineError> {
    let vp = left.intersection(right).ok_or(RowLineError::ParallelRows)?;
    if !(vp[1] < bottom_v) {
        return Err(RowLineError::VanishingPointNotAboveBottomRow {
            u: vp[0],
            v: vp[1],
            bottom_v,
        });
    }
    let intercept = |line: &ImageLine, which| {
        line.u_at_row(bottom_v)
            .ok_or(RowLineError::RowParallelToBottomRow { which, bottom_v })
    };
    let (left_u, right_u) = (intercept(left, "left")?, intercept(right, "right")?);
    if left_u > right_u {
        return Err(RowLineError::RowsSwapped { left_u, right_u });
    }
    Ok(KeypointTriple {
        vanishing_point: vp,
        left_intercept: [left_u, bottom_v],
        right_intercept: [right_u, bottom_v],
    })
}

fn count_distinct(points: &[Keypoint]) -> usize {
    let mut seen: Vec<Keypoint> = Vec::new();
    for p in points {
        if !seen.contains(p) {
            seen.push(*p);
            if seen.len() >= 2 {
                // Two are all the fit needs to know about.
                return seen.len();
            }
        }
    }
    seen.len()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projection::{Camera, CameraView};
    use crate::rig::Rig;
    use crate::test_util::random_pose;
    use approx::assert_relative_eq;
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Distance of a point from a line.
    fn distance(line: &ImageLine, p: Keypoint) -> f64 {
        let [du, dv] = line.direction;
        ((p[0] - line.point[0]) * dv - (p[1] - line.point[1]) * du).abs()
    }

    #[test]
    fn fit_is_exact_on_collinear_points() -> Result<(), RowLineError> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let a = [
                rng.random_range(-500.0..500.0),
                rng.random_range(-500.0..500.0),
            ];
            let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
            let d = [angle.cos(), angle.sin()];
            let points: Vec<Keypoint> = (0..rng.random_range(2..8))
                .map(|_| {
                    let t = rng.random_range(-300.0..300.0);
                    [a[0] + t * d[0], a[1] + t * d[1]]
                })
                .collect();
            let line = ImageLine::fit(&points)?;
            for p in &points {
                assert!(distance(&line, *p) < 1e-9, "{p:?} off the line {line:?}");
            }
            assert!(distance(&line, a) < 1e-9);
            let cross = line.direction[0] * d[1] - line.direction[1] * d[0];
            assert!(
                cross.abs() < 1e-12,
                "direction {:?} vs {d:?}",
                line.direction
            );
        }
        Ok(())
    }

    #[test]
    fn fit_is_rotation_invariant() -> Result<(), RowLineError> {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // Noisy points along a row.
        let points: Vec<Keypoint> = (0..12)
            .map(|i| {
                let t = f64::from(i) * 15.0;
                [
                    40.0 + 0.4 * t + rng.random_range(-2.0..2.0),
                    220.0 - t + rng.random_range(-2.0..2.0),
                ]
            })
            .collect();
        let line = ImageLine::fit(&points)?;
        for angle in [0.3f64, 1.2, 2.5, -0.9] {
            let (c, s) = (angle.cos(), angle.sin());
            let rotate = |p: Keypoint| [c * p[0] - s * p[1], s * p[0] + c * p[1]];
            let rotated: Vec<Keypoint> = points.iter().map(|p| rotate(*p)).collect();
            let fitted = ImageLine::fit(&rotated)?;
            let expected = rotate(line.direction);
            let cross = fitted.direction[0] * expected[1] - fitted.direction[1] * expected[0];
            assert!(cross.abs() < 1e-12, "angle {angle}: {cross}");
            let centroid = rotate(line.point);
            assert_relative_eq!(fitted.point[0], centroid[0], epsilon = 1e-9);
            assert_relative_eq!(fitted.point[1], centroid[1], epsilon = 1e-9);
        }
        Ok(())
    }

    #[test]
    fn fit_minimises_perpendicular_not_vertical_distance() -> Result<(), RowLineError> {
        // A steep row (nearly vertical in the image): ordinary least squares in v(u) would fail.
        let points = [[10.0, 0.0], [10.5, 100.0], [9.5, 200.0], [10.0, 300.0]];
        let line = ImageLine::fit(&points)?;
        assert!(line.direction[0].abs() < 2e-3, "{line:?}");
        assert_relative_eq!(line.point[0], 10.0, epsilon = 1e-12);
        Ok(())
    }

    #[test]
    fn fit_needs_two_distinct_points() {
        assert_eq!(
            ImageLine::fit(&[]),
            Err(RowLineError::TooFewPoints { distinct: 0 })
        );
        assert_eq!(
            ImageLine::fit(&[[3.0, 4.0]]),
            Err(RowLineError::TooFewPoints { distinct: 1 })
        );
        assert_eq!(
            ImageLine::fit(&[[3.0, 4.0], [3.0, 4.0], [3.0, 4.0]]),
            Err(RowLineError::TooFewPoints { distinct: 1 })
        );
        assert_eq!(
            ImageLine::fit(&[[3.0, f64::NAN], [1.0, 2.0]]),
            Err(RowLineError::NonFinite)
        );
        assert!(ImageLine::fit(&[[3.0, 4.0], [3.0, 4.0], [5.0, 4.0]]).is_ok());
    }

    /// Rows drawn along the true ground lines of a posed camera give exactly the keypoints the
    /// synthetic labels hold.
    #[test]
    fn rows_through_projected_ground_lines_give_the_synthetic_keypoints() -> Result<(), String> {
        let rig = Rig::default_rig();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let half = 0.5 * rig.field.row_spacing_m;
        let bottom_v = rig.camera.intrinsics().bottom_row_v();
        for _ in 0..50 {
            let pose = random_pose(&mut rng);
            let view = CameraView::new(&rig, &pose, Camera::Left);
            let Ok(expected) = view.keypoints(rig.field.row_spacing_m) else {
                continue;
            };
            let row = |x: f64| -> Result<ImageLine, String> {
                let points: Vec<Keypoint> = [1.5, 3.0, 6.0, 12.0]
                    .iter()
                    .filter_map(|y| view.project_world(&Vector3::new(x, *y, 0.0)))
                    .collect();
                ImageLine::fit(&points).map_err(|e| e.to_string())
            };
            let got = keypoints_from_rows(&row(-half)?, &row(half)?, bottom_v)
                .map_err(|e| e.to_string())?;
            for (g, e) in got.to_array().iter().zip(expected.to_array()) {
                assert_relative_eq!(g[0], e[0], epsilon = 1e-6);
                assert_relative_eq!(g[1], e[1], epsilon = 1e-6);
            }
        }
        Ok(())
    }

    #[test]
    fn degenerate_row_pairs_are_errors() -> Result<(), RowLineError> {
        let bottom = 223.0;
        let left = ImageLine::through([0.0, 223.0], [100.0, 100.0])?;
        let right = ImageLine::through([300.0, 223.0], [200.0, 100.0])?;
        let k = keypoints_from_rows(&left, &right, bottom)?;
        assert_relative_eq!(k.left_intercept[0], 0.0, epsilon = 1e-9);
        assert_relative_eq!(k.right_intercept[0], 300.0, epsilon = 1e-9);
        assert_relative_eq!(k.vanishing_point[0], 150.0, epsilon = 1e-9);
        assert_relative_eq!(k.vanishing_point[1], 223.0 - 1.5 * 123.0, epsilon = 1e-9);
        // Parallel rows.
        let shifted = ImageLine::through([300.0, 223.0], [400.0, 100.0])?;
        assert_eq!(
            keypoints_from_rows(&left, &shifted, bottom),
            Err(RowLineError::ParallelRows)
        );
        // Rows that meet below the bottom row.
        let below_left = ImageLine::through([0.0, 100.0], [100.0, 223.0])?;
        let below_right = ImageLine::through([300.0, 100.0], [200.0, 223.0])?;
        assert!(matches!(
            keypoints_from_rows(&below_left, &below_right, bottom),
            Err(RowLineError::VanishingPointNotAboveBottomRow { .. })
        ));
        // A horizontal row.
        let flat = ImageLine::through([0.0, 150.0], [100.0, 150.0])?;
        assert!(matches!(
            keypoints_from_rows(&flat, &right, bottom),
            Err(RowLineError::RowParallelToBottomRow { which: "left", .. })
        ));
        // Swapped rows.
        assert!(matches!(
            keypoints_from_rows(&right, &left, bottom),
            Err(RowLineError::RowsSwapped { .. })
        ));
        Ok(())
    }
}
