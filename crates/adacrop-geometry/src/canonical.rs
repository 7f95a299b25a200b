//! The canonical triangle: the keypoints seen at zero roll, pitch and heading, in closed form.
//!
//! A camera with the canonical orientation (the mount's tilt only) whose optical centre is at
//! world `(X_c, *, h_c)` sees
//! - the vanishing point of the rows at `(cx, cy - fy tan a)` (a = tilt down), whatever its centre;
//! - the ground point on the bottom image row `v_b = H - 1` at camera depth
//!   `z0 = h_c / (sin a + t cos a)` with `t = (v_b - cy) / fy`;
//! - a crop row `X = X_row` crossing the bottom row at `u = cx + fx (X_row - X_c) / z0`.
//!
//! Hence the canonical base width `fx s / z0` does not depend on the offset, and the canonical
//! intercept disparity of a stereo pair is `fx b / z0`.

use crate::error::GeometryError;
use crate::keypoints::KeypointTriple;
use crate::projection::Camera;
use crate::rig::{Intrinsics, Rig};

/// Camera depth (metres, along the optical axis) of the ground point that a canonically oriented
/// camera at height `height_m` sees on its bottom image row.
///
/// Errors: the centre is not above the ground, or the bottom row looks at or above the horizon.
pub fn bottom_row_depth_m(
    intrinsics: &Intrinsics,
    tilt_down_deg: f64,
    height_m: f64,
) -> Result<f64, GeometryError> {
    if !height_m.is_finite() || !tilt_down_deg.is_finite() {
        return Err(GeometryError::NonFinite {
            what: "camera height or tilt",
        });
    }
    if height_m <= 0.0 {
        return Err(GeometryError::CameraNotAboveGround {
            what: "camera",
            height_m,
        });
    }
    let a = tilt_down_deg.to_radians();
    let t = (intrinsics.bottom_row_v() - intrinsics.cy) / intrinsics.fy;
    let denominator = a.sin() + t * a.cos();
    if !(denominator > 1e-9) {
        return Err(GeometryError::BottomRowMissesGround { denominator });
    }
    Ok(height_m / denominator)
}

/// The canonical vanishing point `(cx, cy - fy tan a)`, identical in both images of the pair.
pub fn canonical_vanishing_point(rig: &Rig) -> [f64; 2] {
    let k = rig.camera.intrinsics();
    let a = rig.mount.tilt_down_deg.to_radians();
    [k.cx, k.cy - k.fy * a.tan()]
}

/// The u at which the crop row `X = row_x_m` crosses the bottom image row, for a canonically
/// oriented camera whose optical centre is at world `X = centre_x_m`, height `centre_height_m`.
pub fn canonical_intercept_u(
    rig: &Rig,
    row_x_m: f64,
    centre_x_m: f64,
    centre_height_m: f64,
) -> Result<f64, GeometryError> {
    let k = rig.camera.intrinsics();
    let z0 = bottom_row_depth_m(&k, rig.mount.tilt_down_deg, centre_height_m)?;
    Ok(k.cx + k.fx * (row_x_m - centre_x_m) / z0)
}

/// The canonical triangle of a canonically oriented camera with its optical centre at world
/// `X = centre_x_m`, height `centre_height_m` (the forward position does not matter).
///
/// This is what the canonicalised right image shows: the rig rotates about the left optical
/// centre, so the right centre of a rotated rig is displaced from its nominal place.
pub fn canonical_triangle_at(
    rig: &Rig,
    centre_x_m: f64,
    centre_height_m: f64,
) -> Result<KeypointTriple, GeometryError> {
    let half = 0.5 * rig.field.row_spacing_m;
    let v_b = rig.camera.intrinsics().bottom_row_v();
    Ok(KeypointTriple {
        vanishing_point: canonical_vanishing_point(rig),
        left_intercept: [
            canonical_intercept_u(rig, -half, centre_x_m, centre_height_m)?,
            v_b,
        ],
        right_intercept: [
            canonical_intercept_u(rig, half, centre_x_m, centre_height_m)?,
            v_b,
        ],
    })
}

/// World X of `camera`'s optical centre in the canonical pose at lateral offset `offset_m` (of
/// the robot centre line): `o + m` for the left camera (`m` = `mount.lateral_offset_m`), `o + m
/// + b` for the right one.
pub fn canonical_centre_x_m(
    rig: &Rig,
    offset_m: f64,
    camera: Camera,
) -> Result<f64, GeometryError> {
    let left = offset_m + rig.mount.lateral_offset();
    match camera {
        Camera::Left => Ok(left),
        Camera::Right => rig
            .camera
            .baseline_m
            .map(|b| left + b)
            .ok_or(GeometryError::NoRightCamera),
    }
}

/// The canonical triangle of `camera` at lateral offset `offset_m` (zero roll, pitch, heading).
pub fn canonical_triangle(
    rig: &Rig,
    offset_m: f64,
    camera: Camera,
) -> Result<KeypointTriple, GeometryError> {
    if !offset_m.is_finite() {
        return Err(GeometryError::NonFinite {
            what: "lateral offset",
        });
    }
    let x = canonical_centre_x_m(rig, offset_m, camera)?;
    canonical_triangle_at(rig, x, rig.mount.height_m)
}

/// Canonical base width `fx s / z0` in pixels (right minus left intercept u), the same for every
/// offset and for both cameras.
pub fn canonical_base_width_px(rig: &Rig) -> Result<f64, GeometryError> {
    let k = rig.camera.intrinsics();
    let z0 = bottom_row_depth_m(&k, rig.mount.tilt_down_deg, rig.mount.height_m)?;
    Ok(k.fx * rig.field.row_spacing_m / z0)
}

/// Canonical intercept disparity `fx b / z0` in pixels (left-image u minus right-image u of the
/// same intercept), the same for both rows and every offset; `None` on a monocular rig.
pub fn canonical_intercept_disparity_px(rig: &Rig) -> Result<Option<f64>, GeometryError> {
    let k = rig.camera.intrinsics();
    let z0 = bottom_row_depth_m(&k, rig.mount.tilt_down_deg, rig.mount.height_m)?;
    Ok(rig.camera.baseline_m.map(|b| k.fx * b / z0))
}

/// The lateral offset (metres, + = right) of the robot from the canonical intercepts of
/// `camera`: the intercepts' midpoint sits at `cx - fx (X_c) / z0`, with `X_c = o` (left) or
/// `o + b` (right).
pub fn lateral_offset_from_canonical(
    rig: &Rig,
    left_intercept_u: f64,
    right_intercept_u: f64,
    camera: Camera,
) -> Result<f64, GeometryError> {
    if !left_intercept_u.is_finite() || !right_intercept_u.is_finite() {
        return Err(GeometryError::NonFinite {
            what: "canonical intercepts",
        });
    }
    let k = rig.camera.intrinsics();
    let z0 = bottom_row_depth_m(&k, rig.mount.tilt_down_deg, rig.mount.height_m)?;
    let mid = 0.5 * (left_intercept_u + right_intercept_u);
    let centre_x = (k.cx - mid) * z0 / k.fx;
    Ok(centre_x - canonical_centre_x_m(rig, 0.0, camera)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::Pose;
    use crate::projection::CameraView;
    use approx::assert_relative_eq;

    /// The default rig's closed-form numbers quoted in docs/geometry.md.
    #[test]
    fn default_rig_closed_forms() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let k = rig.camera.intrinsics();
        let z0 = bottom_row_depth_m(&k, 5.0, 0.35)?;
        assert!((z0 - 0.49165).abs() < 5e-6, "z0 = {z0}");
        let w = canonical_base_width_px(&rig)?;
        assert!((w - 273.6).abs() < 0.05, "w = {w}");
        let d = canonical_intercept_disparity_px(&rig)?.ok_or(GeometryError::NoRightCamera)?;
        assert!((d - 43.2).abs() < 0.05, "d = {d}");
        let vp = canonical_vanishing_point(&rig);
        assert_relative_eq!(vp[0], 160.0);
        assert!((vp[1] - 96.51).abs() < 0.005, "vp v = {}", vp[1]);
        Ok(())
    }

    /// The closed form equals projecting the rows with a canonical camera, for both cameras.
    #[test]
    fn closed_form_matches_projection() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        for i in 0..=20 {
            let o = -0.22 + 0.022 * f64::from(i);
            let pose = Pose::from_degrees(o, 0.0, 0.0, 0.0);
            for cam in [Camera::Left, Camera::Right] {
                let projected = CameraView::new(&rig, &pose, cam).keypoints(0.76)?;
                let closed = canonical_triangle(&rig, o, cam)?;
                for (a, b) in projected.to_array().iter().zip(closed.to_array()) {
                    assert_relative_eq!(a[0], b[0], epsilon = 1e-9);
                    assert_relative_eq!(a[1], b[1], epsilon = 1e-9);
                }
                let width = closed.right_intercept[0] - closed.left_intercept[0];
                assert_relative_eq!(width, canonical_base_width_px(&rig)?, epsilon = 1e-9);
                let back = lateral_offset_from_canonical(
                    &rig,
                    closed.left_intercept[0],
                    closed.right_intercept[0],
                    cam,
                )?;
                assert_relative_eq!(back, o, epsilon = 1e-12);
            }
        }
        Ok(())
    }

    #[test]
    fn degenerate_cases_are_typed_errors() {
        let mut rig = Rig::default_rig();
        let k = rig.camera.intrinsics();
        assert!(matches!(
            bottom_row_depth_m(&k, 5.0, 0.0),
            Err(GeometryError::CameraNotAboveGround { .. })
        ));
        // Tilted up so far that the bottom row looks above the horizon.
        assert!(matches!(
            bottom_row_depth_m(&k, -40.0, 0.35),
            Err(GeometryError::BottomRowMissesGround { .. })
        ));
        rig.camera.baseline_m = None;
        assert_eq!(
            canonical_triangle(&rig, 0.0, Camera::Right),
            Err(GeometryError::NoRightCamera)
        );
        assert_eq!(canonical_intercept_disparity_px(&rig), Ok(None));
    }
}
