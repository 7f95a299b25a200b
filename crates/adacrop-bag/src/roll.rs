//! Robot roll from `sensor_msgs/Imu`, interpolated at image stamps.
//!
//! Axes are REP-103 body axes: x forward, y left, z up. The IMU's mount on the robot is the
//! rotation `robot_from_imu = Rz(yaw) * Ry(pitch) * Rx(roll)` (a URDF joint's `rpy` from the
//! robot's base frame to the IMU frame), so `v_robot = robot_from_imu * v_imu`.
//!
//! Roll is the `x` angle of the ZYX (yaw, pitch, roll) decomposition of `fixed_from_robot`:
//! `roll = atan2(R[2][1], R[2][2])`, + = right side down (a right-handed turn about the forward
//! axis lowers the right, -y, side). That is the sign and order of `adacrop-geometry`'s pose
//! (`world_from_robot = Rz(-heading) * Rx(pitch) * Ry(roll)` in its x-right, y-forward axes is
//! `Rz(-heading) * Ry(-pitch) * Rx(roll)` in REP-103 axes), so the value is the dataset's
//! `imu_roll_deg` without conversion. The heading of the fixed frame does not change it.
//!
//! A sample's orientation is its quaternion, unless `orientation_covariance[0] == -1` (no
//! estimate) or the quaternion is zero: then roll comes from gravity, the accelerometer's
//! reading at rest `a = fixed_from_robot^T * (0, 0, g)`, as `atan2(a_y, a_z)` in robot axes.
//! Between two quaternion samples the orientation is slerped; otherwise the two rolls are
//! interpolated linearly (the short way round).

use std::collections::VecDeque;

use nalgebra::{Quaternion, Rotation3, UnitQuaternion, Vector3};

use crate::messages::Imu;

/// Largest time from an image stamp to an IMU sample used for it: 50 ms.
pub const MAX_GAP_NS: i64 = 50_000_000;

/// The IMU's mount on the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuMount {
    robot_from_imu: UnitQuaternion<f64>,
}

impl Default for ImuMount {
    fn default() -> Self {
        Self {
            robot_from_imu: UnitQuaternion::identity(),
        }
    }
}

impl ImuMount {
    /// From REP-103 roll, pitch, yaw in degrees: `Rz(yaw) * Ry(pitch) * Rx(roll)`.
    pub fn from_rpy_deg(roll: f64, pitch: f64, yaw: f64) -> Self {
        Self {
            robot_from_imu: UnitQuaternion::from_euler_angles(
                roll.to_radians(),
                pitch.to_radians(),
                yaw.to_radians(),
            ),
        }
    }

    /// The rotation taking IMU-frame vectors to robot-frame vectors.
    pub fn robot_from_imu(&self) -> UnitQuaternion<f64> {
        self.robot_from_imu
    }
}

/// What one IMU sample says about the robot's attitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Attitude {
    /// `fixed_from_robot` from the orientation quaternion.
    Orientation(UnitQuaternion<f64>),
    /// Roll in radians from gravity.
    GravityRoll(f64),
}

impl Attitude {
    /// Roll in radians, + = right side down.
    pub fn roll(&self) -> f64 {
        match self {
            Attitude::Orientation(q) => roll_of(q),
            Attitude::GravityRoll(r) => *r,
        }
    }

    /// The attitude from a message, or `None` when it has neither a usable orientation nor a
    /// usable acceleration.
    pub fn from_imu(imu: &Imu, mount: &ImuMount) -> Option<Self> {
        let [x, y, z, w] = imu.orientation;
        let q = Quaternion::new(w, x, y, z);
        let has_orientation = imu.orientation_covariance[0] != -1.0
            && q.coords.iter().all(|c| c.is_finite())
            && q.norm() > 1e-6;
        if has_orientation {
            let fixed_from_imu = UnitQuaternion::from_quaternion(q);
            return Some(Attitude::Orientation(
                fixed_from_imu * mount.robot_from_imu.inverse(),
            ));
        }
        let a = Vector3::from(imu.linear_acceleration);
        if !a.iter().all(|c| c.is_finite()) || a.norm() < 1.0 {
            return None;
        }
        let a_robot = mount.robot_from_imu * a;
        Some(Attitude::GravityRoll(a_robot.y.atan2(a_robot.z)))
    }
}

/// The ZYX roll of a rotation: `atan2(R[2][1], R[2][2])`.
pub fn roll_of(q: &UnitQuaternion<f64>) -> f64 {
    let r: Rotation3<f64> = q.to_rotation_matrix();
    let m = r.matrix();
    m[(2, 1)].atan2(m[(2, 2)])
}

/// `a + t (b - a)` on angles, the short way round.
fn lerp_angle(a: f64, b: f64, t: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let d = (b - a + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI;
    let r = a + t * d;
    (r + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI
}

/// Roll at `t` from samples `a` (at or before) and `b` (at or after).
fn interpolate(a: (i64, Attitude), b: (i64, Attitude), t: i64) -> f64 {
    let span = (b.0 - a.0) as f64;
    let s = if span > 0.0 {
        (t - a.0) as f64 / span
    } else {
        0.0
    };
    match (a.1, b.1) {
        (Attitude::Orientation(qa), Attitude::Orientation(qb)) => {
            // Shortest path; two opposite orientations have no defined path: take the nearer.
            let q = qa
                .try_slerp(&qb, s, 1e-9)
                .unwrap_or(if s < 0.5 { qa } else { qb });
            roll_of(&q)
        }
        (x, y) => lerp_angle(x.roll(), y.roll(), s),
    }
}

/// IMU samples in stamp order, kept only as far back as an image may still need them.
#[derive(Debug, Default)]
pub struct RollTrack {
    samples: VecDeque<(i64, Attitude)>,
    latest: Option<i64>,
}

impl RollTrack {
    /// An empty track.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add a sample (late samples are inserted in order).
    pub fn push(&mut self, stamp_ns: i64, attitude: Attitude) {
        let at = self.samples.partition_point(|(t, _)| *t <= stamp_ns);
        self.samples.insert(at, (stamp_ns, attitude));
        self.latest = Some(self.latest.map_or(stamp_ns, |l| l.max(stamp_ns)));
    }

    /// The newest stamp seen.
    pub fn latest(&self) -> Option<i64> {
        self.latest
    }

    /// Whether the roll at `t` can no longer change: a sample at or after `t` has been seen
    /// (samples of one topic arrive in stamp order).
    pub fn settled(&self, t: i64) -> bool {
        self.latest.is_some_and(|l| l >= t)
    }

    /// Roll in radians at `t`: interpolated between the neighbouring samples when both are
    /// within [`MAX_GAP_NS`], the one within it otherwise, `None` when neither is.
    pub fn roll_at(&self, t: i64) -> Option<f64> {
        let after = self.samples.partition_point(|(s, _)| *s < t);
        let next = self.samples.get(after).copied();
        let prev = if next.is_some_and(|(s, _)| s == t) {
            next
        } else {
            after
                .checked_sub(1)
                .and_then(|i| self.samples.get(i).copied())
        };
        let near = |x: Option<(i64, Attitude)>| x.filter(|(s, _)| (s - t).abs() <= MAX_GAP_NS);
        match (near(prev), near(next)) {
            (Some(a), Some(b)) => Some(interpolate(a, b, t)),
            (Some(a), None) => Some(a.1.roll()),
            (None, Some(b)) => Some(b.1.roll()),
            (None, None) => None,
        }
    }

    /// Forget samples no image at or after `t` can need (keeps the last one before it).
    pub fn prune_before(&mut self, t: i64) {
        let before = self.samples.partition_point(|(s, _)| *s < t);
        let drop = before.saturating_sub(1);
        self.samples.drain(..drop);
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether no sample is held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// REP-103 `fixed_from_robot` of a geometry pose (heading, pitch, roll in degrees).
    fn rep103(heading: f64, pitch: f64, roll: f64) -> UnitQuaternion<f64> {
        let z = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -heading.to_radians());
        let y = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -pitch.to_radians());
        let x = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), roll.to_radians());
        z * y * x
    }

    fn imu_with_orientation(q: UnitQuaternion<f64>) -> Imu {
        let c = q.coords;
        Imu {
            orientation: [c.x, c.y, c.z, c.w],
            ..Imu::default()
        }
    }

    fn imu_with_gravity(fixed_from_imu: UnitQuaternion<f64>) -> Imu {
        let a = fixed_from_imu.inverse() * Vector3::new(0.0, 0.0, 9.81);
        let mut cov = [0.0; 9];
        cov[0] = -1.0;
        Imu {
            orientation_covariance: cov,
            linear_acceleration: [a.x, a.y, a.z],
            ..Imu::default()
        }
    }

    #[test]
    fn roll_matches_the_geometry_pose_for_both_sources_and_a_rotated_mount() {
        let mounts = [
            ImuMount::default(),
            ImuMount::from_rpy_deg(180.0, 0.0, 90.0),
            ImuMount::from_rpy_deg(3.0, -20.0, 45.0),
        ];
        for mount in mounts {
            for (h, p, r) in [(0.0, 0.0, 5.0), (12.0, -3.0, -4.5), (-30.0, 2.0, 7.25)] {
                let fixed_from_imu = rep103(h, p, r) * mount.robot_from_imu();
                let q = Attitude::from_imu(&imu_with_orientation(fixed_from_imu), &mount);
                let g = Attitude::from_imu(&imu_with_gravity(fixed_from_imu), &mount);
                for att in [q, g] {
                    let roll = att.map(|a| a.roll().to_degrees()).unwrap_or(f64::NAN);
                    assert_relative_eq!(roll, r, epsilon = 1e-9);
                }
            }
        }
    }

    #[test]
    fn positive_roll_lowers_the_right_side() {
        // The robot's right (-y) axis points below the horizon.
        let q = rep103(0.0, 0.0, 10.0);
        let right = q * Vector3::new(0.0, -1.0, 0.0);
        assert!(right.z < 0.0);
        assert_relative_eq!(roll_of(&q).to_degrees(), 10.0, epsilon = 1e-12);
    }

    #[test]
    fn interpolation_slerp_linear_and_gaps() {
        let mut track = RollTrack::new();
        let ms = 1_000_000;
        track.push(0, Attitude::Orientation(rep103(20.0, 1.0, 2.0)));
        track.push(20 * ms, Attitude::Orientation(rep103(20.0, 1.0, 4.0)));
        track.push(40 * ms, Attitude::GravityRoll(6f64.to_radians()));
        let at = |track: &RollTrack, t| track.roll_at(t).map(f64::to_degrees).unwrap_or(f64::NAN);
        assert_relative_eq!(at(&track, 5 * ms), 2.5, epsilon = 1e-9);
        assert_relative_eq!(at(&track, 20 * ms), 4.0, epsilon = 1e-9);
        assert_relative_eq!(at(&track, 30 * ms), 5.0, epsilon = 1e-9);
        // Past the last sample: held while within 50 ms, then unknown.
        assert_relative_eq!(at(&track, 90 * ms), 6.0, epsilon = 1e-9);
        assert!(track.roll_at(91 * ms).is_none());
        assert!(track.roll_at(-51 * ms).is_none());
        assert!(track.settled(40 * ms) && !track.settled(41 * ms));
        track.prune_before(30 * ms);
        assert_eq!(track.len(), 2);
        assert_relative_eq!(at(&track, 30 * ms), 5.0, epsilon = 1e-9);
    }

    #[test]
    fn gravity_roll_wraps_the_short_way() {
        let a = 179f64.to_radians();
        let b = -179f64.to_radians();
        assert_relative_eq!(
            lerp_angle(a, b, 0.5).abs(),
            std::f64::consts::PI,
            epsilon = 1e-12
        );
    }

    #[test]
    fn samples_without_orientation_or_gravity_are_unusable() {
        let mut cov = [0.0; 9];
        cov[0] = -1.0;
        let imu = Imu {
            orientation_covariance: cov,
            ..Imu::default()
        };
        assert!(Attitude::from_imu(&imu, &ImuMount::default()).is_none());
    }
}
