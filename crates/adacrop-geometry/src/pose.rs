//! Robot pose in the corridor and the rotations that place the camera in the world.
//!
//! World frame: origin on the ground on the corridor centre line, X right, Y forward along the
//! rows, Z up. `world_from_robot = Rz(-heading) * Rx(pitch) * Ry(roll)`.

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::rig::Mount;

/// Robot pose relative to the corridor. Angles in radians in code (degrees in files).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// Lateral offset of the camera from the corridor centre line, metres, + = right.
    pub lateral_offset_m: f64,
    /// Heading, radians, + = yawed right (clockwise seen from above).
    pub heading: f64,
    /// Pitch, radians, + = nose up.
    pub pitch: f64,
    /// Roll, radians, + = right side down.
    pub roll: f64,
}

impl Pose {
    /// A pose from an offset in metres and angles in degrees.
    pub fn from_degrees(
        lateral_offset_m: f64,
        heading_deg: f64,
        pitch_deg: f64,
        roll_deg: f64,
    ) -> Self {
        Self {
            lateral_offset_m,
            heading: heading_deg.to_radians(),
            pitch: pitch_deg.to_radians(),
            roll: roll_deg.to_radians(),
        }
    }

    /// The canonical pose at the same offset: zero roll, pitch and heading.
    pub fn canonical(&self) -> Self {
        Self {
            lateral_offset_m: self.lateral_offset_m,
            ..Self::default()
        }
    }

    /// Rotation taking robot axes to world axes: `Rz(-heading) * Rx(pitch) * Ry(roll)`.
    pub fn world_from_robot(&self) -> Matrix3<f64> {
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), -self.heading);
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), self.pitch);
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), self.roll);
        (rz * rx * ry).into_inner()
    }

    /// Is every field finite?
    pub fn is_finite(&self) -> bool {
        [self.lateral_offset_m, self.heading, self.pitch, self.roll]
            .iter()
            .all(|x| x.is_finite())
    }
}

/// Rotation taking camera axes (OpenCV: x right, y down, z forward) to robot axes, for a camera
/// tilted down by `alpha`: columns are the camera's x = (1,0,0), y = (0,-sin a,-cos a),
/// z = (0,cos a,-sin a) in robot axes.
pub fn robot_from_camera(mount: &Mount) -> Matrix3<f64> {
    let a = mount.tilt_down_deg.to_radians();
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, -s, c, 0.0, -c, -s)
}

/// Rotation taking camera axes to world axes for a pose: `world_from_robot * robot_from_camera`.
pub fn world_from_camera_rotation(pose: &Pose, mount: &Mount) -> Matrix3<f64> {
    pose.world_from_robot() * robot_from_camera(mount)
}

/// The orientation part of a [`Pose`]: heading, pitch and roll in radians (same signs).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Attitude {
    /// Heading, radians, + = yawed right (clockwise seen from above).
    pub heading: f64,
    /// Pitch, radians, + = nose up.
    pub pitch: f64,
    /// Roll, radians, + = right side down.
    pub roll: f64,
}

impl Attitude {
    /// The pose with this attitude at lateral offset `lateral_offset_m`.
    pub fn with_offset(&self, lateral_offset_m: f64) -> Pose {
        Pose {
            lateral_offset_m,
            heading: self.heading,
            pitch: self.pitch,
            roll: self.roll,
        }
    }

    /// Rotation taking robot axes to world axes: `Rz(-heading) * Rx(pitch) * Ry(roll)`.
    pub fn world_from_robot(&self) -> Matrix3<f64> {
        self.with_offset(0.0).world_from_robot()
    }

    /// Is every angle finite?
    pub fn is_finite(&self) -> bool {
        [self.heading, self.pitch, self.roll]
            .iter()
            .all(|x| x.is_finite())
    }
}

impl Pose {
    /// The orientation of this pose (the offset dropped).
    pub fn attitude(&self) -> Attitude {
        Attitude {
            heading: self.heading,
            pitch: self.pitch,
            roll: self.roll,
        }
    }
}
