//! Typed errors of reading, validating, loading and writing datasets; every frame-level error
//! names the frame (index and id) and the problem.

use std::fmt;
use std::path::PathBuf;

use thiserror::Error;

/// Where a frame sits in `dataset.json`: its position in `frames` and, when it could be read,
/// its id. Displays as `frame 3 (id "000123")`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRef {
    /// Zero-based position in the `frames` array.
    pub index: usize,
    /// The frame's id, if it could be read.
    pub id: Option<String>,
}

impl fmt::Display for FrameRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.id {
            Some(id) => write!(f, "frame {} (id {:?})", self.index, id),
            None => write!(f, "frame {}", self.index),
        }
    }
}

/// Which image of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The left (reference) camera's image.
    Left,
    /// The right camera's image.
    Right,
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::Left => "left",
            Side::Right => "right",
        })
    }
}

/// What is wrong with one frame.
#[derive(Debug, Error)]
pub enum FrameProblem {
    /// The frame's JSON does not match the schema: a missing or unknown field, a wrong type, an
    /// unknown split name, a label with a missing coordinate. The message is serde's.
    #[error("does not match the frame schema: {0}")]
    Schema(String),
    /// The id is empty or contains characters other than `A-Z a-z 0-9 . _ -` (ids become file
    /// names of outputs), or starts with a dot.
    #[error(
        "id {id:?} is not a valid id (use 1-128 characters from A-Z a-z 0-9 . _ -, not starting with '.')"
    )]
    BadId {
        /// The offending id.
        id: String,
    },
    /// Another frame already uses this id.
    #[error("duplicate id: frame {first_index} already has id {id:?}")]
    DuplicateId {
        /// The id.
        id: String,
        /// The index of the first frame with this id.
        first_index: usize,
    },
    /// An image path is absolute, contains `..`, or otherwise leaves the dataset folder.
    #[error(
        "{side} image path {path:?} must be relative to the dataset folder and stay inside it (no '/', '..' or drive prefix at the start, no '..' anywhere)"
    )]
    PathEscapes {
        /// Which image.
        side: Side,
        /// The path as written in `dataset.json`.
        path: String,
    },
    /// A right image on a monocular rig (`rig.camera.baseline_m` is null).
    #[error("has a right image {path:?} but the rig is monocular (camera.baseline_m is null)")]
    RightImageOnMonocularRig {
        /// The right image path.
        path: String,
    },
    /// Right-camera keypoints without a right image.
    #[error("has right-camera keypoints but no right image")]
    RightKeypointsWithoutImage,
    /// A label, pose or IMU value is NaN or infinite.
    #[error("{field} is not finite ({value})")]
    NonFinite {
        /// The dotted field name, e.g. `keypoints.left.vanishing_point[0]`.
        field: String,
        /// The value.
        value: f64,
    },
    /// An intercept is not on the bottom image row `v = height - 1`.
    #[error(
        "{field} has v = {v} but intercepts lie on the bottom image row v = {bottom} (compute intercepts on that row: see 'Labelling' in docs/datasets.md)"
    )]
    InterceptOffBottomRow {
        /// The dotted field name, e.g. `keypoints.right.left_intercept`.
        field: String,
        /// The v found.
        v: f64,
        /// `rig.camera.height - 1`.
        bottom: f64,
    },
    /// A vanishing point on or below the bottom row: the row lines would meet below the
    /// intercepts (a camera that sees the rows converge must look along them, not down).
    #[error(
        "{field} has v = {v}, on or below the bottom image row v = {bottom}: the vanishing point lies above the intercepts"
    )]
    VanishingPointBelowBottomRow {
        /// The dotted field name, e.g. `keypoints.left.vanishing_point`.
        field: String,
        /// The v found.
        v: f64,
        /// `rig.camera.height - 1`.
        bottom: f64,
    },
    /// An image file does not exist or cannot be opened.
    #[error("{side} image {path} cannot be opened: {source}")]
    MissingImage {
        /// Which image.
        side: Side,
        /// The resolved file path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An image file exists but is not a decodable image (unknown format, truncated, corrupt).
    #[error("{side} image {path} is not a readable image: {message}")]
    CorruptImage {
        /// Which image.
        side: Side,
        /// The resolved file path.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// An image's size is not the rig's `camera.width x camera.height`.
    #[error("{side} image {path} is {found_w}x{found_h} but the rig says {rig_w}x{rig_h}")]
    WrongImageSize {
        /// Which image.
        side: Side,
        /// The resolved file path.
        path: PathBuf,
        /// Width found.
        found_w: u32,
        /// Height found.
        found_h: u32,
        /// The rig's width.
        rig_w: u32,
        /// The rig's height.
        rig_h: u32,
    },
}

/// Why a dataset could not be read, validated, loaded or written.
#[derive(Debug, Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// `dataset.json` is not valid JSON, or its top level does not match the schema.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The `format` tag is missing or is not the version this build reads.
    #[error("{path}: format tag is {found}, expected \"{expected}\" (see docs/datasets.md)")]
    FormatTag {
        /// The file.
        path: PathBuf,
        /// The tag found (JSON text, or `missing`).
        found: String,
        /// The supported tag.
        expected: &'static str,
    },
    /// The embedded rig is invalid.
    #[error(transparent)]
    Rig(#[from] adacrop_geometry::RigError),
    /// The dataset has no frames.
    #[error("{context}: the dataset has no frames")]
    NoFrames {
        /// The file or dataset name.
        context: String,
    },
    /// One frame is invalid.
    #[error("{context}: {frame} {problem}")]
    Frame {
        /// The file or dataset name.
        context: String,
        /// Which frame.
        frame: FrameRef,
        /// What is wrong with it.
        problem: FrameProblem,
    },
    /// A frame index outside the dataset was requested.
    #[error("{context}: frame index {index} is out of range (the dataset has {len} frames)")]
    FrameIndexOutOfRange {
        /// The file or dataset name.
        context: String,
        /// The index asked for.
        index: usize,
        /// The number of frames.
        len: usize,
    },
    /// A file that should be an image could not be decoded.
    #[error("{path}: not a readable image: {message}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// An image could not be encoded.
    #[error("{path}: cannot encode image: {message}")]
    Encode {
        /// The target file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
}

impl DataError {
    /// The frame this error is about, if it is a frame-level error.
    pub fn frame(&self) -> Option<&FrameRef> {
        match self {
            DataError::Frame { frame, .. } => Some(frame),
            _ => None,
        }
    }
}
