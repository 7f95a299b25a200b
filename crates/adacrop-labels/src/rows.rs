//! What every format reads and writes: the rows drawn on one image (in dataset pixels), the
//! row label names, the tools' coordinate convention, and the polylines an export draws.

use adacrop_geometry::{ImageLine, Keypoint, KeypointTriple, keypoints_from_rows};

use crate::error::ImageProblem;

/// The labels that name the two rows in the tool (`left_row`, `right_row` by default).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RowLabels {
    /// The left crop row's label.
    pub left: String,
    /// The right crop row's label.
    pub right: String,
}

impl Default for RowLabels {
    fn default() -> Self {
        Self {
            left: "left_row".to_string(),
            right: "right_row".to_string(),
        }
    }
}

/// The dataset's image size (the rig's `width x height`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSize {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

impl ImageSize {
    /// The bottom image row `v = height - 1`, on which intercepts lie.
    pub fn bottom_row_v(&self) -> f64 {
        f64::from(self.height) - 1.0
    }

    /// Whether a size read from a file (possibly fractional) is this one.
    pub(crate) fn matches(&self, width: f64, height: f64) -> bool {
        (width - f64::from(self.width)).abs() < 1e-6
            && (height - f64::from(self.height)).abs() < 1e-6
    }

    pub(crate) fn mismatch(&self, width: f64, height: f64) -> ImageProblem {
        ImageProblem::Size {
            width,
            height,
            rig_width: self.width,
            rig_height: self.height,
        }
    }
}

/// A tool's point (top-left image corner at `(0, 0)`) in dataset pixels (top-left pixel centre
/// at `(0, 0)`).
pub fn dataset_from_tool(x: f64, y: f64) -> Keypoint {
    [x - 0.5, y - 0.5]
}

/// A dataset pixel as a tool's point (inverse of [`dataset_from_tool`]).
pub fn tool_from_dataset(p: Keypoint) -> [f64; 2] {
    [p[0] + 0.5, p[1] + 0.5]
}

/// The rows drawn on one image of a label file, in dataset pixels.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DrawnRows {
    /// The image's name in the file (CVAT's `name`, Label Studio's image URL).
    pub name: String,
    /// Points along the left row (a polyline's vertices, or single points).
    pub left: Vec<Keypoint>,
    /// Points along the right row.
    pub right: Vec<Keypoint>,
}

impl DrawnRows {
    /// Whether no row is drawn (an image nobody labelled).
    pub fn is_empty(&self) -> bool {
        self.left.is_empty() && self.right.is_empty()
    }

    /// The keypoints of the two rows: each row's total-least-squares line, their intersection
    /// and their crossings of the bottom row.
    pub fn keypoints(
        &self,
        labels: &RowLabels,
        size: ImageSize,
    ) -> Result<KeypointTriple, ImageProblem> {
        let one_row = |drawn: &str, missing: &str| ImageProblem::OneRow {
            drawn: drawn.to_string(),
            missing: missing.to_string(),
        };
        match (self.left.is_empty(), self.right.is_empty()) {
            (false, true) => return Err(one_row(&labels.left, &labels.right)),
            (true, false) => return Err(one_row(&labels.right, &labels.left)),
            _ => {}
        }
        let fit = |points: &[Keypoint], label: &str| {
            ImageLine::fit(points).map_err(|source| ImageProblem::Row {
                label: label.to_string(),
                source,
            })
        };
        let left = fit(&self.left, &labels.left)?;
        let right = fit(&self.right, &labels.right)?;
        keypoints_from_rows(&left, &right, size.bottom_row_v()).map_err(ImageProblem::Rows)
    }
}

/// One image to export: its name in the tool and its keypoints (none: the image is listed
/// without rows).
#[derive(Debug, Clone, PartialEq)]
pub struct ExportImage {
    /// The name the tool knows the image by.
    pub name: String,
    /// The keypoints to draw as rows.
    pub keypoints: Option<KeypointTriple>,
    /// A model's confidence in them (predictions only), 0-1.
    pub score: Option<f64>,
}

/// Shortest segment an export clips a row to before it draws the unclipped row instead, px.
const MIN_CLIPPED_LENGTH_PX: f64 = 2.0;

/// The two rows of `keypoints` as polylines `[left, right]`, each two points on the row line
/// from its intercept towards the vanishing point: the part of the segment intercept -> VP
/// inside the image, or, when less than 2 px of it is inside, the intercept and the VP
/// themselves. Importing the polylines gives `keypoints` back (to rounding).
///
/// `None` when the keypoints are no valid label (non-finite, or the VP not above the bottom
/// row), e.g. a degenerate prediction.
pub fn row_polylines(keypoints: &KeypointTriple, size: ImageSize) -> Option<[[Keypoint; 2]; 2]> {
    let vp = keypoints.vanishing_point;
    if !keypoints.is_finite() || !(vp[1] < size.bottom_row_v()) {
        return None;
    }
    let row = |intercept: Keypoint| clip_to_image(intercept, vp, size).unwrap_or([intercept, vp]);
    Some([
        row(keypoints.left_intercept),
        row(keypoints.right_intercept),
    ])
}

/// The part of segment `a -> b` inside the image `[-0.5, W - 0.5] x [-0.5, H - 0.5]`
/// (Liang-Barsky), in the direction a -> b; `None` when under [`MIN_CLIPPED_LENGTH_PX`] of it is.
fn clip_to_image(a: Keypoint, b: Keypoint, size: ImageSize) -> Option<[Keypoint; 2]> {
    let d = [b[0] - a[0], b[1] - a[1]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    let bounds = [
        (-0.5, f64::from(size.width) - 0.5),
        (-0.5, f64::from(size.height) - 0.5),
    ];
    for axis in 0..2 {
        let (lo, hi) = bounds[axis];
        if d[axis] == 0.0 {
            if a[axis] < lo || a[axis] > hi {
                return None;
            }
            continue;
        }
        let (ta, tb) = ((lo - a[axis]) / d[axis], (hi - a[axis]) / d[axis]);
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    let length = (d[0] * d[0] + d[1] * d[1]).sqrt();
    if !(t1 > t0) || (t1 - t0) * length < MIN_CLIPPED_LENGTH_PX {
        return None;
    }
    let at = |t: f64| [a[0] + t * d[0], a[1] + t * d[1]];
    Some([at(t0), at(t1)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const SIZE: ImageSize = ImageSize {
        width: 320,
        height: 224,
    };

    fn triple(vp: Keypoint, left_u: f64, right_u: f64) -> KeypointTriple {
        KeypointTriple {
            vanishing_point: vp,
            left_intercept: [left_u, 223.0],
            right_intercept: [right_u, 223.0],
        }
    }

    fn round_trip(k: &KeypointTriple) -> Result<KeypointTriple, ImageProblem> {
        let [l, r] = row_polylines(k, SIZE).ok_or(ImageProblem::Rows(
            adacrop_geometry::RowLineError::ParallelRows,
        ))?;
        DrawnRows {
            name: "x".into(),
            left: l.to_vec(),
            right: r.to_vec(),
        }
        .keypoints(&RowLabels::default(), SIZE)
    }

    #[test]
    fn polylines_give_the_keypoints_back() -> Result<(), ImageProblem> {
        for k in [
            triple([160.0, 96.5], -56.0, 376.0),
            triple([175.0, 103.09], 20.38, 285.08),
            triple([40.0, -30.0], -400.0, 900.0),
            triple([500.0, 10.0], 250.0, 318.0),
            triple([-200.0, 150.0], -900.0, -600.0),
        ] {
            let back = round_trip(&k)?;
            for (b, e) in back.to_array().iter().zip(k.to_array()) {
                assert_relative_eq!(b[0], e[0], epsilon = 1e-9);
                assert_relative_eq!(b[1], e[1], epsilon = 1e-9);
            }
        }
        Ok(())
    }

    #[test]
    fn clipped_polylines_stay_in_the_image() {
        let k = triple([160.0, 96.5], -56.0, 376.0);
        let Some(rows) = row_polylines(&k, SIZE) else {
            panic!("no polylines");
        };
        for p in rows.iter().flatten() {
            assert!((-0.5 - 1e-9..=319.5 + 1e-9).contains(&p[0]), "{p:?}");
            assert!((-0.5 - 1e-9..=223.5 + 1e-9).contains(&p[1]), "{p:?}");
        }
        // The first point is the one nearer the bottom row.
        assert!(rows[0][0][1] > rows[0][1][1]);
    }

    #[test]
    fn invalid_keypoints_have_no_polylines() {
        assert!(row_polylines(&triple([160.0, 223.0], 0.0, 300.0), SIZE).is_none());
        assert!(row_polylines(&triple([f64::NAN, 100.0], 0.0, 300.0), SIZE).is_none());
    }

    #[test]
    fn one_row_is_an_error() {
        let rows = DrawnRows {
            name: "a.png".into(),
            left: vec![[0.0, 223.0], [100.0, 100.0]],
            right: vec![],
        };
        assert_eq!(
            rows.keypoints(&RowLabels::default(), SIZE),
            Err(ImageProblem::OneRow {
                drawn: "left_row".into(),
                missing: "right_row".into()
            })
        );
    }
}
