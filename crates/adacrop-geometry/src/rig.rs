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
    #[error("{path}: cannot read rig file: {source}")]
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

/// How the camera sits on the robot: on the robot centre line, optical centre at `height_m` above
/// the ground, optical axis tilted down by `tilt_down_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// Height of the left camera's optical centre above the ground, metres.
    pub height_m: f64,
    /// Downward tilt of the optical axis from horizontal, degrees, in (-90, 90).
    pub tilt_down_deg: f64,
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
            },
            field: Field {
                row_spacing_m: 0.76,
                robot_width_m: 0.32,
            },
        }
    }

    /// Parse and validate a rig from JSON text; `context` names the source in error messages.
    pub fn from_json_str(text: &str, context: &str) -> Result<Self, RigError> {
        let rig: Rig = serde_json::from_str(text).map_err(|e| RigError::Json {
            context: context.to_string(),
            message: e.to_string(),
        })?;
        rig.validate(context)?;
        Ok(rig)
    }

    /// Parse and validate a rig from a serde_json value (e.g. embedded in a dataset file).
    pub fn from_json_value(value: serde_json::Value, context: &str) -> Result<Self, RigError> {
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
