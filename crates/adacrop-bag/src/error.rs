//! The crate's error type. Messages name the topic, file or field at fault and never the bag's
//! own path (the caller puts that in front).

use std::path::PathBuf;

use thiserror::Error;

use crate::bag::TopicInfo;
use crate::cdr::CdrError;
use crate::pixels::PixelError;

/// Why a bag could not be read or imported.
#[derive(Debug, Error)]
pub enum BagError {
    /// A file could not be opened or read.
    #[error("{path}: cannot read")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The output could not be written.
    #[error("{path}: cannot write")]
    Write {
        /// The file or folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The path is not a bag this crate reads.
    #[error("not a rosbag2 bag: {reason}")]
    NotABag {
        /// What was found instead.
        reason: String,
    },
    /// A ROS 1 bag (`.bag`) that is not a readable version 2.0 bag.
    #[error("{file}: ROS 1 bag: {message}")]
    Ros1 {
        /// The bag's file name.
        file: String,
        /// What is wrong.
        message: String,
    },
    /// A ROS 1 bag whose chunks are compressed.
    #[error(
        "{file}: ROS 1 bag with {compression}-compressed chunks, which are not read: decompress \
         it first with `rosbag decompress {file}` (ROS 1) or convert it with `rosbags-convert`"
    )]
    Ros1Compressed {
        /// The bag's file name.
        file: String,
        /// The chunks' compression (`bz2`, `lz4`).
        compression: String,
    },
    /// A rosbag2 folder whose `metadata.yaml` names no readable storage.
    #[error("metadata.yaml: {message}")]
    Metadata {
        /// What is wrong.
        message: String,
    },
    /// The MCAP container could not be read (before any message).
    #[error("{file}: MCAP: {source}")]
    Mcap {
        /// The file name.
        file: String,
        /// The cause.
        source: mcap::McapError,
    },
    /// An MCAP file could not be encoded.
    #[error("MCAP: cannot encode: {source}")]
    McapWrite {
        /// The cause.
        source: mcap::McapError,
    },
    /// The sqlite3 container could not be read (before any message).
    #[error("{file}: sqlite3: {source}")]
    Sqlite {
        /// The file name.
        file: String,
        /// The cause.
        source: rusqlite::Error,
    },
    /// Topics asked for are not in the bag.
    #[error(
        "{} not in the bag; it has: {}",
        name_list(missing),
        topic_list(available)
    )]
    MissingTopics {
        /// The topics asked for that are absent.
        missing: Vec<String>,
        /// The bag's topics.
        available: Vec<TopicInfo>,
    },
    /// A topic has another message type than the one needed.
    #[error("topic {topic} is {found}, expected {expected}")]
    WrongType {
        /// The topic.
        topic: String,
        /// Its type.
        found: String,
        /// What was expected.
        expected: String,
    },
    /// A topic's messages are neither CDR nor ROS 1 serialised.
    #[error("topic {topic} is serialised as `{found}`, expected `cdr` (or `ros1`)")]
    WrongSerialization {
        /// The topic.
        topic: String,
        /// Its serialisation format.
        found: String,
    },
    /// A message did not decode.
    #[error("{topic}: message {index} does not decode: {source}")]
    Message {
        /// The topic.
        topic: String,
        /// 0-based position of the message on its topic.
        index: u64,
        /// The cause.
        source: CdrError,
    },
    /// An image message's pixels could not be read.
    #[error("{topic}: image at stamp {stamp_ns} ns: {source}")]
    Pixels {
        /// The topic.
        topic: String,
        /// The header stamp.
        stamp_ns: i64,
        /// The cause.
        source: PixelError,
    },
    /// An image's size differs from the camera's.
    #[error(
        "{topic}: image at stamp {stamp_ns} ns is {}x{}, but {camera} says {}x{}",
        found.0, found.1, expected.0, expected.1
    )]
    ImageSize {
        /// The topic.
        topic: String,
        /// The header stamp.
        stamp_ns: i64,
        /// Image (width, height).
        found: (u32, u32),
        /// Camera (width, height).
        expected: (u32, u32),
        /// Where the camera came from (a camera_info topic or the rig parts).
        camera: String,
    },
    /// The left and right images of a pair differ in size.
    #[error(
        "left and right images differ in size at stamp {stamp_ns} ns: {left_topic} {}x{}, {right_topic} {}x{}",
        left.0, left.1, right.0, right.1
    )]
    StereoSize {
        /// Left topic.
        left_topic: String,
        /// Right topic.
        right_topic: String,
        /// The left header stamp.
        stamp_ns: i64,
        /// Left (width, height).
        left: (u32, u32),
        /// Right (width, height).
        right: (u32, u32),
    },
    /// The camera_info describes a raw (distorted) stream that cannot be rectified: an unknown
    /// distortion model, bad coefficients, or a `K`, `R` or `P` that is no camera.
    #[error("{topic}: cannot rectify the raw stream ({model} D={d:?}): {source}")]
    Rectify {
        /// The camera_info topic.
        topic: String,
        /// Its distortion model.
        model: String,
        /// Its coefficients.
        d: Vec<f64>,
        /// The cause.
        source: Box<crate::rectify::RectifyError>,
    },
    /// A raw image could not be rectified (it is not of its camera_info's size).
    #[error("{topic}: image at stamp {stamp_ns} ns: {source}")]
    RectifyImage {
        /// The image topic.
        topic: String,
        /// The header stamp.
        stamp_ns: i64,
        /// The cause.
        source: Box<crate::rectify::RectifyError>,
    },
    /// A camera_info that cannot give a rectified stereo camera.
    #[error("{topic}: {problem}")]
    CameraInfo {
        /// The camera_info topic.
        topic: String,
        /// What is wrong.
        problem: String,
    },
    /// Neither camera_info topics nor a `camera` rig part.
    #[error(
        "no camera: {} not in the bag and --rig-parts has no `camera` part; the bag has: {}",
        name_list(missing),
        topic_list(available)
    )]
    NoCamera {
        /// The camera_info topics looked for.
        missing: Vec<String>,
        /// The bag's topics.
        available: Vec<TopicInfo>,
    },
    /// The camera_info topics are in the bag but hold no message.
    #[error("{topic}: no camera_info message in the bag")]
    NoCameraInfo {
        /// The topic.
        topic: String,
    },
    /// The rig parts file is malformed.
    #[error("{path}: {message}")]
    RigParts {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The assembled rig is not valid.
    #[error(transparent)]
    Rig(#[from] adacrop_geometry::RigError),
    /// The dataset could not be written.
    #[error(transparent)]
    Data(#[from] adacrop_data::DataError),
    /// A PNG could not be encoded.
    #[error("{path}: cannot encode PNG: {message}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// No stereo pair survived pairing and filtering.
    #[error("no stereo pair to write: {detail}")]
    NoPairs {
        /// Counts of what was read and dropped.
        detail: String,
    },
    /// The output folder already exists and is not empty.
    #[error("{path}: already exists and is not empty; remove it or choose another --out")]
    OutputExists {
        /// The folder.
        path: PathBuf,
    },
    /// An import option is invalid.
    #[error("{option}: {message}")]
    Option {
        /// The option, e.g. `--splits`.
        option: &'static str,
        /// What is wrong.
        message: String,
    },
}

fn name_list(names: &[String]) -> String {
    match names {
        [one] => format!("topic {one} is"),
        _ => format!("topics {} are", names.join(", ")),
    }
}

fn topic_list(topics: &[TopicInfo]) -> String {
    if topics.is_empty() {
        return "no topics".to_string();
    }
    topics
        .iter()
        .map(TopicInfo::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}
