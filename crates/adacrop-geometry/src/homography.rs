//! Pose recovery from the vanishing point, and the homographies between an image and the canonical frame.
//!
//! - [`recover_pitch_heading`]: from the VP and the IMU roll, pitch and heading in closed form.
//! - [`canonical_from_image`] / [`image_from_canonical`]: the rotation homography
//!   `K * R * K^-1`, `R = camera0_from_camera = robot_from_camera^T * world_from_robot *
//!   robot_from_camera`, which turns a camera of the given attitude into the canonical one
//!   (zero roll, pitch, heading) about the same optical centre. Both cameras of the pair share it.
//! - [`canonical_from_image_triple`] / [`image_from_canonical_triple`]: keypoint triples. An
//!   intercept is not a point that a homography keeps on the bottom row, so the image line
//!   (VP to intercept) is mapped and intersected with the bottom row `v = H - 1` again.
//!
//! The rig rotates about the LEFT optical centre, so the canonicalised left image is exactly the
//! canonical image at the same offset. The right centre is displaced by
//! `b * (world_from_robot * e_x - e_x)` (up to ~8 mm sideways and ~17 mm in height within
//! |heading| <= 20 deg, |roll| <= 8 deg); the rotated right image is the canonical image of a camera at that
//! displaced centre. On the bottom row that displacement is an exact affine map of u
//! ([`BaselineCorrection`]), which the triple functions apply, so that a canonicalised right
//! triple equals the nominal canonical right triangle at the same offset.

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::canonical::bottom_row_depth_m;
use crate::error::GeometryError;
use crate::keypoints::{Keypoint, KeypointTriple};
use crate::pose::{Attitude, robot_from_camera};
use crate::projection::{Camera, line_at_row};
use crate::rig::Rig;

/// Pitch and heading from the vanishing point of the rows and a known roll (the IMU's), in closed
/// form.
///
/// `d_cam = K^-1 [vp, 1]` (the forward direction, camera z > 0), `d_robot = robot_from_camera *
/// d_cam`, and undoing the roll `q = Ry(roll) * d_robot = (-sin psi, cos psi cos theta,
/// -cos psi sin theta)`, so `heading = asin(-q.x)`, `pitch = atan2(-q.z, q.y)`.
///
/// Errors: non-finite input, or a VP whose direction points backwards in the robot frame
/// (no pose with |heading| < 90 deg and |pitch| < 90 deg has it).
pub fn recover_pitch_heading(
    vanishing_point: Keypoint,
    roll: f64,
    rig: &Rig,
) -> Result<Attitude, GeometryError> {
    if !vanishing_point.iter().all(|x| x.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "vanishing point",
        });
    }
    if !roll.is_finite() {
        return Err(GeometryError::NonFinite { what: "roll" });
    }
    let k = rig.camera.intrinsics();
    let d_cam = k.camera_from_image() * Vector3::new(vanishing_point[0], vanishing_point[1], 1.0);
    let d_robot = (robot_from_camera(&rig.mount) * d_cam).normalize();
    let q = Rotation3::from_axis_angle(&Vector3::y_axis(), roll) * d_robot;
    if !(q.y > 1e-9) {
        return Err(GeometryError::PoseRecovery {
            reason: "the row direction points sideways or backwards in the robot frame",
        });
    }
    Ok(Attitude {
        heading: (-q.x).clamp(-1.0, 1.0).asin(),
        pitch: (-q.z).atan2(q.y),
        roll,
    })
}

/// Rotation `camera0_from_camera` taking the axes of a camera at `attitude` to those of the
/// canonical camera: `robot_from_camera^T * world_from_robot * robot_from_camera`.
pub fn canonical_camera_from_camera(attitude: &Attitude, rig: &Rig) -> Matrix3<f64> {
    let rc = robot_from_camera(&rig.mount);
    rc.transpose() * attitude.world_from_robot() * rc
}

/// The homography `K * camera0_from_camera * K^-1` taking homogeneous image pixels of a camera at
/// `attitude` to the canonical image (same for the left and the right camera).
pub fn canonical_from_image(attitude: &Attitude, rig: &Rig) -> Matrix3<f64> {
    let k = rig.camera.intrinsics();
    k.image_from_camera() * canonical_camera_from_camera(attitude, rig) * k.camera_from_image()
}

/// The inverse of [`canonical_from_image`], built from the transposed rotation (no matrix inverse).
pub fn image_from_canonical(attitude: &Attitude, rig: &Rig) -> Matrix3<f64> {
    let k = rig.camera.intrinsics();
    k.image_from_camera()
        * canonical_camera_from_camera(attitude, rig).transpose()
        * k.camera_from_image()
}

/// Map a pixel through a homography; errors when it lands at infinity.
pub fn map_point(
    target_from_source: &Matrix3<f64>,
    p: Keypoint,
    what: &'static str,
) -> Result<Keypoint, GeometryError> {
    let q = target_from_source * Vector3::new(p[0], p[1], 1.0);
    let scale = q.x.abs().max(q.y.abs()).max(1.0);
    if !q.iter().all(|x| x.is_finite()) {
        return Err(GeometryError::NonFinite { what });
    }
    if q.z.abs() <= 1e-12 * scale {
        return Err(GeometryError::PointAtInfinity { what, w: q.z });
    }
    Ok([q.x / q.z, q.y / q.z])
}

/// Map a keypoint triple through a homography: the VP as a point, each intercept by mapping its
/// image line (VP to intercept) and intersecting it with the bottom row `row_v` again.
///
/// The line is built from the two mapped homogeneous points, so an intercept that maps to
/// infinity (or behind the camera) is still handled exactly.
pub fn map_triple(
    target_from_source: &Matrix3<f64>,
    triple: &KeypointTriple,
    row_v: f64,
) -> Result<KeypointTriple, GeometryError> {
    if !triple.is_finite() {
        return Err(GeometryError::NonFinite {
            what: "keypoint triple",
        });
    }
    let h = |p: Keypoint| target_from_source * Vector3::new(p[0], p[1], 1.0);
    let vp_h = h(triple.vanishing_point);
    let vanishing_point = map_point(
        target_from_source,
        triple.vanishing_point,
        "vanishing point",
    )?;
    let intercept = |p: Keypoint, what: &'static str| -> Result<Keypoint, GeometryError> {
        let line = vp_h.cross(&h(p));
        Ok([line_at_row(&line, row_v, what)?, row_v])
    };
    Ok(KeypointTriple {
        vanishing_point,
        left_intercept: intercept(triple.left_intercept, "left crop row")?,
        right_intercept: intercept(triple.right_intercept, "right crop row")?,
    })
}

/// The exact bottom-row map from the rotated (homography-canonicalised) image of `camera` to the
/// nominal canonical image: `u_canonical = cx + scale * (u_rotated - cx) + shift_px`.
///
/// Identity for the left camera. For the right camera the rotated image is that of a canonical
/// camera at the displaced centre `c_L + b * world_from_robot * e_x` (height `h'`, lateral
/// `o + b * x'`), so `scale = h' / h` and `shift_px = fx * b * (x' - 1) / z0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaselineCorrection {
    /// Principal point u, the fixed point of the scaling.
    pub cx: f64,
    /// Ratio of the displaced to the nominal right-centre height, `h' / h`.
    pub scale: f64,
    /// Shift in pixels from the lateral displacement of the right centre.
    pub shift_px: f64,
}

impl BaselineCorrection {
    /// The identity correction (left camera, or a canonical attitude).
    pub fn identity(cx: f64) -> Self {
        Self {
            cx,
            scale: 1.0,
            shift_px: 0.0,
        }
    }

    /// The correction for `camera` of `rig` at `attitude`.
    pub fn for_camera(
        attitude: &Attitude,
        rig: &Rig,
        camera: Camera,
    ) -> Result<Self, GeometryError> {
        let k = rig.camera.intrinsics();
        match camera {
            Camera::Left => Ok(Self::identity(k.cx)),
            Camera::Right => {
                let b = rig.camera.baseline_m.ok_or(GeometryError::NoRightCamera)?;
                let x_axis = attitude.world_from_robot() * Vector3::x();
                let h = rig.mount.height_m;
                let h_displaced = h + b * x_axis.z;
                if !(h_displaced > 0.0) {
                    return Err(GeometryError::CameraNotAboveGround {
                        what: "right",
                        height_m: h_displaced,
                    });
                }
                let z0 = bottom_row_depth_m(&k, rig.mount.tilt_down_deg, h)?;
                Ok(Self {
                    cx: k.cx,
                    scale: h_displaced / h,
                    shift_px: k.fx * b * (x_axis.x - 1.0) / z0,
                })
            }
        }
    }

    /// Nominal canonical u from rotated u.
    pub fn canonical_from_rotated(&self, u: f64) -> f64 {
        self.cx + self.scale * (u - self.cx) + self.shift_px
    }

    /// Rotated u from nominal canonical u.
    pub fn rotated_from_canonical(&self, u: f64) -> f64 {
        self.cx + (u - self.cx - self.shift_px) / self.scale
    }
}

/// Bring a keypoint triple of `camera` at `attitude` to the nominal canonical frame: the rotation
/// homography [`canonical_from_image`], then (right camera) the [`BaselineCorrection`].
///
/// With the attitude recovered from this triple's own VP, the canonical VP is exact
/// (`(cx, cy - fy tan a)`), and for exact keypoints the intercepts equal the canonical triangle
/// at the same offset.
pub fn canonical_from_image_triple(
    triple: &KeypointTriple,
    attitude: &Attitude,
    rig: &Rig,
    camera: Camera,
) -> Result<KeypointTriple, GeometryError> {
    let v_b = rig.camera.intrinsics().bottom_row_v();
    let rotated = map_triple(&canonical_from_image(attitude, rig), triple, v_b)?;
    let c = BaselineCorrection::for_camera(attitude, rig, camera)?;
    Ok(KeypointTriple {
        vanishing_point: rotated.vanishing_point,
        left_intercept: [c.canonical_from_rotated(rotated.left_intercept[0]), v_b],
        right_intercept: [c.canonical_from_rotated(rotated.right_intercept[0]), v_b],
    })
}

/// The inverse of [`canonical_from_image_triple`]: a triple in the nominal canonical frame of
/// `camera` mapped back to the image of a camera at `attitude`.
pub fn image_from_canonical_triple(
    canonical: &KeypointTriple,
    attitude: &Attitude,
    rig: &Rig,
    camera: Camera,
) -> Result<KeypointTriple, GeometryError> {
    let v_b = rig.camera.intrinsics().bottom_row_v();
    let c = BaselineCorrection::for_camera(attitude, rig, camera)?;
    let rotated = KeypointTriple {
        vanishing_point: canonical.vanishing_point,
        left_intercept: [c.rotated_from_canonical(canonical.left_intercept[0]), v_b],
        right_intercept: [c.rotated_from_canonical(canonical.right_intercept[0]), v_b],
    };
    map_triple(&image_from_canonical(attitude, rig), &rotated, v_b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canonical::{canonical_triangle, canonical_triangle_at, canonical_vanishing_point};
    use crate::pose::Pose;
    use crate::projection::CameraView;
    use crate::test_util::random_pose;
    use approx::assert_relative_eq;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn assert_triples_eq(a: &KeypointTriple, b: &KeypointTriple, eps: f64, ctx: &str) {
        for (p, q) in a.to_array().iter().zip(b.to_array()) {
            assert!(
                (p[0] - q[0]).abs() <= eps && (p[1] - q[1]).abs() <= eps,
                "{ctx}: {a:?} != {b:?}"
            );
        }
    }

    #[test]
    fn recovery_is_exact_and_canonicalisation_gives_the_canonical_triangle()
    -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut max_right_dev: f64 = 0.0;
        for i in 0..1000 {
            let pose = random_pose(&mut rng);
            let ctx = format!("pose {i}: {pose:?}");
            let left = CameraView::new(&rig, &pose, Camera::Left).keypoints(0.76)?;
            let right_view = CameraView::new(&rig, &pose, Camera::Right);
            let right = right_view.keypoints(0.76)?;
            // Left/right VP identical (rectified pair, point at infinity).
            assert_relative_eq!(
                left.vanishing_point[0],
                right.vanishing_point[0],
                epsilon = 1e-9
            );
            assert_relative_eq!(
                left.vanishing_point[1],
                right.vanishing_point[1],
                epsilon = 1e-9
            );
            let att = recover_pitch_heading(left.vanishing_point, pose.roll, &rig)?;
            assert!((att.heading - pose.heading).abs() < 1e-10, "{ctx}");
            assert!((att.pitch - pose.pitch).abs() < 1e-10, "{ctx}");
            // Left: exactly the canonical triangle at the same offset.
            let o = pose.lateral_offset_m;
            let canon_l = canonical_from_image_triple(&left, &att, &rig, Camera::Left)?;
            assert_triples_eq(
                &canon_l,
                &canonical_triangle(&rig, o, Camera::Left)?,
                1e-6,
                &ctx,
            );
            // Right, homography only: the canonical triangle of a camera at the displaced centre.
            let rotated = map_triple(&canonical_from_image(&att, &rig), &right, 223.0)?;
            let c = right_view.centre_world;
            assert_triples_eq(
                &rotated,
                &canonical_triangle_at(&rig, c.x, c.z)?,
                1e-6,
                &ctx,
            );
            // Right, with the baseline correction: the nominal canonical right triangle.
            let canon_r = canonical_from_image_triple(&right, &att, &rig, Camera::Right)?;
            let nominal_r = canonical_triangle(&rig, o, Camera::Right)?;
            assert_triples_eq(&canon_r, &nominal_r, 1e-6, &ctx);
            max_right_dev = max_right_dev
                .max((rotated.left_intercept[0] - nominal_r.left_intercept[0]).abs())
                .max((rotated.right_intercept[0] - nominal_r.right_intercept[0]).abs());
            // And back.
            let back_l = image_from_canonical_triple(&canon_l, &att, &rig, Camera::Left)?;
            assert_triples_eq(&back_l, &left, 1e-6, &ctx);
            let back_r = image_from_canonical_triple(&canon_r, &att, &rig, Camera::Right)?;
            assert_triples_eq(&back_r, &right, 1e-6, &ctx);
        }
        // Without the correction the rotated right intercepts are off by up to ~15 px (see docs).
        assert!(
            max_right_dev > 5.0 && max_right_dev < 20.0,
            "{max_right_dev}"
        );
        Ok(())
    }

    /// The size of the right-camera baseline correction over the corners of the sweep ranges
    /// (the numbers quoted in docs/geometry.md): without it the rotated right intercepts would be
    /// up to 14.8 px off the nominal canonical ones, the base width up to 13.7 px.
    #[test]
    fn right_camera_displacement_is_bounded_as_documented() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let (mut du, mut dw, mut dx, mut dz) = (0f64, 0f64, 0f64, 0f64);
        for o in [-0.22, 0.0, 0.22] {
            for heading in [-20.0, -10.0, 0.0, 10.0, 20.0] {
                for pitch in [-5.0, 0.0, 5.0] {
                    for roll in [-8.0, -4.0, 0.0, 4.0, 8.0] {
                        let pose = Pose::from_degrees(o, heading, pitch, roll);
                        let view = CameraView::new(&rig, &pose, Camera::Right);
                        let r = view.keypoints(0.76)?;
                        let rot =
                            map_triple(&canonical_from_image(&pose.attitude(), &rig), &r, 223.0)?;
                        let nom = canonical_triangle(&rig, o, Camera::Right)?;
                        du = du
                            .max((rot.left_intercept[0] - nom.left_intercept[0]).abs())
                            .max((rot.right_intercept[0] - nom.right_intercept[0]).abs());
                        let width = |t: &KeypointTriple| t.right_intercept[0] - t.left_intercept[0];
                        dw = dw.max((width(&rot) - width(&nom)).abs());
                        dx = dx.max((view.centre_world.x - o - 0.12).abs());
                        dz = dz.max((view.centre_world.z - 0.35).abs());
                    }
                }
            }
        }
        assert!((du - 14.80).abs() < 0.01, "intercept deviation {du}");
        assert!((dw - 13.71).abs() < 0.01, "width deviation {dw}");
        assert!(
            (dx - 0.0088).abs() < 1e-4 && (dz - 0.0167).abs() < 1e-4,
            "{dx} {dz}"
        );
        Ok(())
    }

    #[test]
    fn homography_times_inverse_is_identity() {
        let rig = Rig::default_rig();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..1000 {
            let att = random_pose(&mut rng).attitude();
            let prod = canonical_from_image(&att, &rig) * image_from_canonical(&att, &rig);
            assert!((prod - Matrix3::identity()).abs().max() < 1e-12, "{prod}");
        }
    }

    #[test]
    fn canonical_attitude_gives_identity_and_canonical_vp() -> Result<(), GeometryError> {
        let rig = Rig::default_rig();
        let h = canonical_from_image(&Attitude::default(), &rig);
        assert!((h - Matrix3::identity()).abs().max() < 1e-12);
        let att = recover_pitch_heading(canonical_vanishing_point(&rig), 0.1, &rig)?;
        assert!(
            att.heading.abs() < 1e-12 && att.pitch.abs() < 1e-12,
            "{att:?}"
        );
        Ok(())
    }

    #[test]
    fn degenerate_inputs_are_typed_errors() {
        let rig = Rig::default_rig();
        assert!(matches!(
            recover_pitch_heading([f64::NAN, 1.0], 0.0, &rig),
            Err(GeometryError::NonFinite { .. })
        ));
        assert!(matches!(
            recover_pitch_heading([160.0, 100.0], f64::INFINITY, &rig),
            Err(GeometryError::NonFinite { .. })
        ));
        // A VP far below the image: the ray points down the robot's -y after undoing the tilt.
        assert!(matches!(
            recover_pitch_heading([160.0, 1.0e6], 0.0, &rig),
            Err(GeometryError::PoseRecovery { .. })
        ));
        // A triple whose intercept coincides with its VP has no row line.
        let t = KeypointTriple {
            vanishing_point: [160.0, 223.0],
            left_intercept: [160.0, 223.0],
            right_intercept: [200.0, 223.0],
        };
        assert!(matches!(
            map_triple(&Matrix3::identity(), &t, 223.0),
            Err(GeometryError::LineParallelToRow { .. })
        ));
    }

    proptest::proptest! {
        /// Canonicalise then map back reproduces any finite triple (not only exact ones).
        #[test]
        fn triple_round_trip(
            o in -0.22f64..0.22, psi in -20f64..20.0, th in -5f64..5.0, ph in -8f64..8.0,
            du in -30f64..30.0, dv in -15f64..15.0, dl in -40f64..40.0, dr in -40f64..40.0,
        ) {
            let rig = Rig::default_rig();
            let pose = Pose::from_degrees(o, psi, th, ph);
            let exact = CameraView::new(&rig, &pose, Camera::Right).keypoints(0.76)
                .map_err(|e| proptest::test_runner::TestCaseError::fail(e.to_string()))?;
            let noisy = KeypointTriple {
                vanishing_point: [exact.vanishing_point[0] + du, exact.vanishing_point[1] + dv],
                left_intercept: [exact.left_intercept[0] + dl, 223.0],
                right_intercept: [exact.right_intercept[0] + dr, 223.0],
            };
            let att = pose.attitude();
            let fail = |e: GeometryError| proptest::test_runner::TestCaseError::fail(e.to_string());
            let canon = canonical_from_image_triple(&noisy, &att, &rig, Camera::Right).map_err(fail)?;
            let back = image_from_canonical_triple(&canon, &att, &rig, Camera::Right).map_err(fail)?;
            for (p, q) in back.to_array().iter().zip(noisy.to_array()) {
                proptest::prop_assert!((p[0] - q[0]).abs() < 1e-6 && (p[1] - q[1]).abs() < 1e-6);
            }
        }
    }
}
