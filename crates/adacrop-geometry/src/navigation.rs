//! Navigation output from keypoints: heading and lateral offset for a row-following controller.
//!
//! From one image's keypoint triple and the IMU roll: heading and pitch from the vanishing point
//! ([`recover_pitch_heading`]), then the intercepts in the canonical frame, whose midpoint gives
//! the lateral offset, `o = (cx - (u_L + u_R) / 2) * z0 / fx - X_cam`, independently of the row
//! spacing; the canonical base width gives an estimate of the row spacing, `s = w * z0 / fx`.
//! Exact for exact keypoints of either camera.

use serde::{Deserialize, Serialize};

use crate::canonical::{bottom_row_depth_m, lateral_offset_from_canonical};
use crate::error::GeometryError;
use crate::homography::{canonical_from_image_triple, recover_pitch_heading};
use crate::keypoints::{KeypointTriple, StereoKeypoints};
use crate::projection::Camera;
use crate::rig::Rig;

/// What a row-following controller consumes, estimated from keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Navigation {
    /// Heading relative to the rows, radians, + = yawed right (steer left to correct).
    pub heading: f64,
    /// Pitch, radians, + = nose up (recovered along with the heading).
    pub pitch: f64,
    /// Lateral offset from the corridor centre line, metres, + = right (steer left to correct).
    pub lateral_offset_m: f64,
    /// Row spacing implied by the canonical base width, metres (a consistency check).
    pub row_spacing_m: f64,
}

/// Navigation output from the keypoints of `camera` and the roll (radians).
pub fn navigation_from_keypoints(
    triple: &KeypointTriple,
    roll: f64,
    rig: &Rig,
    camera: Camera,
) -> Result<Navigation, GeometryError> {
    let attitude = recover_pitch_heading(triple.vanishing_point, roll, rig)?;
    let c = canonical_from_image_triple(triple, &attitude, rig, camera)?;
    let (ul, ur) = (c.left_intercept[0], c.right_intercept[0]);
    let k = rig.camera.intrinsics();
    let z0 = bottom_row_depth_m(&k, rig.mount.tilt_down_deg, rig.mount.height_m)?;
    Ok(Navigation {
        heading: attitude.heading,
        pitch: attitude.pitch,
        lateral_offset_m: lateral_offset_from_canonical(rig, ul, ur, camera)?,
        row_spacing_m: (ur - ul) * z0 / k.fx,
    })
}

/// Navigation output from a stereo pair: the mean of the two images' estimates (the left one
/// alone when there is no right prediction or the rig is monocular).
pub fn navigation_from_stereo(
    keypoints: &StereoKeypoints,
    roll: f64,
    rig: &Rig,
) -> Result<Navigation, GeometryError> {
    let left = navigation_from_keypoints(&keypoints.left, roll, rig, Camera::Left)?;
    let Some(right_kp) = keypoints.right.filter(|_| rig.camera.is_stereo()) else {
        return Ok(left);
    };
    let right = navigation_from_keypoints(&right_kp, roll, rig, Camera::Right)?;
    Ok(Navigation {
        heading: 0.5 * (left.heading + right.heading),
        pitch: 0.5 * (left.pitch + right.pitch),
        lateral_offset_m: 0.5 * (left.lateral_offset_m + right.lateral_offset_m),
        row_spacing_m: 0.5 * (left.row_spacing_m + right.row_spacing_m),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projection::stereo_keypoints;
    use crate::test_util::random_pose;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn recovers_heading_and_offset_over_the_sweep() -> Result<(), GeometryError> {
        // On the centre line, and a centred stereo camera (left lens b/2 to the left).
        let mut off_centre = Rig::default_rig();
        off_centre.mount.lateral_offset_m = Some(-0.06);
        for rig in [Rig::default_rig(), off_centre] {
            sweep(&rig)?;
        }
        Ok(())
    }

    fn sweep(rig: &Rig) -> Result<(), GeometryError> {
        let rig = *rig;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for i in 0..1000 {
            let pose = random_pose(&mut rng);
            let kp = stereo_keypoints(&rig, &pose)?;
            let right = kp.right.ok_or(GeometryError::NoRightCamera)?;
            for (nav, what) in [
                (
                    navigation_from_keypoints(&kp.left, pose.roll, &rig, Camera::Left)?,
                    "left",
                ),
                (
                    navigation_from_keypoints(&right, pose.roll, &rig, Camera::Right)?,
                    "right",
                ),
                (navigation_from_stereo(&kp, pose.roll, &rig)?, "stereo"),
            ] {
                let ctx = format!("{what} pose {i}: {pose:?} -> {nav:?}");
                assert!((nav.heading - pose.heading).abs() < 1e-9, "{ctx}");
                assert!((nav.pitch - pose.pitch).abs() < 1e-9, "{ctx}");
                assert!(
                    (nav.lateral_offset_m - pose.lateral_offset_m).abs() < 1e-9,
                    "{ctx}"
                );
                assert!((nav.row_spacing_m - 0.76).abs() < 1e-9, "{ctx}");
            }
        }
        Ok(())
    }

    /// Worked example of docs/geometry.md: canonical intercepts -48.8 and 225.0 px mean 0.2 m right.
    #[test]
    fn worked_example_offset() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let t = KeypointTriple {
            vanishing_point: [160.0, 96.5145],
            left_intercept: [-48.8069, 223.0],
            right_intercept: [224.8021, 223.0],
        };
        let nav = navigation_from_keypoints(&t, 0.0, &rig, Camera::Left)?;
        assert!((nav.lateral_offset_m - 0.2).abs() < 1e-4, "{nav:?}");
        assert!(
            nav.heading.abs() < 1e-5 && nav.pitch.abs() < 1e-5,
            "{nav:?}"
        );
        assert!((nav.row_spacing_m - 0.76).abs() < 1e-4, "{nav:?}");
        Ok(())
    }

    #[test]
    fn heading_sign_matches_the_convention() -> Result<(), GeometryError> {
        // Yawed right: the rows' VP moves left in the image.
        let rig = Rig::default_rig();
        let kp = stereo_keypoints(&rig, &crate::Pose::from_degrees(0.0, 10.0, 0.0, 0.0))?;
        assert!(kp.left.vanishing_point[0] < 160.0 - 10.0, "{kp:?}");
        let nav = navigation_from_keypoints(&kp.left, 0.0, &rig, Camera::Left)?;
        assert!((nav.heading.to_degrees() - 10.0).abs() < 1e-9);
        Ok(())
    }
}
