//! Validation of a dataset's metadata (everything but the pixels): format tag, rig, ids, image
//! paths, stereo/monocular consistency and label values.

use std::collections::HashMap;
use std::path::{Component, Path};

use adacrop_geometry::KeypointTriple;

use crate::error::{DataError, FrameProblem, FrameRef, Side};
use crate::format::{Dataset, FORMAT_VERSION, Frame};

/// Largest distance, in pixels, an intercept's `v` may be from the bottom row `height - 1`.
pub const INTERCEPT_ROW_TOLERANCE_PX: f64 = 1e-3;

/// Whether `id` is a valid frame id: 1-128 characters from `A-Z a-z 0-9 . _ -`, not starting
/// with a dot (ids become output file names).
pub fn is_valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 128
        && !id.starts_with('.')
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
}

/// Whether a relative image path stays inside the dataset folder: not absolute, no drive or
/// root prefix, no `..` component, not empty.
pub fn is_contained_path(path: &str) -> bool {
    if path.is_empty() || path.starts_with('/') || path.starts_with('\\') {
        return false;
    }
    let mut normal = 0;
    for c in Path::new(path).components() {
        match c {
            Component::Normal(_) => normal += 1,
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => return false,
        }
    }
    // Backslash-separated `..` is not a component on Unix but is on Windows: reject it everywhere.
    normal > 0 && !path.split(['/', '\\']).any(|part| part == "..")
}

impl Dataset {
    /// Check everything but the pixels: the format tag, the rig, at least one frame, ids (valid
    /// and unique), image paths (inside the folder), no right image on a monocular rig, no
    /// right-camera labels without a right image, finite labels/pose/IMU values, and intercepts
    /// on the bottom row. `context` names the dataset in messages (e.g. the file path). Errors
    /// name the frame and the problem; the first bad frame in file order is reported.
    pub fn validate(&self, context: &str) -> Result<(), DataError> {
        if self.format != FORMAT_VERSION {
            return Err(DataError::FormatTag {
                path: context.into(),
                found: format!("{:?}", self.format),
                expected: FORMAT_VERSION,
            });
        }
        self.rig.validate(&format!("{context}: rig"))?;
        if self.frames.is_empty() {
            return Err(DataError::NoFrames {
                context: context.to_string(),
            });
        }
        let mut seen: HashMap<&str, usize> = HashMap::with_capacity(self.frames.len());
        for (index, frame) in self.frames.iter().enumerate() {
            let fail = |problem| DataError::Frame {
                context: context.to_string(),
                frame: FrameRef {
                    index,
                    id: Some(frame.id.clone()),
                },
                problem,
            };
            if !is_valid_id(&frame.id) {
                return Err(fail(FrameProblem::BadId {
                    id: frame.id.clone(),
                }));
            }
            if let Some(&first_index) = seen.get(frame.id.as_str()) {
                return Err(fail(FrameProblem::DuplicateId {
                    id: frame.id.clone(),
                    first_index,
                }));
            }
            seen.insert(&frame.id, index);
            self.validate_frame(frame).map_err(fail)?;
        }
        Ok(())
    }

    fn validate_frame(&self, frame: &Frame) -> Result<(), FrameProblem> {
        if !is_contained_path(&frame.left) {
            return Err(FrameProblem::PathEscapes {
                side: Side::Left,
                path: frame.left.clone(),
            });
        }
        if let Some(right) = &frame.right {
            if !is_contained_path(right) {
                return Err(FrameProblem::PathEscapes {
                    side: Side::Right,
                    path: right.clone(),
                });
            }
            if !self.rig.camera.is_stereo() {
                return Err(FrameProblem::RightImageOnMonocularRig {
                    path: right.clone(),
                });
            }
        }
        if let Some(roll) = frame.imu_roll_deg {
            finite("imu_roll_deg", roll)?;
        }
        if let Some(pose) = &frame.pose {
            finite("pose.lateral_offset_m", pose.lateral_offset_m)?;
            finite("pose.heading_deg", pose.heading_deg)?;
            finite("pose.pitch_deg", pose.pitch_deg)?;
            finite("pose.roll_deg", pose.roll_deg)?;
        }
        if let Some(kp) = &frame.keypoints {
            let bottom = self.rig.camera.intrinsics().bottom_row_v();
            check_triple("keypoints.left", &kp.left, bottom)?;
            if let Some(right) = &kp.right {
                if frame.right.is_none() {
                    return Err(FrameProblem::RightKeypointsWithoutImage);
                }
                check_triple("keypoints.right", right, bottom)?;
            }
        }
        Ok(())
    }
}

fn finite(field: &str, value: f64) -> Result<(), FrameProblem> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(FrameProblem::NonFinite {
            field: field.to_string(),
            value,
        })
    }
}

fn check_triple(prefix: &str, triple: &KeypointTriple, bottom: f64) -> Result<(), FrameProblem> {
    let names = ["vanishing_point", "left_intercept", "right_intercept"];
    for (name, point) in names.iter().zip(triple.to_array()) {
        for (axis, value) in point.iter().enumerate() {
            finite(&format!("{prefix}.{name}[{axis}]"), *value)?;
        }
    }
    if triple.vanishing_point[1] >= bottom {
        return Err(FrameProblem::VanishingPointBelowBottomRow {
            field: format!("{prefix}.vanishing_point"),
            v: triple.vanishing_point[1],
            bottom,
        });
    }
    for (name, point) in [
        ("left_intercept", triple.left_intercept),
        ("right_intercept", triple.right_intercept),
    ] {
        if (point[1] - bottom).abs() > INTERCEPT_ROW_TOLERANCE_PX {
            return Err(FrameProblem::InterceptOffBottomRow {
                field: format!("{prefix}.{name}"),
                v: point[1],
                bottom,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_and_paths() {
        assert!(is_valid_id("000123"));
        assert!(is_valid_id("a.b_c-D"));
        assert!(!is_valid_id(""));
        assert!(!is_valid_id(".hidden"));
        assert!(!is_valid_id("a/b"));
        assert!(!is_valid_id("a b"));
        assert!(is_contained_path("left/000.png"));
        assert!(is_contained_path("./left/000.png"));
        assert!(!is_contained_path("/etc/passwd"));
        assert!(!is_contained_path("../other/000.png"));
        assert!(!is_contained_path("left/../../000.png"));
        assert!(!is_contained_path("left\\..\\..\\000.png"));
        assert!(!is_contained_path(""));
        assert!(!is_contained_path("."));
    }
}
