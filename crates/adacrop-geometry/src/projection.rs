//! Cameras placed in the world, projection, and the exact keypoints of a pose.
//!
//! The rig rotates about the left camera's optical centre, which stays at world `(o, 0, h)` for
//! every pose (a modelling choice that makes canonicalisation of the left image an exact rotation
//! homography). The right camera's centre is `baseline` along the left camera's +x axis.

use nalgebra::{Matrix3, Vector3};

use crate::error::GeometryError;
use crate::keypoints::{KeypointTriple, StereoKeypoints};
use crate::pose::{Pose, world_from_camera_rotation};
use crate::rig::{Intrinsics, Rig};

/// Which camera of the stereo pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Camera {
    /// The left (reference) camera.
    Left,
    /// The right camera, `baseline_m` along the left camera's +x axis.
    Right,
}

/// One camera placed in the world: intrinsics, orientation and optical centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraView {
    /// Intrinsics.
    pub intrinsics: Intrinsics,
    /// Rotation taking camera axes to world axes.
    pub world_from_camera: Matrix3<f64>,
    /// Optical centre in world coordinates, metres.
    pub centre_world: Vector3<f64>,
}

impl CameraView {
    /// The view of `camera` of `rig` at `pose`. Asking for the right camera of a monocular rig
    /// returns the left camera's view.
    pub fn new(rig: &Rig, pose: &Pose, camera: Camera) -> Self {
        let world_from_camera = world_from_camera_rotation(pose, &rig.mount);
        // The robot centre line is at X = o at the camera; the left camera sits m to its right.
        let left_centre = Vector3::new(
            pose.lateral_offset_m + rig.mount.lateral_offset(),
            0.0,
            rig.mount.height_m,
        );
        let centre_world = match (camera, rig.camera.baseline_m) {
            (Camera::Right, Some(b)) => left_centre + world_from_camera.column(0) * b,
            _ => left_centre,
        };
        Self {
            intrinsics: rig.camera.intrinsics(),
            world_from_camera,
            centre_world,
        }
    }

    /// Camera coordinates of a world point.
    pub fn camera_from_world_point(&self, p_world: &Vector3<f64>) -> Vector3<f64> {
        self.world_from_camera.transpose() * (p_world - self.centre_world)
    }

    /// Pixel of a world point, `None` if it is not in front of the camera.
    pub fn project_world(&self, p_world: &Vector3<f64>) -> Option<[f64; 2]> {
        self.intrinsics
            .project(&self.camera_from_world_point(p_world))
    }

    /// Vanishing point of a world direction.
    pub fn vanishing_point(
        &self,
        direction_world: &Vector3<f64>,
    ) -> Result<[f64; 2], GeometryError> {
        let d = self.world_from_camera.transpose() * direction_world.normalize();
        if !(d.z > 1e-12) {
            return Err(GeometryError::VanishingPointBehindCamera { z_cam: d.z });
        }
        Ok([
            self.intrinsics.fx * d.x / d.z + self.intrinsics.cx,
            self.intrinsics.fy * d.y / d.z + self.intrinsics.cy,
        ])
    }

    /// Homogeneous image line `l` (with `l . [u, v, 1] = 0`) of the world line through `point`
    /// along `direction`.
    pub fn image_line(
        &self,
        point_world: &Vector3<f64>,
        direction_world: &Vector3<f64>,
    ) -> Vector3<f64> {
        let rt = self.world_from_camera.transpose();
        let normal_camera = rt * (point_world - self.centre_world).cross(direction_world);
        self.intrinsics.camera_from_image().transpose() * normal_camera
    }

    /// The exact keypoints of this view: the vanishing point of the row direction (world +Y) and
    /// the intersections of the two crop-row ground lines `X = -s/2` and `X = +s/2` with the
    /// bottom image row. `row_spacing_m` is the corridor width.
    pub fn keypoints(&self, row_spacing_m: f64) -> Result<KeypointTriple, GeometryError> {
        let y = Vector3::new(0.0, 1.0, 0.0);
        let vp = self.vanishing_point(&y)?;
        let v_bottom = self.intrinsics.bottom_row_v();
        // The ground in front of the camera is below the VP along each row line: the bottom
        // row must be too, or its "intercepts" are points of the rows' extension behind the
        // horizon (they come out swapped).
        if !(vp[1] < v_bottom) {
            return Err(GeometryError::BottomRowAboveVanishingPoint {
                vp_v: vp[1],
                bottom_v: v_bottom,
            });
        }
        let half = 0.5 * row_spacing_m;
        let left_line = self.image_line(&Vector3::new(-half, 0.0, 0.0), &y);
        let right_line = self.image_line(&Vector3::new(half, 0.0, 0.0), &y);
        // The image line of a ground line also holds the rays of its plane that point above
        // the horizontal: an intercept there is no ground point of the row.
        let on_ground = |line: &Vector3<f64>, what: &'static str| {
            let u = line_at_row(line, v_bottom, what)?;
            let ray = self.world_from_camera
                * (self.intrinsics.camera_from_image() * Vector3::new(u, v_bottom, 1.0));
            if ray.z < 0.0 {
                Ok(u)
            } else {
                Err(GeometryError::InterceptBeyondHorizon { what, u })
            }
        };
        Ok(KeypointTriple {
            vanishing_point: vp,
            left_intercept: [on_ground(&left_line, "left crop row")?, v_bottom],
            right_intercept: [on_ground(&right_line, "right crop row")?, v_bottom],
        })
    }
}

/// The u at which homogeneous image line `l` crosses image row `v`.
pub fn line_at_row(line: &Vector3<f64>, v: f64, what: &'static str) -> Result<f64, GeometryError> {
    let scale = line.x.abs() + line.y.abs();
    if !(scale > 0.0) || line.x.abs() <= 1e-12 * scale {
        return Err(GeometryError::LineParallelToRow { what, row_v: v });
    }
    Ok(-(line.y * v + line.z) / line.x)
}

/// The u at which the image line through points `a` and `b` crosses image row `v`.
pub fn line_through_at_row(
    a: [f64; 2],
    b: [f64; 2],
    v: f64,
    what: &'static str,
) -> Result<f64, GeometryError> {
    let line = Vector3::new(a[0], a[1], 1.0).cross(&Vector3::new(b[0], b[1], 1.0));
    line_at_row(&line, v, what)
}

/// Exact keypoints of both cameras of `rig` at `pose` (right is `None` on a monocular rig).
pub fn stereo_keypoints(rig: &Rig, pose: &Pose) -> Result<StereoKeypoints, GeometryError> {
    let s = rig.field.row_spacing_m;
    let left = CameraView::new(rig, pose, Camera::Left).keypoints(s)?;
    let right = if rig.camera.is_stereo() {
        Some(CameraView::new(rig, pose, Camera::Right).keypoints(s)?)
    } else {
        None
    };
    Ok(StereoKeypoints { left, right })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// The worked numbers of docs/geometry.md: default rig, canonical pose, offset 0.2 m.
    #[test]
    fn default_rig_worked_example() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let k = stereo_keypoints(&rig, &Pose::from_degrees(0.2, 0.0, 0.0, 0.0))?;
        let tilt = 5f64.to_radians();
        let t = 111.0 / 177.0;
        let z0 = 0.35 / (tilt.sin() + t * tilt.cos());
        assert_relative_eq!(k.left.vanishing_point[0], 160.0, epsilon = 1e-9);
        assert_relative_eq!(
            k.left.vanishing_point[1],
            112.0 - 177.0 * tilt.tan(),
            epsilon = 1e-9
        );
        assert_relative_eq!(
            k.left.left_intercept[0],
            160.0 - 177.0 * 0.58 / z0,
            epsilon = 1e-9
        );
        assert_relative_eq!(
            k.left.right_intercept[0],
            160.0 + 177.0 * 0.18 / z0,
            epsilon = 1e-9
        );
        let right = k.right.ok_or(GeometryError::NonFinite { what: "right" })?;
        assert_relative_eq!(
            right.left_intercept[0],
            160.0 - 177.0 * 0.70 / z0,
            epsilon = 1e-9
        );
        // docs/geometry.md's worked example: ~49 px (left image) and ~92 px (right image)
        // beyond the left border.
        assert!((k.left.left_intercept[0] + 49.0).abs() < 1.0);
        assert!((right.left_intercept[0] + 92.0).abs() < 1.0);
        Ok(())
    }

    /// Degenerate views are typed errors, never NaN.
    #[test]
    fn degenerate_views_are_typed_errors() {
        let rig = Rig::default_rig();
        // Facing back down the rows: the VP is behind the camera.
        let back = CameraView::new(
            &rig,
            &Pose::from_degrees(0.0, 120.0, 0.0, 0.0),
            Camera::Left,
        );
        assert!(matches!(
            back.keypoints(0.76),
            Err(GeometryError::VanishingPointBehindCamera { z_cam }) if z_cam < 0.0
        ));
        // Across the rows: the row direction is parallel to the image plane.
        let across = CameraView::new(&rig, &Pose::from_degrees(0.0, 90.0, 0.0, 0.0), Camera::Left);
        assert!(matches!(
            across.keypoints(0.76),
            Err(GeometryError::VanishingPointBehindCamera { .. })
        ));
        // Pitched 40 degrees up: the VP falls below the bottom row, which then sees no ground
        // along the rows (before this check the intercepts came out swapped).
        let up = CameraView::new(&rig, &Pose::from_degrees(0.0, 0.0, 40.0, 0.0), Camera::Left);
        assert!(matches!(
            up.keypoints(0.76),
            Err(GeometryError::BottomRowAboveVanishingPoint { vp_v, bottom_v })
                if vp_v > bottom_v
        ));
        // Rows 5 m apart seen from 0.35 m (the orchard's spacing on the default rig), the robot
        // 1.2 m left of the centre line, turned and rolled (the pose of the synthetic orchard's
        // seed 3, frame 0): the right row's image line crosses the bottom row at u = -30595,
        // beyond the horizon, where the ray points up; it used to come out as a label.
        let mut wide = rig;
        wide.field.row_spacing_m = 5.0;
        wide.field.robot_width_m = 1.2;
        let pose = Pose::from_degrees(
            -1.2166661906421943,
            -10.271562661587376,
            2.8086926504174032,
            5.52074666487807,
        );
        assert!(matches!(
            CameraView::new(&wide, &pose, Camera::Left).keypoints(5.0),
            Err(GeometryError::InterceptBeyondHorizon { what: "right crop row", u }) if u < -30000.0
        ));
        // A horizontal image line never meets the bottom row.
        let horizontal = Vector3::new(0.0, 1.0, -100.0);
        assert_eq!(
            line_at_row(&horizontal, 223.0, "left crop row"),
            Err(GeometryError::LineParallelToRow {
                what: "left crop row",
                row_v: 223.0
            })
        );
        assert!(line_through_at_row([0.0, 5.0], [10.0, 5.0], 223.0, "x").is_err());
        assert!(line_through_at_row([3.0, 5.0], [3.0, 5.0], 223.0, "x").is_err());
        // A monocular rig has no right keypoints.
        let mut mono = rig;
        mono.camera.baseline_m = None;
        assert!(matches!(
            stereo_keypoints(&mono, &Pose::default()),
            Ok(StereoKeypoints { right: None, .. })
        ));
    }
}
