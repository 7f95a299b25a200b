//! ROS 2 bags to adacrop datasets: read a rosbag2 recording (a folder, an `.mcap` or a `.db3`
//! file), or a ROS 1 `.bag` file, of a stereo camera and an IMU, pair left and right images by stamp, attach the IMU
//! roll, and write an `adacrop-dataset/1` folder whose frames are unlabelled.
//! [`foxglove`] writes `adacrop predict`'s predictions as an MCAP file for Foxglove.
//!
//! Containers are read with the `mcap` and `rusqlite` crates, ROS 1 bags by this crate
//! ([`bag`]); the messages' CDR (or ROS 1) bytes are decoded here ([`cdr`], [`messages`], [`pixels`]). The import itself is [`import()`]:
//!
//! ```no_run
//! # fn main() -> Result<(), adacrop_bag::BagError> {
//! use adacrop_bag::{ImportSpec, ImuMount, RigParts, SplitPlan, import};
//! use std::path::{Path, PathBuf};
//! let spec = ImportSpec {
//!     bag: PathBuf::from("field-run"),
//!     left: "/zed/left/image_rect_color".into(),
//!     right: "/zed/right/image_rect_color".into(),
//!     imu: Some("/zed/imu/data".into()),
//!     left_info: None,
//!     right_info: None,
//!     rig_parts: RigParts::from_file(Path::new("rig-parts.json"))?,
//!     out: PathBuf::from("my-field"),
//!     name: None,
//!     every: 1,
//!     rate_hz: None,
//!     start_s: None,
//!     end_s: None,
//!     max_skew_ms: 5.0,
//!     splits: SplitPlan::parse("adapt=0.8,val=0.2")?,
//!     imu_mount: ImuMount::default(),
//!     resize: None,
//! };
//! let summary = import(&spec, &adacrop_data::NoProgress)?;
//! println!("{}", summary.report());
//! # Ok(()) }
//! ```

pub mod bag;
pub mod camera;
pub mod cdr;
pub mod error;
pub mod foxglove;
pub mod import;
mod mcap;
pub mod messages;
pub mod pair;
pub mod pixels;
pub mod rectify;
pub mod roll;
mod ros1;
mod sqlite;
pub mod writer;

pub use bag::{Bag, BagMessage, ReadOutcome, Storage, TopicInfo, Truncation};
pub use camera::{RigParts, resized_rig, stereo_camera};
pub use error::BagError;
pub use foxglove::{
    FramePrediction, FrameStamps, dataset_frame_stamps, frame_stamps, write_predictions_mcap,
};
pub use import::{
    CameraSource, ImportSpec, ImportSummary, SplitPlan, import, parse_resize, sibling_camera_info,
};
pub use roll::{Attitude, ImuMount};
pub use writer::{BagSummary, BagWriter, ImuReading, WriterError, write_sequence_bag};
