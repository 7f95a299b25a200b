//! Predictions as an MCAP file for Foxglove: per predicted left image, a
//! `foxglove.ImageAnnotations` message (the three keypoints as points and the two row lines as
//! a line list, pixels) on [`ANNOTATIONS_TOPIC`] and an `adacrop.RowEstimate` message (frame
//! id, keypoints, confidences, heading, lateral offset) on [`ROWS_TOPIC`], both JSON with a
//! JSON schema, logged and published at the frame's stamp, so the file opens beside the source
//! bag and the annotations draw over the camera stream in an Image panel.
//!
//! Each frame's time is its recorded `stamp_ns` when every predicted frame has one, otherwise
//! the synthetic `index x 100 ms` for all ([`frame_stamps`]).
//!
//! The file is written whole to `.<name>.tmp-<pid>-<n>` in the output's folder and then renamed
//! ([`adacrop_data::write_atomic`]).

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use serde::Serialize;

use crate::error::BagError;

/// Topic of the `foxglove.ImageAnnotations` messages.
pub const ANNOTATIONS_TOPIC: &str = "/adacrop/annotations";
/// Topic of the `adacrop.RowEstimate` messages.
pub const ROWS_TOPIC: &str = "/adacrop/rows";
/// Schema name of the annotations.
pub const ANNOTATIONS_SCHEMA: &str = "foxglove.ImageAnnotations";
/// Schema name of the row estimates.
pub const ROWS_SCHEMA: &str = "adacrop.RowEstimate";

/// Period of the synthetic time line of frames without stamps: 100 ms.
pub const SYNTHETIC_FRAME_PERIOD_NS: i64 = 100_000_000;

/// The MCAP times of predicted frames, in the frames' order ([`frame_stamps`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameStamps {
    /// One time per frame, nanoseconds.
    pub stamps_ns: Vec<i64>,
    /// Frames that had no stamp; when any had none, every time is synthetic.
    pub missing: usize,
}

impl FrameStamps {
    /// Whether the times are the synthetic `index x 100 ms` ([`SYNTHETIC_FRAME_PERIOD_NS`]).
    pub fn synthetic(&self) -> bool {
        self.missing > 0
    }

    /// For synthetic times, the remark to show the user (one line), e.g. `2 of 5 predicted
    /// frames have no stamp_ns; the MCAP uses the synthetic time index x 100 ms for every frame`.
    pub fn note(&self) -> Option<String> {
        self.synthetic().then(|| {
            format!(
                "{} of {} predicted frames have no stamp_ns; the MCAP uses the synthetic time \
                 index x 100 ms for every frame",
                self.missing,
                self.stamps_ns.len()
            )
        })
    }
}

/// The MCAP time of each frame from its recorded stamp (`None`: the frame has none), in order:
/// the recorded stamps when every frame has one; otherwise every frame, stamped or not, gets
/// the synthetic time `index x 100 ms` ([`SYNTHETIC_FRAME_PERIOD_NS`], `index` in the given
/// order), so that the times stay ordered and of one kind, never a mix of recorded and
/// synthetic. No frames give no times (and are not synthetic).
pub fn frame_stamps(stamps: &[Option<i64>]) -> FrameStamps {
    let missing = stamps.iter().filter(|s| s.is_none()).count();
    let stamps_ns = stamps
        .iter()
        .enumerate()
        .map(|(i, stamp)| match (missing, stamp) {
            (0, Some(s)) => *s,
            _ => i as i64 * SYNTHETIC_FRAME_PERIOD_NS,
        })
        .collect();
    FrameStamps { stamps_ns, missing }
}

/// [`frame_stamps`] of the frames of `dataset` named by `frame_ids` (in that order), each with
/// its frame's `stamp_ns`; an id the dataset does not have counts as a frame without a stamp.
pub fn dataset_frame_stamps(dataset: &adacrop_data::Dataset, frame_ids: &[&str]) -> FrameStamps {
    let by_id: std::collections::HashMap<&str, Option<i64>> = dataset
        .frames
        .iter()
        .map(|f| (f.id.as_str(), f.stamp_ns))
        .collect();
    let stamps: Vec<Option<i64>> = frame_ids
        .iter()
        .map(|id| by_id.get(id).copied().flatten())
        .collect();
    frame_stamps(&stamps)
}

/// `PointsAnnotationType.POINTS` in Foxglove's schema.
const POINTS: u8 = 1;
/// `PointsAnnotationType.LINE_LIST` in Foxglove's schema (segments 0-1, 2-3, ...).
const LINE_LIST: u8 = 4;

/// One predicted image, as `adacrop predict` reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePrediction {
    /// The frame id.
    pub frame_id: String,
    /// When the image was taken, nanoseconds (the MCAP log and publish time).
    pub stamp_ns: i64,
    /// VP, left intercept, right intercept, pixels (x, y).
    pub keypoints: [[f64; 2]; 3],
    /// Per keypoint (VP, left, right): the heatmap peak.
    pub confidence: [f64; 3],
    /// Heading, degrees (+ = yawed right), when known.
    pub heading_deg: Option<f64>,
    /// Lateral offset from the corridor centre, metres (+ = right), when known.
    pub lateral_offset_m: Option<f64>,
}

#[derive(Serialize)]
struct Time {
    sec: u32,
    nsec: u32,
}

#[derive(Serialize)]
struct Point2 {
    x: f64,
    y: f64,
}

#[derive(Serialize)]
struct Color {
    r: f64,
    g: f64,
    b: f64,
    a: f64,
}

#[derive(Serialize)]
struct PointsAnnotation {
    timestamp: Time,
    #[serde(rename = "type")]
    kind: u8,
    points: Vec<Point2>,
    outline_color: Color,
    outline_colors: Vec<Color>,
    fill_color: Color,
    thickness: f64,
}

#[derive(Serialize)]
struct ImageAnnotations {
    circles: Vec<serde_json::Value>,
    points: Vec<PointsAnnotation>,
    texts: Vec<serde_json::Value>,
}

#[derive(Serialize)]
struct RowEstimate<'a> {
    frame_id: &'a str,
    timestamp: Time,
    vanishing_point: Point2,
    left_intercept: Point2,
    right_intercept: Point2,
    confidence: [f64; 3],
    heading_deg: Option<f64>,
    lateral_offset_m: Option<f64>,
}

/// The JSON schema of the `foxglove.ImageAnnotations` messages written (the fields emitted).
pub const ANNOTATIONS_SCHEMA_TEXT: &str = r##"{
  "title": "foxglove.ImageAnnotations",
  "description": "Array of annotations for a 2D image",
  "$comment": "Subset of Foxglove's ImageAnnotations schema: circles and texts are always empty",
  "type": "object",
  "$defs": {
    "time": {
      "type": "object",
      "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
      "required": ["sec", "nsec"]
    },
    "color": {
      "type": "object",
      "properties": {"r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}},
      "required": ["r", "g", "b", "a"]
    },
    "point2": {
      "type": "object",
      "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
      "required": ["x", "y"]
    }
  },
  "properties": {
    "circles": {"type": "array", "items": {"type": "object"}},
    "points": {
      "type": "array",
      "items": {
        "title": "foxglove.PointsAnnotation",
        "type": "object",
        "properties": {
          "timestamp": {"$ref": "#/$defs/time"},
          "type": {"type": "integer", "oneOf": [
            {"title": "UNKNOWN", "const": 0},
            {"title": "POINTS", "const": 1},
            {"title": "LINE_LOOP", "const": 2},
            {"title": "LINE_STRIP", "const": 3},
            {"title": "LINE_LIST", "const": 4}
          ]},
          "points": {"type": "array", "items": {"$ref": "#/$defs/point2"}},
          "outline_color": {"$ref": "#/$defs/color"},
          "outline_colors": {"type": "array", "items": {"$ref": "#/$defs/color"}},
          "fill_color": {"$ref": "#/$defs/color"},
          "thickness": {"type": "number", "minimum": 0}
        },
        "required": ["timestamp", "type", "points", "outline_color", "outline_colors", "fill_color", "thickness"]
      }
    },
    "texts": {"type": "array", "items": {"type": "object"}}
  },
  "required": ["circles", "points", "texts"]
}"##;

/// The JSON schema of the `adacrop.RowEstimate` messages.
pub const ROWS_SCHEMA_TEXT: &str = r##"{
  "title": "adacrop.RowEstimate",
  "description": "adacrop's crop-row estimate of one left image: keypoints in pixels, heatmap-peak confidences, heading and lateral offset",
  "type": "object",
  "$defs": {
    "point2": {
      "type": "object",
      "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
      "required": ["x", "y"]
    }
  },
  "properties": {
    "frame_id": {"type": "string"},
    "timestamp": {
      "type": "object",
      "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
      "required": ["sec", "nsec"]
    },
    "vanishing_point": {"$ref": "#/$defs/point2"},
    "left_intercept": {"$ref": "#/$defs/point2"},
    "right_intercept": {"$ref": "#/$defs/point2"},
    "confidence": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3, "description": "VP, left, right"},
    "heading_deg": {"type": ["number", "null"], "description": "degrees, + = yawed right"},
    "lateral_offset_m": {"type": ["number", "null"], "description": "metres from the corridor centre, + = right"}
  },
  "required": ["frame_id", "timestamp", "vanishing_point", "left_intercept", "right_intercept", "confidence", "heading_deg", "lateral_offset_m"]
}"##;

fn time(stamp_ns: i64) -> Time {
    // Stamps are checked non-negative and below 2^32 s before this is called.
    let ns = stamp_ns.max(0) as u64;
    Time {
        sec: (ns / 1_000_000_000) as u32,
        nsec: (ns % 1_000_000_000) as u32,
    }
}

fn point(p: [f64; 2]) -> Point2 {
    Point2 { x: p[0], y: p[1] }
}

const MAGENTA: Color = Color {
    r: 1.0,
    g: 0.0,
    b: 1.0,
    a: 1.0,
};

fn annotations(p: &FramePrediction) -> ImageAnnotations {
    let [vp, left, right] = p.keypoints;
    let keypoints = PointsAnnotation {
        timestamp: time(p.stamp_ns),
        kind: POINTS,
        points: vec![point(vp), point(left), point(right)],
        outline_color: MAGENTA,
        outline_colors: Vec::new(),
        fill_color: MAGENTA,
        thickness: 8.0,
    };
    let rows = PointsAnnotation {
        timestamp: time(p.stamp_ns),
        kind: LINE_LIST,
        points: vec![point(left), point(vp), point(right), point(vp)],
        outline_color: MAGENTA,
        outline_colors: Vec::new(),
        fill_color: Color { a: 0.0, ..MAGENTA },
        thickness: 2.0,
    };
    ImageAnnotations {
        circles: Vec::new(),
        points: vec![keypoints, rows],
        texts: Vec::new(),
    }
}

fn row_estimate(p: &FramePrediction) -> RowEstimate<'_> {
    RowEstimate {
        frame_id: &p.frame_id,
        timestamp: time(p.stamp_ns),
        vanishing_point: point(p.keypoints[0]),
        left_intercept: point(p.keypoints[1]),
        right_intercept: point(p.keypoints[2]),
        confidence: p.confidence,
        heading_deg: p.heading_deg.filter(|v| v.is_finite()),
        lateral_offset_m: p.lateral_offset_m.filter(|v| v.is_finite()),
    }
}

/// The MCAP bytes of `predictions` (see the module documentation).
///
/// Errors: a negative stamp, or one past the `{sec: u32}` range ([`BagError::Option`] on
/// `--mcap`), or an encoding failure ([`BagError::McapWrite`]).
pub fn predictions_mcap(predictions: &[FramePrediction]) -> Result<Vec<u8>, BagError> {
    const MAX_NS: i64 = (u32::MAX as i64 + 1) * 1_000_000_000 - 1;
    if let Some(p) = predictions
        .iter()
        .find(|p| !(0..=MAX_NS).contains(&p.stamp_ns))
    {
        return Err(BagError::Option {
            option: "--mcap",
            message: format!(
                "frame {}: stamp {} ns is outside 0 ..= {MAX_NS} ns",
                p.frame_id, p.stamp_ns
            ),
        });
    }
    let wrap = |source: mcap::McapError| BagError::McapWrite { source };
    let mut writer = mcap::WriteOptions::new()
        .profile("")
        .create(Cursor::new(Vec::new()))
        .map_err(wrap)?;
    let no_metadata = BTreeMap::new();
    let ann_schema = writer
        .add_schema(
            ANNOTATIONS_SCHEMA,
            "jsonschema",
            ANNOTATIONS_SCHEMA_TEXT.as_bytes(),
        )
        .map_err(wrap)?;
    let ann = writer
        .add_channel(ann_schema, ANNOTATIONS_TOPIC, "json", &no_metadata)
        .map_err(wrap)?;
    let rows_schema = writer
        .add_schema(ROWS_SCHEMA, "jsonschema", ROWS_SCHEMA_TEXT.as_bytes())
        .map_err(wrap)?;
    let rows = writer
        .add_channel(rows_schema, ROWS_TOPIC, "json", &no_metadata)
        .map_err(wrap)?;
    for (seq, p) in predictions.iter().enumerate() {
        let stamp = p.stamp_ns as u64;
        let bodies = [
            (ann, serde_json::to_vec(&annotations(p))),
            (rows, serde_json::to_vec(&row_estimate(p))),
        ];
        for (channel_id, body) in bodies {
            let body = body.map_err(|e| BagError::Option {
                option: "--mcap",
                message: format!("frame {}: cannot encode JSON: {e}", p.frame_id),
            })?;
            writer
                .write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id,
                        sequence: seq as u32,
                        log_time: stamp,
                        publish_time: stamp,
                    },
                    &body,
                )
                .map_err(wrap)?;
        }
    }
    writer.finish().map_err(wrap)?;
    Ok(writer.into_inner().into_inner())
}

/// Write `predictions` to the MCAP file `path` atomically (a temporary file in the same folder,
/// then a rename).
///
/// Errors: as [`predictions_mcap`], and [`BagError::Write`] when the file cannot be written
/// (e.g. its folder does not exist).
pub fn write_predictions_mcap(
    path: &Path,
    predictions: &[FramePrediction],
) -> Result<(), BagError> {
    let bytes = predictions_mcap(predictions)?;
    adacrop_data::write_atomic(path, &bytes).map_err(|source| BagError::Write {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recorded_stamps_are_kept_only_when_every_frame_has_one() {
        let all = frame_stamps(&[Some(5), Some(3), Some(9)]);
        assert_eq!(all.stamps_ns, [5, 3, 9]);
        assert!(!all.synthetic() && all.note().is_none());

        // One frame without a stamp: every frame gets index x 100 ms, the stamped ones too.
        let one = frame_stamps(&[Some(5), None, Some(9)]);
        assert_eq!(one.stamps_ns, [0, 100_000_000, 200_000_000]);
        assert_eq!(one.missing, 1);
        assert_eq!(
            one.note().as_deref(),
            Some(
                "1 of 3 predicted frames have no stamp_ns; the MCAP uses the synthetic time \
                 index x 100 ms for every frame"
            )
        );

        let none = frame_stamps(&[None, None]);
        assert_eq!(none.stamps_ns, [0, SYNTHETIC_FRAME_PERIOD_NS]);
        assert!(none.synthetic());

        let empty = frame_stamps(&[]);
        assert!(empty.stamps_ns.is_empty() && !empty.synthetic());
    }

    #[test]
    fn dataset_frames_are_found_by_id_and_unknown_ids_have_no_stamp() {
        let mut dataset = adacrop_data::Dataset::new("d", adacrop_geometry::Rig::default_rig());
        dataset.frames = ["a", "b"]
            .iter()
            .enumerate()
            .map(|(i, id)| adacrop_data::Frame {
                id: (*id).into(),
                left: format!("left/{id}.png"),
                right: None,
                imu_roll_deg: None,
                split: adacrop_data::Split::Val,
                keypoints: None,
                pose: None,
                stamp_ns: Some(1_000 + i as i64),
            })
            .collect();
        let found = dataset_frame_stamps(&dataset, &["b", "a"]);
        assert_eq!(found.stamps_ns, [1_001, 1_000]);
        assert!(!found.synthetic());
        let unknown = dataset_frame_stamps(&dataset, &["a", "zz"]);
        assert_eq!(unknown.stamps_ns, [0, SYNTHETIC_FRAME_PERIOD_NS]);
        assert_eq!(unknown.missing, 1);
    }
}
