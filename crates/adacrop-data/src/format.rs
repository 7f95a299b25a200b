//! Serde types of `dataset.json`, format `adacrop-dataset/1` (see `docs/datasets.md`).

use adacrop_geometry::{KeypointTriple, Rig};
use serde::{Deserialize, Serialize};

/// The format tag every `dataset.json` carries.
pub const FORMAT_VERSION: &str = "adacrop-dataset/1";

/// A dataset: a folder holding `dataset.json` and the image files it names (paths relative to
/// the folder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dataset {
    /// Always [`FORMAT_VERSION`].
    pub format: String,
    /// A human-readable name (e.g. the domain it was rendered from).
    pub name: String,
    /// The rig that recorded it (calibration, mount, field), in the rig schema.
    pub rig: Rig,
    /// The frames, in order.
    pub frames: Vec<Frame>,
}

/// Which part of the experiment a frame belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Labelled frames for supervised source training.
    Train,
    /// Frames for self-supervised adaptation (their labels, if any, are never read by `adapt`).
    Adapt,
    /// Labelled held-out frames for evaluation.
    Val,
}

impl Split {
    /// The lowercase name used in files and on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Adapt => "adapt",
            Split::Val => "val",
        }
    }
}

/// One recorded frame: a left image and, for stereo, the right image of the same instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Frame {
    /// Unique id within the dataset.
    pub id: String,
    /// Left image path, relative to the dataset folder.
    pub left: String,
    /// Right image path (`null` for monocular recordings).
    #[serde(default)]
    pub right: Option<String>,
    /// Roll from the IMU, degrees, + = right side down (`null` if unknown).
    #[serde(default)]
    pub imu_roll_deg: Option<f64>,
    /// The split.
    pub split: Split,
    /// Labels (`null` for unlabelled frames).
    #[serde(default)]
    pub keypoints: Option<FrameKeypoints>,
    /// The true pose (synthetic data only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<PoseRecord>,
    /// When the left image was taken: its header stamp in nanoseconds (ROS time, usually
    /// since the Unix epoch), as recorded by `adacrop import rosbag`; absent when unknown.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stamp_ns: Option<i64>,
}

/// Keypoint labels of a frame, in the dataset's own pixel coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameKeypoints {
    /// Keypoints in the left image.
    pub left: KeypointTriple,
    /// Keypoints in the right image (`null` when monocular or not labelled).
    #[serde(default)]
    pub right: Option<KeypointTriple>,
}

/// The true robot pose of a synthetic frame (metres and degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseRecord {
    /// Lateral offset, metres, + = right of the corridor centre line.
    pub lateral_offset_m: f64,
    /// Heading, degrees, + = yawed right.
    pub heading_deg: f64,
    /// Pitch, degrees, + = nose up.
    pub pitch_deg: f64,
    /// Roll, degrees, + = right side down.
    pub roll_deg: f64,
}

impl PoseRecord {
    /// As a geometry pose (radians).
    pub fn to_pose(&self) -> adacrop_geometry::Pose {
        adacrop_geometry::Pose::from_degrees(
            self.lateral_offset_m,
            self.heading_deg,
            self.pitch_deg,
            self.roll_deg,
        )
    }

    /// From a geometry pose.
    pub fn from_pose(pose: &adacrop_geometry::Pose) -> Self {
        Self {
            lateral_offset_m: pose.lateral_offset_m,
            heading_deg: pose.heading.to_degrees(),
            pitch_deg: pose.pitch.to_degrees(),
            roll_deg: pose.roll.to_degrees(),
        }
    }
}
