//! The stereo rig, its mount on the robot and the field layout, with the rig JSON schema.
//!
//! Schema (`configs/rigs/default.json`):
//! ```json
//! {"camera": {"width": 320, "height": 224, "fx": 177.0, "fy": 177.0, "cx": 160.0, "cy": 112.0,
//!             "baseline_m": 0.12},
//!  "mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
//!  "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}
//! ```
//! `baseline_m` may be `null` (or omitted) for a monocular camera. Unknown fields are rejected.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a rig could not be loaded or is not physically valid.
#[derive(Debug, Error)]
pub enum RigError {
    /// The file could not be read.
    /// (The cause is the error's `source()`, so `{:#}` prints it once.)
    #[error("{path}: cannot read rig file")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The JSON is malformed or does not match the schema (missing or unknown field, wrong type).
    #[error("{context}: invalid rig JSON: {message}")]
    Json {
        /// The file, or "rig" for an in-memory document.
        context: String,
        /// serde's message, which names the field and position.
        message: String,
    },
    /// A field holds a value that is not physically valid.
    #[error("{context}: rig field `{field}` {reason}")]
    Invalid {
        /// The file, or "rig" for an in-memory document.
        context: String,
        /// The dotted field name, e.g. `camera.fx`.
        field: &'static str,
        /// What is wrong with it, with the offending value.
        reason: String,
    },
}

/// Pinhole intrinsics of one camera (OpenCV convention, pixel centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point u, pixels.
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`, i.e. `image_from_camera` on normalised rays.
    pub fn image_from_camera(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// `K^-1`, mapping homogeneous pixels to camera rays with z = 1.
    pub fn camera_from_image(&self) -> Matrix3<f64> {
        Matrix3::new(
            1.0 / self.fx,
            0.0,
            -self.cx / self.fx,
            0.0,
            1.0 / self.fy,
            -self.cy / self.fy,
            0.0,
            0.0,
            1.0,
        )
    }

    /// The bottom image row, `v = height - 1`, on which intercepts are defined.
    pub fn bottom_row_v(&self) -> f64 {
        f64::from(self.height) - 1.0
    }

    /// Project a point in camera coordinates (x right, y down, z forward) to pixels.
    /// Returns `None` when the point is not in front of the camera.
    pub fn project(&self, p_camera: &Vector3<f64>) -> Option<[f64; 2]> {
        if p_camera.z <= 0.0 {
            return None;
        }
        Some([
            self.fx * p_camera.x / p_camera.z + self.cx,
            self.fy * p_camera.y / p_camera.z + self.cy,
        ])
    }
}

/// A rectified stereo camera: two identical pinhole cameras, the right one `baseline_m` along the
/// left camera's +x axis. A monocular camera has no baseline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StereoCamera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along u, pixels.
    pub fx: f64,
    /// Focal length along v, pixels.
    pub fy: f64,
    /// Principal point u, pixels.
    pub cx: f64,
    /// Principal point v, pixels.
    pub cy: f64,
    /// Stereo baseline in metres (`None` for a monocular camera).
    #[serde(default)]
    pub baseline_m: Option<f64>,
}

impl StereoCamera {
    /// The (shared) intrinsics of both cameras.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// Whether the camera is a stereo pair.
    pub fn is_stereo(&self) -> bool {
        self.baseline_m.is_some()
    }
}

/// How the camera sits on the robot: the left camera's optical centre `height_m` above the
/// ground and `lateral_offset_m` to the right of the robot centre line (0, the default, when it
/// is on it), optical axis tilted down by `tilt_down_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// Height of the left camera's optical centre above the ground, metres.
    pub height_m: f64,
    /// Downward tilt of the optical axis from horizontal, degrees, in (-90, 90).
    pub tilt_down_deg: f64,
    /// How far the left camera's optical centre sits to the right (+) or left (-) of the robot
    /// centre line, metres; absent = 0. A stereo camera mounted centred has its left lens at
    /// `-baseline / 2` (e.g. -0.06 for a ZED 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lateral_offset_m: Option<f64>,
}

impl Mount {
    /// [`Mount::lateral_offset_m`], 0 when absent.
    pub fn lateral_offset(&self) -> f64 {
        self.lateral_offset_m.unwrap_or(0.0)
    }
}

/// The field layout that the geometric prior needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Field {
    /// Distance between the two crop rows beside the robot, metres.
    pub row_spacing_m: f64,
    /// Width of the robot, metres (bounds the lateral offset).
    pub robot_width_m: f64,
}

impl Field {
    /// Largest lateral offset the robot can have without touching a row: `s/2 - robot_width/2`.
    pub fn max_lateral_offset_m(&self) -> f64 {
        0.5 * (self.row_spacing_m - self.robot_width_m)
    }
}

/// Everything known about the robot's camera and field: calibration, mount and layout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rig {
    /// The stereo camera.
    pub camera: StereoCamera,
    /// The mount.
    pub mount: Mount,
    /// The field.
    pub field: Field,
}

impl Rig {
    /// The default rig: a ZED 2 class camera cropped and resized to 320x224, as on small
    /// under-canopy robots in 0.76 m corn rows (the values of `configs/rigs/default.json`).
    pub fn default_rig() -> Self {
        Self {
            camera: StereoCamera {
                width: 320,
                height: 224,
                fx: 177.0,
                fy: 177.0,
                cx: 160.0,
                cy: 112.0,
                baseline_m: Some(0.12),
            },
            mount: Mount {
                height_m: 0.35,
                tilt_down_deg: 5.0,
                lateral_offset_m: None,
            },
            field: Field {
                row_spacing_m: 0.76,
                robot_width_m: 0.32,
            },
        }
    }

    /// Parse and validate a rig from JSON text; `context` names the source in error messages.
    pub fn from_json_str(text: &str, context: &str) -> Result<Self, RigError> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| RigError::Json {
            context: context.to_string(),
            message: e.to_string(),
        })?;
        Self::from_json_value(value, context)
    }

    /// Parse and validate a rig from a serde_json value (e.g. embedded in a dataset file).
    ///
    /// The document's shape is checked first, so that a missing, unknown or mistyped field is
    /// reported by its dotted name (`camera.fx`).
    pub fn from_json_value(value: serde_json::Value, context: &str) -> Result<Self, RigError> {
        check_schema(&value, context)?;
        let rig: Rig = serde_json::from_value(value).map_err(|e| RigError::Json {
            context: context.to_string(),
            message: e.to_string(),
        })?;
        rig.validate(context)?;
        Ok(rig)
    }

    /// Read, parse and validate a rig JSON file.
    pub fn from_json_file(path: &Path) -> Result<Self, RigError> {
        let text = std::fs::read_to_string(path).map_err(|source| RigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// Check that every value is finite and physically valid; the error names the field.
    pub fn validate(&self, context: &str) -> Result<(), RigError> {
        let bad = |field: &'static str, reason: String| {
            Err(RigError::Invalid {
                context: context.to_string(),
                field,
                reason,
            })
        };
        let c = &self.camera;
        if c.width < 2 {
            return bad(
                "camera.width",
                format!("must be at least 2 pixels, got {}", c.width),
            );
        }
        if c.height < 2 {
            return bad(
                "camera.height",
                format!("must be at least 2 pixels, got {}", c.height),
            );
        }
        let positive: [(&'static str, f64); 5] = [
            ("camera.fx", c.fx),
            ("camera.fy", c.fy),
            ("mount.height_m", self.mount.height_m),
            ("field.row_spacing_m", self.field.row_spacing_m),
            ("field.robot_width_m", self.field.robot_width_m),
        ];
        for (field, value) in positive {
            if !value.is_finite() {
                return bad(field, format!("must be finite, got {value}"));
            }
            if value <= 0.0 {
                return bad(field, format!("must be positive, got {value}"));
            }
        }
        for (field, value, size) in [("camera.cx", c.cx, c.width), ("camera.cy", c.cy, c.height)] {
            if !value.is_finite() {
                return bad(field, format!("must be finite, got {value}"));
            }
            let max = f64::from(size) - 1.0;
            if !(0.0..=max).contains(&value) {
                return bad(
                    field,
                    format!("principal point must lie inside the image [0, {max}], got {value}"),
                );
            }
        }
        if let Some(b) = c.baseline_m {
            if !b.is_finite() {
                return bad("camera.baseline_m", format!("must be finite, got {b}"));
            }
            if b <= 0.0 {
                return bad(
                    "camera.baseline_m",
                    format!("must be positive (or null for monocular), got {b}"),
                );
            }
        }
        let tilt = self.mount.tilt_down_deg;
        if !tilt.is_finite() {
            return bad("mount.tilt_down_deg", format!("must be finite, got {tilt}"));
        }
        if tilt <= -90.0 || tilt >= 90.0 {
            return bad(
                "mount.tilt_down_deg",
                format!("must lie in (-90, 90) degrees, got {tilt}"),
            );
        }
        // The bottom image row must look below the horizon, or there are no intercepts.
        let a = tilt.to_radians();
        let t = (c.intrinsics().bottom_row_v() - c.cy) / c.fy;
        if !(a.sin() + t * a.cos() > 1e-9) {
            return bad(
                "mount.tilt_down_deg",
                format!(
                    "tilts the camera up so far ({tilt} deg) that the bottom image row does not see the ground"
                ),
            );
        }
        if let Some(m) = self.mount.lateral_offset_m {
            if !m.is_finite() {
                return bad("mount.lateral_offset_m", format!("must be finite, got {m}"));
            }
            if m.abs() >= 0.5 * self.field.robot_width_m {
                return bad(
                    "mount.lateral_offset_m",
                    format!(
                        "puts the camera outside the robot (|{m}| m >= half the robot width, {} m)",
                        0.5 * self.field.robot_width_m
                    ),
                );
            }
        }
        if self.field.robot_width_m >= self.field.row_spacing_m {
            return bad(
                "field.robot_width_m",
                format!(
                    "robot ({} m) must be narrower than the row spacing ({} m)",
                    self.field.robot_width_m, self.field.row_spacing_m
                ),
            );
        }
        Ok(())
    }

    /// Serialise to pretty JSON in the rig schema.
    pub fn to_json_pretty(&self) -> String {
        // Serialising plain numbers cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// What a rig field must hold.
#[derive(Clone, Copy)]
enum FieldKind {
    /// A non-negative integer that fits in `u32`.
    Count,
    /// A JSON number.
    Number,
    /// A JSON number or `null` (or absent).
    OptionalNumber,
}

/// One field of the rig schema: dotted name, key, kind.
type SchemaField = (&'static str, &'static str, FieldKind);

/// The rig schema: section, then its fields.
const RIG_SCHEMA: [(&str, &[SchemaField]); 3] = [
    (
        "camera",
        &[
            ("camera.width", "width", FieldKind::Count),
            ("camera.height", "height", FieldKind::Count),
            ("camera.fx", "fx", FieldKind::Number),
            ("camera.fy", "fy", FieldKind::Number),
            ("camera.cx", "cx", FieldKind::Number),
            ("camera.cy", "cy", FieldKind::Number),
            ("camera.baseline_m", "baseline_m", FieldKind::OptionalNumber),
        ],
    ),
    (
        "mount",
        &[
            ("mount.height_m", "height_m", FieldKind::Number),
            ("mount.tilt_down_deg", "tilt_down_deg", FieldKind::Number),
            (
                "mount.lateral_offset_m",
                "lateral_offset_m",
                FieldKind::OptionalNumber,
            ),
        ],
    ),
    (
        "field",
        &[
            ("field.row_spacing_m", "row_spacing_m", FieldKind::Number),
            ("field.robot_width_m", "robot_width_m", FieldKind::Number),
        ],
    ),
];

/// A short description of a JSON value's type, for error messages.
fn json_type(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// Check the document's shape against [`RIG_SCHEMA`], naming the first bad field.
fn check_schema(value: &serde_json::Value, context: &str) -> Result<(), RigError> {
    let invalid = |field: &'static str, reason: String| RigError::Invalid {
        context: context.to_string(),
        field,
        reason,
    };
    let unknown = |name: String, expected: String| RigError::Json {
        context: context.to_string(),
        message: format!("unknown field `{name}` (expected one of {expected})"),
    };
    let top = value.as_object().ok_or_else(|| RigError::Json {
        context: context.to_string(),
        message: format!("the rig must be a JSON object, got {}", json_type(value)),
    })?;
    let sections: Vec<&str> = RIG_SCHEMA.iter().map(|(s, _)| *s).collect();
    if let Some(extra) = top.keys().find(|k| !sections.contains(&k.as_str())) {
        return Err(unknown(extra.clone(), sections.join(", ")));
    }
    for (section, fields) in RIG_SCHEMA {
        let obj = match top.get(section) {
            None => {
                return Err(invalid(section, "is missing".to_string()));
            }
            Some(v) => v.as_object().ok_or_else(|| {
                invalid(section, format!("must be an object, got {}", json_type(v)))
            })?,
        };
        let keys: Vec<&str> = fields.iter().map(|(_, k, _)| *k).collect();
        if let Some(extra) = obj.keys().find(|k| !keys.contains(&k.as_str())) {
            return Err(unknown(format!("{section}.{extra}"), keys.join(", ")));
        }
        for (dotted, key, kind) in fields.iter().copied() {
            let v = obj.get(key);
            let ok = match (kind, v) {
                (FieldKind::OptionalNumber, None | Some(serde_json::Value::Null)) => true,
                (_, None) => return Err(invalid(dotted, "is missing".to_string())),
                (FieldKind::Count, Some(x)) => x.as_u64().is_some_and(|n| n <= u64::from(u32::MAX)),
                (FieldKind::Number | FieldKind::OptionalNumber, Some(x)) => x.is_number(),
            };
            if !ok {
                let got = v.map(|x| x.to_string()).unwrap_or_default();
                let want = match kind {
                    FieldKind::Count => "a whole number of pixels",
                    FieldKind::Number => "a number",
                    FieldKind::OptionalNumber => "a number or null",
                };
                return Err(invalid(dotted, format!("must be {want}, got {got}")));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEFAULT_JSON: &str = include_str!("../../../configs/rigs/default.json");

    /// Apply `edit` to the default rig's JSON document and return the load error's message.
    fn json_error(edit: impl FnOnce(&mut serde_json::Value)) -> String {
        let mut v: serde_json::Value = serde_json::from_str(DEFAULT_JSON).unwrap_or_default();
        edit(&mut v);
        match Rig::from_json_value(v, "test.json") {
            Ok(rig) => format!("accepted: {rig:?}"),
            Err(e) => e.to_string(),
        }
    }

    /// Apply `edit` to the default rig and return the validation message.
    fn invalid(edit: impl FnOnce(&mut Rig)) -> String {
        let mut rig = Rig::default_rig();
        edit(&mut rig);
        match rig.validate("test.json") {
            Ok(()) => "accepted".to_string(),
            Err(e) => e.to_string(),
        }
    }

    fn assert_names(message: &str, field: &str) {
        assert!(
            message.starts_with("test.json: ") && message.contains(&format!("`{field}`")),
            "message does not name `{field}`: {message}"
        );
    }

    #[test]
    fn shipped_default_json_is_the_default_rig() -> Result<(), RigError> {
        assert_eq!(
            Rig::from_json_str(DEFAULT_JSON, "default.json")?,
            Rig::default_rig()
        );
        let round = Rig::from_json_str(&Rig::default_rig().to_json_pretty(), "round trip")?;
        assert_eq!(round, Rig::default_rig());
        Ok(())
    }

    #[test]
    fn every_value_error_names_its_field() {
        use serde_json::json;
        type Edit = Box<dyn FnOnce(&mut Rig)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("camera.width", Box::new(|r| r.camera.width = 1)),
            ("camera.height", Box::new(|r| r.camera.height = 0)),
            ("camera.fx", Box::new(|r| r.camera.fx = -177.0)),
            ("camera.fx", Box::new(|r| r.camera.fx = f64::NAN)),
            ("camera.fy", Box::new(|r| r.camera.fy = 0.0)),
            ("camera.fy", Box::new(|r| r.camera.fy = f64::INFINITY)),
            ("camera.cx", Box::new(|r| r.camera.cx = 320.0)),
            ("camera.cx", Box::new(|r| r.camera.cx = f64::NAN)),
            ("camera.cy", Box::new(|r| r.camera.cy = -1.0)),
            (
                "camera.baseline_m",
                Box::new(|r| r.camera.baseline_m = Some(0.0)),
            ),
            (
                "camera.baseline_m",
                Box::new(|r| r.camera.baseline_m = Some(f64::NAN)),
            ),
            ("mount.height_m", Box::new(|r| r.mount.height_m = -0.35)),
            ("mount.height_m", Box::new(|r| r.mount.height_m = f64::NAN)),
            (
                "mount.lateral_offset_m",
                Box::new(|r| r.mount.lateral_offset_m = Some(0.16)),
            ),
            (
                "mount.lateral_offset_m",
                Box::new(|r| r.mount.lateral_offset_m = Some(f64::NAN)),
            ),
            (
                "mount.tilt_down_deg",
                Box::new(|r| r.mount.tilt_down_deg = 90.0),
            ),
            (
                "mount.tilt_down_deg",
                Box::new(|r| r.mount.tilt_down_deg = -95.0),
            ),
            (
                "mount.tilt_down_deg",
                Box::new(|r| r.mount.tilt_down_deg = f64::NAN),
            ),
            (
                "mount.tilt_down_deg",
                Box::new(|r| r.mount.tilt_down_deg = -40.0),
            ),
            (
                "field.row_spacing_m",
                Box::new(|r| r.field.row_spacing_m = 0.0),
            ),
            (
                "field.robot_width_m",
                Box::new(|r| r.field.robot_width_m = -0.1),
            ),
            (
                "field.robot_width_m",
                Box::new(|r| r.field.robot_width_m = 0.8),
            ),
        ];
        for (field, edit) in cases {
            assert_names(&invalid(edit), field);
        }
        // The same errors through JSON, e.g. a negative focal length or a wide robot.
        let msg = json_error(|v| v["camera"]["fx"] = json!(-1.0));
        assert_names(&msg, "camera.fx");
        assert!(msg.contains("positive") && msg.contains("-1"), "{msg}");
        let msg = json_error(|v| v["field"]["robot_width_m"] = json!(0.76));
        assert_names(&msg, "field.robot_width_m");
        assert!(msg.contains("narrower"), "{msg}");
        // A monocular rig (null or absent baseline) is valid.
        assert!(json_error(|v| v["camera"]["baseline_m"] = json!(null)).starts_with("accepted"));
        let msg = json_error(|v| {
            if let Some(c) = v["camera"].as_object_mut() {
                c.remove("baseline_m");
            }
        });
        assert!(msg.starts_with("accepted"), "{msg}");
    }

    #[test]
    fn every_schema_error_names_its_field() {
        use serde_json::json;
        let msg = json_error(|v| v["camera"]["fx"] = json!("177"));
        assert_names(&msg, "camera.fx");
        assert!(msg.contains("must be a number"), "{msg}");
        let msg = json_error(|v| v["camera"]["width"] = json!(320.5));
        assert_names(&msg, "camera.width");
        let msg = json_error(|v| v["camera"]["width"] = json!(-320));
        assert_names(&msg, "camera.width");
        let msg = json_error(|v| v["camera"]["baseline_m"] = json!("0.12"));
        assert_names(&msg, "camera.baseline_m");
        let msg = json_error(|v| {
            if let Some(m) = v["mount"].as_object_mut() {
                m.remove("height_m");
            }
        });
        assert_names(&msg, "mount.height_m");
        assert!(msg.contains("missing"), "{msg}");
        let msg = json_error(|v| {
            if let Some(m) = v.as_object_mut() {
                m.remove("field");
            }
        });
        assert_names(&msg, "field");
        let msg = json_error(|v| v["mount"] = json!(3));
        assert_names(&msg, "mount");
        let msg = json_error(|v| v["mount"]["roll_deg"] = json!(0.0));
        assert!(
            msg.contains("`mount.roll_deg`") && msg.starts_with("test.json"),
            "{msg}"
        );
        let msg = json_error(|v| v["lens"] = json!({}));
        assert!(msg.contains("`lens`"), "{msg}");
        let msg = json_error(|v| *v = json!([1, 2]));
        assert!(msg.contains("must be a JSON object"), "{msg}");
    }

    #[test]
    fn malformed_json_and_missing_file_name_the_source() {
        let msg = Rig::from_json_str("{\"camera\": ", "bad.json")
            .map(|_| ())
            .err()
            .map(|e| e.to_string());
        let msg = msg.unwrap_or_default();
        assert!(
            msg.starts_with("bad.json: invalid rig JSON") && msg.contains("line 1"),
            "{msg}"
        );
        let path = Path::new("/nonexistent/adacrop/rig.json");
        let err = Rig::from_json_file(path).map(|_| ()).err();
        let msg = err.as_ref().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            msg.starts_with("/nonexistent/adacrop/rig.json: cannot read"),
            "{msg}"
        );
        let cause = err
            .as_ref()
            .and_then(std::error::Error::source)
            .map(|c| c.to_string());
        assert!(cause.is_some_and(|c| !msg.contains(&c)), "{msg}");
    }

    /// The sideways mount offset is optional: a rig without it reads as 0 and writes the same
    /// JSON as before it existed; one with it round-trips.
    #[test]
    fn the_mount_offset_is_optional_and_round_trips() -> Result<(), RigError> {
        let rig = Rig::from_json_str(DEFAULT_JSON, "default.json")?;
        assert_eq!(rig.mount.lateral_offset_m, None);
        assert_eq!(rig.mount.lateral_offset(), 0.0);
        assert!(!rig.to_json_pretty().contains("lateral_offset_m"));
        let mut zed = rig;
        zed.mount.lateral_offset_m = Some(-0.06);
        let again = Rig::from_json_str(&zed.to_json_pretty(), "zed.json")?;
        assert_eq!(again, zed);
        Ok(())
    }
}
