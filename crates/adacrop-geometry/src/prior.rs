//! The geometric prior of AdaCropFollow: canonical intercept ranges, base width and disparity of a rig.
//!
//! Computed for the canonical pose (zero roll, pitch, heading) from calibration, mount, row
//! spacing and robot width: (i) for each camera, the range of the canonical left and right
//! intercept u over all allowed offsets `|o| <= s/2 - robot_width/2`; (ii) the canonical base width;
//! (iii) the canonical intercept disparity between the left and right images. Serialises to the
//! JSON of `adacrop prior --json`:
//! ```json
//! {"lateral_offset_range_m": [lo, hi], "intercept_row_v": v, "base_width_px": w,
//!  "intercept_disparity_px": d,
//!  "left": {"vanishing_point": [u, v], "left_intercept_u": [min, max], "right_intercept_u": [min, max]},
//!  "right": {...same keys...}}
//! ```
//! On a monocular rig `intercept_disparity_px` and `right` are `null`.

use serde::{Deserialize, Serialize};

use crate::canonical::{
    canonical_base_width_px, canonical_intercept_disparity_px, canonical_triangle,
    canonical_vanishing_point,
};
use crate::error::GeometryError;
use crate::keypoints::Keypoint;
use crate::projection::Camera;
use crate::rig::Rig;

/// The prior on one camera's canonical triangle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraPrior {
    /// Canonical vanishing point `[u, v]` (the same for both cameras).
    pub vanishing_point: Keypoint,
    /// `[min, max]` of the canonical left intercept u over the allowed offsets.
    pub left_intercept_u: [f64; 2],
    /// `[min, max]` of the canonical right intercept u over the allowed offsets.
    pub right_intercept_u: [f64; 2],
}

/// The geometric prior of a rig (all numbers in pixels unless named `_m`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometricPrior {
    /// `[-(s/2 - w/2), s/2 - w/2]`: the lateral offsets at which the robot touches neither row.
    pub lateral_offset_range_m: [f64; 2],
    /// The image row on which intercepts are defined, `H - 1`.
    pub intercept_row_v: f64,
    /// Canonical base width (right minus left intercept u), the same at every offset.
    pub base_width_px: f64,
    /// Canonical intercept disparity (left-image minus right-image u); `None` if monocular.
    pub intercept_disparity_px: Option<f64>,
    /// The left camera's prior.
    pub left: CameraPrior,
    /// The right camera's prior; `None` if monocular.
    pub right: Option<CameraPrior>,
}

impl GeometricPrior {
    /// The prior of a (validated) rig.
    pub fn from_rig(rig: &Rig) -> Result<Self, GeometryError> {
        let o_max = rig.field.max_lateral_offset_m();
        let camera_prior = |camera: Camera| -> Result<CameraPrior, GeometryError> {
            // The intercepts move monotonically (decreasing u) with the offset.
            let at_lo = canonical_triangle(rig, -o_max, camera)?;
            let at_hi = canonical_triangle(rig, o_max, camera)?;
            let range = |a: f64, b: f64| [a.min(b), a.max(b)];
            Ok(CameraPrior {
                vanishing_point: canonical_vanishing_point(rig),
                left_intercept_u: range(at_lo.left_intercept[0], at_hi.left_intercept[0]),
                right_intercept_u: range(at_lo.right_intercept[0], at_hi.right_intercept[0]),
            })
        };
        Ok(Self {
            lateral_offset_range_m: [-o_max, o_max],
            intercept_row_v: rig.camera.intrinsics().bottom_row_v(),
            base_width_px: canonical_base_width_px(rig)?,
            intercept_disparity_px: canonical_intercept_disparity_px(rig)?,
            left: camera_prior(Camera::Left)?,
            right: if rig.camera.is_stereo() {
                Some(camera_prior(Camera::Right)?)
            } else {
                None
            },
        })
    }

    /// The prior of one camera (`None` for the right camera of a monocular rig).
    pub fn camera(&self, camera: Camera) -> Option<&CameraPrior> {
        match camera {
            Camera::Left => Some(&self.left),
            Camera::Right => self.right.as_ref(),
        }
    }

    /// Serialise to pretty JSON (the `adacrop prior --json` output).
    pub fn to_json_pretty(&self) -> String {
        // Plain numbers and options: serialisation cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canonical::bottom_row_depth_m;
    use approx::assert_relative_eq;
    use std::collections::BTreeSet;

    fn keys(v: &serde_json::Value) -> BTreeSet<String> {
        v.as_object()
            .map(|m| m.keys().cloned().collect())
            .unwrap_or_default()
    }

    #[test]
    fn json_has_exactly_the_issue_keys() -> Result<(), Box<dyn std::error::Error>> {
        let prior = GeometricPrior::from_rig(&Rig::default_rig())?;
        let v: serde_json::Value = serde_json::from_str(&prior.to_json_pretty())?;
        let top: BTreeSet<String> = [
            "lateral_offset_range_m",
            "intercept_row_v",
            "base_width_px",
            "intercept_disparity_px",
            "left",
            "right",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        assert_eq!(keys(&v), top);
        let cam: BTreeSet<String> = ["vanishing_point", "left_intercept_u", "right_intercept_u"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        assert_eq!(keys(&v["left"]), cam);
        assert_eq!(keys(&v["right"]), cam);
        assert_eq!(
            v["left"]["vanishing_point"].as_array().map(Vec::len),
            Some(2)
        );
        // Round trip (serde_json's default float parsing may differ in the last ulp).
        let back: GeometricPrior = serde_json::from_value(v)?;
        assert_relative_eq!(back.base_width_px, prior.base_width_px, epsilon = 1e-9);
        assert_relative_eq!(
            back.left.vanishing_point[1],
            prior.left.vanishing_point[1],
            epsilon = 1e-9
        );
        assert_eq!(back.right.is_some(), prior.right.is_some());
        Ok(())
    }

    /// A camera mounted `m` to the right of the robot centre line sees every canonical
    /// intercept `fx m / z0` further left, over the same robot offsets; the base width and the
    /// disparity do not change.
    #[test]
    fn a_sideways_mount_shifts_the_intercept_ranges() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let mut shifted = rig;
        shifted.mount.lateral_offset_m = Some(-0.06);
        shifted
            .validate("test")
            .map_err(|_| GeometryError::NonFinite { what: "rig" })?;
        let (a, b) = (
            GeometricPrior::from_rig(&rig)?,
            GeometricPrior::from_rig(&shifted)?,
        );
        let z0 = bottom_row_depth_m(&rig.camera.intrinsics(), 5.0, 0.35)?;
        let shift = 177.0 * 0.06 / z0;
        assert!((shift - 21.6).abs() < 0.05, "{shift}");
        for (pa, pb) in [
            (a.left, b.left),
            (
                a.right.ok_or(GeometryError::NoRightCamera)?,
                b.right.ok_or(GeometryError::NoRightCamera)?,
            ),
        ] {
            for k in 0..2 {
                assert_relative_eq!(
                    pb.left_intercept_u[k],
                    pa.left_intercept_u[k] + shift,
                    epsilon = 1e-9
                );
                assert_relative_eq!(
                    pb.right_intercept_u[k],
                    pa.right_intercept_u[k] + shift,
                    epsilon = 1e-9
                );
            }
        }
        assert_relative_eq!(a.base_width_px, b.base_width_px);
        assert_eq!(a.intercept_disparity_px, b.intercept_disparity_px);
        assert_eq!(a.lateral_offset_range_m, b.lateral_offset_range_m);
        Ok(())
    }

    /// The default rig's prior, against the closed forms (numbers quoted in docs/geometry.md).
    #[test]
    fn default_rig_prior_numbers() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let p = GeometricPrior::from_rig(&rig)?;
        let z0 = bottom_row_depth_m(&rig.camera.intrinsics(), 5.0, 0.35)?;
        let (fx, cx) = (177.0, 160.0);
        assert_relative_eq!(p.lateral_offset_range_m[1], 0.22, epsilon = 1e-12);
        assert_relative_eq!(p.lateral_offset_range_m[0], -0.22, epsilon = 1e-12);
        assert_relative_eq!(p.intercept_row_v, 223.0);
        assert_relative_eq!(p.base_width_px, fx * 0.76 / z0, epsilon = 1e-9);
        let d = p
            .intercept_disparity_px
            .ok_or(GeometryError::NoRightCamera)?;
        assert_relative_eq!(d, fx * 0.12 / z0, epsilon = 1e-9);
        // Left camera: left intercept from o = +0.22 (min) to o = -0.22 (max).
        assert_relative_eq!(
            p.left.left_intercept_u[0],
            cx - fx * 0.60 / z0,
            epsilon = 1e-9
        );
        assert_relative_eq!(
            p.left.left_intercept_u[1],
            cx - fx * 0.16 / z0,
            epsilon = 1e-9
        );
        assert_relative_eq!(
            p.left.right_intercept_u[0],
            cx + fx * 0.16 / z0,
            epsilon = 1e-9
        );
        assert_relative_eq!(
            p.left.right_intercept_u[1],
            cx + fx * 0.60 / z0,
            epsilon = 1e-9
        );
        let r = p.right.ok_or(GeometryError::NoRightCamera)?;
        for i in 0..2 {
            assert_relative_eq!(
                r.left_intercept_u[i],
                p.left.left_intercept_u[i] - d,
                epsilon = 1e-9
            );
            assert_relative_eq!(
                r.right_intercept_u[i],
                p.left.right_intercept_u[i] - d,
                epsilon = 1e-9
            );
        }
        // Rounded values quoted in the docs.
        assert!(
            (p.left.left_intercept_u[0] + 56.0).abs() < 0.05,
            "{:?}",
            p.left
        );
        assert!(
            (p.left.left_intercept_u[1] - 102.4).abs() < 0.05,
            "{:?}",
            p.left
        );
        assert!(
            (p.left.right_intercept_u[0] - 217.6).abs() < 0.05,
            "{:?}",
            p.left
        );
        assert!(
            (p.left.right_intercept_u[1] - 376.0).abs() < 0.05,
            "{:?}",
            p.left
        );
        Ok(())
    }

    #[test]
    fn monocular_prior_has_null_right_and_disparity() -> Result<(), Box<dyn std::error::Error>> {
        let mut rig = Rig::default_rig();
        rig.camera.baseline_m = None;
        let p = GeometricPrior::from_rig(&rig)?;
        let v: serde_json::Value = serde_json::from_str(&p.to_json_pretty())?;
        assert!(
            v["right"].is_null() && v["intercept_disparity_px"].is_null(),
            "{v}"
        );
        assert_eq!(keys(&v).len(), 6);
        assert!(p.camera(Camera::Right).is_none());
        Ok(())
    }
}
