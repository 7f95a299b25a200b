//! The adacrop dataset format (`adacrop-dataset/1`), its validation, parallel loading and the
//! keypoint-aware image transforms (resize, horizontal flip) shared by the model and the CLI.
//!
//! The format is documented in `docs/datasets.md`. Typical use:
//!
//! ```no_run
//! # fn main() -> Result<(), adacrop_data::DataError> {
//! use adacrop_data::{Dataset, NoProgress, Resize, Split};
//! let dir = std::path::Path::new("datasets/sample/early-corn");
//! let dataset = Dataset::load(dir)?; // dataset.json + every image header checked
//! let val: Vec<usize> = dataset.split_frames(Split::Val).map(|(i, _)| i).collect();
//! let frames = dataset.load_frames(dir, &val, &NoProgress)?; // decoded in parallel, in order
//! let c = &dataset.rig.camera;
//! let resize = Resize { from: (c.width, c.height), to: (224, 160) };
//! # let _ = (frames, resize);
//! # Ok(()) }
//! ```
//!
//! Images are `image::RgbImage` (8-bit RGB, row-major, pixel centres at integer coordinates).

pub mod atomic;
pub mod error;
pub mod format;
pub mod images;
pub mod load;
pub mod progress;
pub mod transform;
pub mod validate;

pub use atomic::{temporary_path, write_atomic};
pub use error::{DataError, FrameProblem, FrameRef, Side};
pub use format::{Dataset, FORMAT_VERSION, Frame, FrameKeypoints, PoseRecord, Split};
pub use images::{encode_png, read_rgb, write_png_atomic};
pub use load::{DATASET_FILE, LoadedFrame};
pub use progress::{NoProgress, Progress};
pub use transform::{
    Resize, StereoSample, TransformError, flip_image_horizontal, flip_point_horizontal,
    flip_pose_monocular, flip_rig_horizontal, flip_triple_horizontal, slide_intercepts_to_row,
};
