//! Projective geometry of an under-canopy crop-row corridor, seen by a rectified stereo rig.
//!
//! This crate is the single source of truth for the conventions used everywhere in adacrop
//! (see `docs/geometry.md`): image and camera frames, the world frame of the corridor, the robot
//! pose, the three semantic keypoints (vanishing point, left and right intercepts), the canonical
//! triangle, the homographies that bring an image to the canonical frame, and the geometric prior
//! of AdaCropFollow that selects pseudo-labels. It has no dependency on any learning framework or
//! image I/O.
//!
//! Where to find things: [`canonical`] (the canonical triangle in closed form), [`homography`]
//! (pitch/heading from the VP, `canonical_from_image`), [`prior`] (the geometric prior),
//! [`pseudo_label`] (pseudo-label selection and transfer), [`navigation`] (heading and offset for
//! a controller), [`projection`] (exact keypoints of a pose), [`rig`] (the rig JSON),
//! [`row_lines`] (keypoints from two drawn crop rows: total-least-squares lines), [`distortion`]
//! (the lens distortion models of raw cameras, for rectification on import).
//!
//! Transforms are named `target_from_source`, so `p_world = world_from_camera * p_camera` reads
//! right to left.

pub mod canonical;
pub mod distortion;
pub mod error;
pub mod homography;
pub mod keypoints;
pub mod navigation;
pub mod pose;
pub mod prior;
pub mod projection;
pub mod pseudo_label;
pub mod rig;
pub mod row_lines;
#[cfg(test)]
mod test_util;

pub use canonical::{canonical_triangle, canonical_triangle_at};
pub use distortion::{Distortion, DistortionError, DistortionModel};
pub use error::GeometryError;
pub use homography::{
    canonical_from_image, canonical_from_image_triple, image_from_canonical,
    image_from_canonical_triple, recover_pitch_heading,
};
pub use keypoints::{Keypoint, KeypointTriple, StereoKeypoints};
pub use navigation::{Navigation, navigation_from_keypoints, navigation_from_stereo};
pub use pose::{Attitude, Pose};
pub use prior::{CameraPrior, GeometricPrior};
pub use projection::{Camera, CameraView, stereo_keypoints};
pub use pseudo_label::{
    PairSelection, PriorMisfit, PseudoLabel, PseudoLabelTolerances, PseudoLabeler, SelectionRule,
    Violation,
};
pub use rig::{Field, Intrinsics, Mount, Rig, RigError, StereoCamera};
pub use row_lines::{ImageLine, RowLineError, keypoints_from_rows};
