//! Reading, checking and writing dataset folders, and loading their images in parallel.
//!
//! `Dataset::read` parses and validates `dataset.json` (no image access); `Dataset::load` also
//! opens every image header (in parallel) to check that it exists, is an image and has the rig's
//! size; `Dataset::load_frames` decodes the images of chosen frames (in parallel, results in the
//! order asked for). `Dataset::write` validates and writes `dataset.json` atomically.

use std::path::{Path, PathBuf};

use image::RgbImage;
use rayon::prelude::*;
use serde::Deserialize;
use serde_json::Value;

use crate::error::{DataError, FrameProblem, FrameRef, Side};
use crate::format::{Dataset, FORMAT_VERSION, Frame, Split};
use crate::images::{decode_rgb, image_size};
use crate::progress::Progress;
use crate::transform::StereoSample;

/// The file name of a dataset's metadata inside its folder.
pub const DATASET_FILE: &str = "dataset.json";

const TOP_LEVEL_FIELDS: [&str; 4] = ["format", "name", "rig", "frames"];

/// One frame with its decoded images.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedFrame {
    /// Position of the frame in the dataset's `frames`.
    pub index: usize,
    /// The frame's metadata.
    pub frame: Frame,
    /// The left image (the rig's size).
    pub left: RgbImage,
    /// The right image (the rig's size), if the frame has one.
    pub right: Option<RgbImage>,
}

impl LoadedFrame {
    /// The images, labels and IMU roll as a sample that the transforms act on.
    pub fn into_sample(self) -> StereoSample {
        StereoSample {
            left: self.left,
            right: self.right,
            keypoints: self.frame.keypoints,
            imu_roll_deg: self.frame.imu_roll_deg,
        }
    }
}

impl Dataset {
    /// An empty dataset of the current format (add frames, then [`Dataset::write`]).
    pub fn new(name: impl Into<String>, rig: adacrop_geometry::Rig) -> Self {
        Self {
            format: FORMAT_VERSION.to_string(),
            name: name.into(),
            rig,
            frames: Vec::new(),
        }
    }

    /// Whether the rig is a stereo rig (has a baseline).
    pub fn is_stereo(&self) -> bool {
        self.rig.camera.is_stereo()
    }

    /// Indices and frames of one split, in file order.
    pub fn split_frames(&self, split: Split) -> impl Iterator<Item = (usize, &Frame)> {
        self.frames
            .iter()
            .enumerate()
            .filter(move |(_, f)| f.split == split)
    }

    /// Parse and validate `dataset.json` text; `context` names it in messages. Schema errors
    /// inside a frame name that frame.
    pub fn from_json_str(text: &str, context: &str) -> Result<Self, DataError> {
        let json_err = |message: String| DataError::Json {
            path: context.into(),
            message,
        };
        let value: Value =
            serde_json::from_str(text).map_err(|e| json_err(describe_syntax_error(text, &e)))?;
        let Value::Object(mut top) = value else {
            return Err(json_err("the top level must be a JSON object".into()));
        };
        match top.get("format") {
            Some(Value::String(tag)) if tag == FORMAT_VERSION => {}
            found => {
                return Err(DataError::FormatTag {
                    path: context.into(),
                    found: found.map_or_else(|| "missing".to_string(), Value::to_string),
                    expected: FORMAT_VERSION,
                });
            }
        }
        if let Some(unknown) = top.keys().find(|k| !TOP_LEVEL_FIELDS.contains(&k.as_str())) {
            return Err(json_err(format!(
                "unknown top-level field `{unknown}` (expected {})",
                TOP_LEVEL_FIELDS.join(", ")
            )));
        }
        let name = match top.remove("name") {
            Some(Value::String(name)) => name,
            Some(other) => return Err(json_err(format!("`name` must be a string, got {other}"))),
            None => return Err(json_err("missing field `name`".into())),
        };
        let rig_value = top
            .remove("rig")
            .ok_or_else(|| json_err("missing field `rig`".into()))?;
        let rig = adacrop_geometry::Rig::from_json_value(rig_value, &format!("{context}: rig"))?;
        let frames_value = match top.remove("frames") {
            Some(Value::Array(frames)) => frames,
            Some(other) => {
                return Err(json_err(format!(
                    "`frames` must be an array, got {}",
                    kind(&other)
                )));
            }
            None => return Err(json_err("missing field `frames`".into())),
        };
        let mut frames = Vec::with_capacity(frames_value.len());
        for (index, value) in frames_value.into_iter().enumerate() {
            let id = value.get("id").and_then(Value::as_str).map(str::to_string);
            let frame = Frame::deserialize(value).map_err(|e| DataError::Frame {
                context: context.to_string(),
                frame: FrameRef { index, id },
                problem: FrameProblem::Schema(e.to_string()),
            })?;
            frames.push(frame);
        }
        let dataset = Dataset {
            format: FORMAT_VERSION.to_string(),
            name,
            rig,
            frames,
        };
        dataset.validate(context)?;
        Ok(dataset)
    }

    /// Read and validate `dir/dataset.json` without touching the images.
    pub fn read(dir: &Path) -> Result<Self, DataError> {
        let path = dir.join(DATASET_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| DataError::Io {
            path: path.clone(),
            source,
        })?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// Read and validate `dir/dataset.json`, then check in parallel that every image exists, has
    /// a readable image header and the rig's size. Pixel data is not decoded here (a file
    /// corrupt past its header is reported by [`Dataset::load_frames`]).
    pub fn load(dir: &Path) -> Result<Self, DataError> {
        let dataset = Self::read(dir)?;
        let context = dir.join(DATASET_FILE).display().to_string();
        let checks: Vec<Result<(), DataError>> = dataset
            .frames
            .par_iter()
            .enumerate()
            .map(|(index, frame)| {
                dataset
                    .check_image_headers(dir, frame)
                    .map_err(|problem| frame_error(&context, index, frame, problem))
            })
            .collect();
        checks.into_iter().collect::<Result<(), _>>()?;
        Ok(dataset)
    }

    /// The file path of an image named in `dataset.json`.
    pub fn image_path(dir: &Path, relative: &str) -> PathBuf {
        dir.join(relative)
    }

    fn check_image_headers(&self, dir: &Path, frame: &Frame) -> Result<(), FrameProblem> {
        let sides = [
            (Side::Left, Some(&frame.left)),
            (Side::Right, frame.right.as_ref()),
        ];
        for (side, rel) in sides {
            if let Some(rel) = rel {
                let path = Self::image_path(dir, rel);
                let size = image_size(&path, side)?;
                self.check_size(&path, side, size)?;
            }
        }
        Ok(())
    }

    fn check_size(&self, path: &Path, side: Side, (w, h): (u32, u32)) -> Result<(), FrameProblem> {
        let c = &self.rig.camera;
        if (w, h) != (c.width, c.height) {
            return Err(FrameProblem::WrongImageSize {
                side,
                path: path.to_path_buf(),
                found_w: w,
                found_h: h,
                rig_w: c.width,
                rig_h: c.height,
            });
        }
        Ok(())
    }

    /// Decode the images of the frames at `indices` (in parallel; the result is in the order of
    /// `indices`, and on failure the first bad frame in that order is reported). Each image must
    /// decode and have the rig's size. `dir` is the dataset folder.
    pub fn load_frames(
        &self,
        dir: &Path,
        indices: &[usize],
        progress: &dyn Progress,
    ) -> Result<Vec<LoadedFrame>, DataError> {
        let context = dir.join(DATASET_FILE).display().to_string();
        if let Some(&index) = indices.iter().find(|&&i| i >= self.frames.len()) {
            return Err(DataError::FrameIndexOutOfRange {
                context,
                index,
                len: self.frames.len(),
            });
        }
        progress.start(indices.len() as u64, "loading images");
        let loaded: Vec<Result<LoadedFrame, DataError>> = indices
            .par_iter()
            .map(|&index| {
                let frame = &self.frames[index];
                let result = self
                    .decode_frame(dir, frame)
                    .map(|(left, right)| LoadedFrame {
                        index,
                        frame: frame.clone(),
                        left,
                        right,
                    })
                    .map_err(|problem| frame_error(&context, index, frame, problem));
                progress.inc(1);
                result
            })
            .collect();
        progress.finish();
        loaded.into_iter().collect()
    }

    /// Decode every frame's images (see [`Dataset::load_frames`]).
    pub fn load_all_frames(
        &self,
        dir: &Path,
        progress: &dyn Progress,
    ) -> Result<Vec<LoadedFrame>, DataError> {
        let indices: Vec<usize> = (0..self.frames.len()).collect();
        self.load_frames(dir, &indices, progress)
    }

    fn decode_frame(
        &self,
        dir: &Path,
        frame: &Frame,
    ) -> Result<(RgbImage, Option<RgbImage>), FrameProblem> {
        let left_path = Self::image_path(dir, &frame.left);
        let left = decode_rgb(&left_path, Side::Left)?;
        self.check_size(&left_path, Side::Left, left.dimensions())?;
        let right = match &frame.right {
            Some(rel) => {
                let path = Self::image_path(dir, rel);
                let right = decode_rgb(&path, Side::Right)?;
                self.check_size(&path, Side::Right, right.dimensions())?;
                Some(right)
            }
            None => None,
        };
        Ok((left, right))
    }

    /// Validate, then write `dir/dataset.json` atomically (pretty JSON), creating `dir` if
    /// needed. Images are the caller's to write (e.g. with [`crate::write_png_atomic`]); run
    /// [`Dataset::load`] afterwards to check them.
    pub fn write(&self, dir: &Path) -> Result<(), DataError> {
        let path = dir.join(DATASET_FILE);
        self.validate(&path.display().to_string())?;
        std::fs::create_dir_all(dir).map_err(|source| DataError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut text = serde_json::to_string_pretty(self).map_err(|e| DataError::Json {
            path: path.clone(),
            message: format!("cannot serialise: {e}"),
        })?;
        text.push('\n');
        crate::write_atomic(&path, text.as_bytes()).map_err(|source| DataError::Io { path, source })
    }
}

fn frame_error(context: &str, index: usize, frame: &Frame, problem: FrameProblem) -> DataError {
    DataError::Frame {
        context: context.to_string(),
        frame: FrameRef {
            index,
            id: Some(frame.id.clone()),
        },
        problem,
    }
}

/// serde's syntax error, plus the id of the frame it is in (the last `"id": "..."` before it)
/// and a hint when the culprit is a NaN or infinity, which JSON cannot express.
fn describe_syntax_error(text: &str, e: &serde_json::Error) -> String {
    let offset: usize = text
        .split_inclusive('\n')
        .take(e.line().saturating_sub(1))
        .map(str::len)
        .sum::<usize>()
        + e.column().saturating_sub(1);
    let before = text.get(..offset.min(text.len())).unwrap_or(text);
    let mut message = format!("invalid JSON: {e}");
    if let Some(id) = last_id_before(before) {
        message.push_str(&format!(" (in or after the frame with id {id:?})"));
    }
    let at = text
        .get(offset.min(text.len())..)
        .unwrap_or("")
        .trim_start_matches('-');
    if ["NaN", "nan", "Infinity", "inf"]
        .iter()
        .any(|w| at.starts_with(w))
    {
        message.push_str("; JSON has no NaN or infinity: label values must be finite numbers");
    }
    message
}

fn last_id_before(text: &str) -> Option<String> {
    let start = text.rfind("\"id\"")? + 4;
    let rest = text[start..]
        .trim_start()
        .strip_prefix(':')?
        .trim_start()
        .strip_prefix('"')?;
    let end = rest.find('"')?;
    Some(rest[..end].to_string())
}

fn kind(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}
