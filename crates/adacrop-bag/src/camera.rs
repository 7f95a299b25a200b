//! The rig of an imported dataset: the stereo camera from the bag's `camera_info` (the
//! rectified camera `P`; raw streams are rectified to it on import, [`crate::rectify`]) or from
//! the rig parts file, plus the parts a bag cannot know (mount, field).
//!
//! A rig parts file is a JSON object with `mount` and `field` (as in the rig schema,
//! `configs/rigs/*.json`) and optionally `camera`; when `camera` is given it is used and the
//! bag's camera_info is not read. With `--resize` the written rig is [`resized_rig`] of it.

use std::path::{Path, PathBuf};

use adacrop_geometry::{Rig, StereoCamera};
use serde_json::{Map, Value};

use crate::error::BagError;
use crate::messages::CameraInfo;

/// The parts of a rig that a bag cannot know, read from a JSON file.
#[derive(Debug, Clone, PartialEq)]
pub struct RigParts {
    path: PathBuf,
    parts: Map<String, Value>,
}

impl RigParts {
    /// Read a rig parts file: an object with `mount`, `field` and optionally `camera`.
    pub fn from_file(path: &Path) -> Result<Self, BagError> {
        let text = std::fs::read_to_string(path).map_err(|source| BagError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json_str(&text, path)
    }

    /// Parse rig parts; `path` names them in messages.
    pub fn from_json_str(text: &str, path: &Path) -> Result<Self, BagError> {
        let bad = |message: String| BagError::RigParts {
            path: path.to_path_buf(),
            message,
        };
        let value: Value =
            serde_json::from_str(text).map_err(|e| bad(format!("invalid JSON: {e}")))?;
        let Value::Object(parts) = value else {
            return Err(bad(
                "must be a JSON object with `mount`, `field` and optionally `camera`".into(),
            ));
        };
        if let Some(k) = parts
            .keys()
            .find(|k| !["camera", "mount", "field"].contains(&k.as_str()))
        {
            return Err(bad(format!(
                "unknown part `{k}` (expected mount, field and optionally camera)"
            )));
        }
        for required in ["mount", "field"] {
            if !parts.contains_key(required) {
                return Err(bad(format!("`{required}` is missing")));
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            parts,
        })
    }

    /// Whether the parts carry the camera.
    pub fn has_camera(&self) -> bool {
        self.parts.contains_key("camera")
    }

    /// The full rig, with `camera` unless the parts carry one; validated (errors name the
    /// field, e.g. `mount.height_m`).
    pub fn rig(&self, camera: Option<&StereoCamera>) -> Result<Rig, BagError> {
        let mut doc = self.parts.clone();
        if !self.has_camera() {
            let camera = camera.ok_or_else(|| BagError::RigParts {
                path: self.path.clone(),
                message: "`camera` is missing and the bag has no camera_info".into(),
            })?;
            let value = serde_json::to_value(camera).map_err(|e| BagError::RigParts {
                path: self.path.clone(),
                message: e.to_string(),
            })?;
            doc.insert("camera".into(), value);
        }
        Ok(Rig::from_json_value(
            Value::Object(doc),
            &self.path.display().to_string(),
        )?)
    }
}

/// The rectified stereo camera a pair of camera_info messages describes: `fx, fy, cx, cy` from
/// the left `P`, baseline `(P_left[3] - P_right[3]) / fx` (ROS puts `-fx * B` in the right
/// camera's `P[3]` and 0 in the left's). This is the camera of the images as written: raw
/// streams (non-zero `D`) are rectified to `P` on import
/// ([`crate::rectify::stereo_rectification`], which checks their distortion).
pub fn stereo_camera(
    left: (&str, &CameraInfo),
    right: (&str, &CameraInfo),
) -> Result<StereoCamera, BagError> {
    for (topic, info) in [left, right] {
        check_camera_info(topic, info)?;
    }
    let (lt, l) = left;
    let (rt, r) = right;
    if (l.width, l.height) != (r.width, r.height) {
        return Err(BagError::CameraInfo {
            topic: rt.to_string(),
            problem: format!(
                "right camera is {}x{}, left ({lt}) {}x{}: a rectified pair has one size",
                r.width, r.height, l.width, l.height
            ),
        });
    }
    let intrinsics = |p: &[f64; 12]| [p[0], p[5], p[2], p[6]];
    let (li, ri) = (intrinsics(&l.p), intrinsics(&r.p));
    let tol = 1e-6 * li[0].abs().max(1.0);
    if li.iter().zip(&ri).any(|(a, b)| (a - b).abs() > tol) {
        return Err(BagError::CameraInfo {
            topic: rt.to_string(),
            problem: format!(
                "P gives fx fy cx cy {ri:?}, the left camera ({lt}) {li:?}: a rectified pair shares them"
            ),
        });
    }
    let fx = li[0];
    let baseline = (l.p[3] - r.p[3]) / fx;
    if !(baseline > 0.0) || !baseline.is_finite() {
        return Err(BagError::CameraInfo {
            topic: rt.to_string(),
            problem: format!(
                "baseline (P_left[3] - P_right[3]) / fx = ({} - {}) / {fx} = {baseline} m; the right \
                 camera must sit to the right of the left one (are --left and --right swapped?)",
                l.p[3], r.p[3]
            ),
        });
    }
    Ok(StereoCamera {
        width: l.width,
        height: l.height,
        fx: li[0],
        fy: li[1],
        cx: li[2],
        cy: li[3],
        baseline_m: Some(baseline),
    })
}

/// The rig of the bag's images resized to `size` (`(width, height)`, both > 0): the camera is
/// scaled with the images, `fx' = fx * W'/W`, `fy' = fy * H'/H`, and the principal point in the
/// pixel-centre convention (pixel `i` is centred at `i` and spans `[i - 0.5, i + 0.5]`, so the
/// image edges `-0.5` and `W - 0.5` map to `-0.5` and `W' - 0.5`):
/// `cx' = (cx + 0.5) * W'/W - 0.5`, `cy' = (cy + 0.5) * H'/H - 0.5`. The baseline, mount and
/// field are unchanged. A point the camera projects to `(u, v)` in the bag's image is at
/// `((u + 0.5) * W'/W - 0.5, (v + 0.5) * H'/H - 0.5)` in the resized one, which is where
/// `import` resamples it ([`adacrop_data::Resize`], the same map).
pub fn resized_rig(rig: &Rig, size: (u32, u32)) -> Result<Rig, BagError> {
    let from = (rig.camera.width, rig.camera.height);
    let resize = adacrop_data::Resize::new(from, size).map_err(|e| BagError::Option {
        option: "--resize",
        message: e.to_string(),
    })?;
    Ok(resize.rig(rig))
}

fn check_camera_info(topic: &str, info: &CameraInfo) -> Result<(), BagError> {
    let bad = |problem: String| BagError::CameraInfo {
        topic: topic.to_string(),
        problem,
    };
    if info.width == 0 || info.height == 0 {
        return Err(bad(format!("image size is {}x{}", info.width, info.height)));
    }
    if info.p[0] <= 0.0 || info.p[5] <= 0.0 || !info.p.iter().all(|v| v.is_finite()) {
        return Err(bad(format!(
            "projection P = {:?} has no positive focal length (an uncalibrated camera?)",
            info.p
        )));
    }
    if info.binning_x > 1 || info.binning_y > 1 {
        return Err(bad(format!(
            "binning {}x{} is not supported",
            info.binning_x, info.binning_y
        )));
    }
    let roi = &info.roi;
    let full = roi.width == 0 && roi.height == 0
        || (roi.x_offset, roi.y_offset, roi.width, roi.height) == (0, 0, info.width, info.height);
    if !full {
        return Err(bad(format!(
            "region of interest {}x{} at ({}, {}) is not supported",
            roi.width, roi.height, roi.x_offset, roi.y_offset
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(tx: f64, d: Vec<f64>) -> CameraInfo {
        CameraInfo {
            width: 320,
            height: 224,
            distortion_model: "plumb_bob".into(),
            d,
            p: [
                177.0, 0.0, 160.0, tx, 0.0, 177.0, 112.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..CameraInfo::default()
        }
    }

    #[test]
    fn rectified_pair_gives_the_default_camera() -> Result<(), BagError> {
        let cam = stereo_camera(
            ("l", &info(0.0, vec![0.0; 5])),
            ("r", &info(-21.24, vec![])),
        )?;
        assert_eq!(cam.width, 320);
        assert!((cam.baseline_m.unwrap_or(0.0) - 0.12).abs() < 1e-12);
        let rig = RigParts::from_json_str(
            r#"{"mount": {"height_m": 0.35, "tilt_down_deg": 5.0},
                "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}"#,
            Path::new("parts.json"),
        )?
        .rig(Some(&cam))?;
        let mut want = Rig::default_rig();
        want.camera.baseline_m = cam.baseline_m;
        assert_eq!(rig, want);
        Ok(())
    }

    #[test]
    fn distorted_streams_give_p_and_swapped_and_mismatched_are_refused() {
        let msg =
            |r: Result<StereoCamera, BagError>| r.err().map(|e| e.to_string()).unwrap_or_default();
        // A raw stream's camera is its P (the images are rectified to it on import).
        let raw = stereo_camera(
            ("l", &info(0.0, vec![0.1, 0.0, 0.0, 0.0, 0.0])),
            ("r", &info(-21.24, vec![-0.1, 0.02, 0.0, 0.0, 0.0])),
        );
        assert_eq!(raw.ok().map(|c| (c.fx, c.cx)), Some((177.0, 160.0)));
        let m = msg(stereo_camera(
            ("l", &info(-21.24, vec![])),
            ("r", &info(0.0, vec![])),
        ));
        assert!(m.contains("swapped"), "{m}");
        let mut wide = info(-21.24, vec![]);
        wide.width = 640;
        let m = msg(stereo_camera(("l", &info(0.0, vec![])), ("r", &wide)));
        assert!(m.contains("one size"), "{m}");
    }

    #[test]
    fn resized_rig_scales_focal_lengths_and_the_principal_point_about_pixel_centres()
    -> Result<(), BagError> {
        let rig = Rig::default_rig();
        let half = resized_rig(&rig, (160, 112))?;
        let c = &half.camera;
        assert_eq!((c.width, c.height), (160, 112));
        assert!((c.fx - rig.camera.fx * 0.5).abs() < 1e-12);
        assert!((c.fy - rig.camera.fy * 0.5).abs() < 1e-12);
        assert!((c.cx - ((rig.camera.cx + 0.5) * 0.5 - 0.5)).abs() < 1e-12);
        assert!((c.cy - ((rig.camera.cy + 0.5) * 0.5 - 0.5)).abs() < 1e-12);
        assert_eq!(c.baseline_m, rig.camera.baseline_m);
        assert_eq!((half.mount, half.field), (rig.mount, rig.field));
        // Anisotropic: each axis by its own ratio.
        let wide = resized_rig(&rig, (640, 112))?;
        assert!((wide.camera.fx - rig.camera.fx * 2.0).abs() < 1e-12);
        assert!((wide.camera.fy - rig.camera.fy * 0.5).abs() < 1e-12);
        assert!((wide.camera.cx - ((rig.camera.cx + 0.5) * 2.0 - 0.5)).abs() < 1e-12);
        // The same size is the same rig; a zero size is refused.
        assert_eq!(resized_rig(&rig, (320, 224))?, rig);
        assert!(resized_rig(&rig, (0, 10)).is_err());
        Ok(())
    }

    #[test]
    fn rig_parts_errors_name_the_part() {
        let p = Path::new("parts.json");
        let e = |t: &str| {
            RigParts::from_json_str(t, p)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default()
        };
        assert!(e(r#"{"mount": {}}"#).contains("`field` is missing"));
        assert!(e(r#"{"mount": {}, "field": {}, "lens": 1}"#).contains("unknown part `lens`"));
        assert!(e("[1]").contains("JSON object"));
        let parts = RigParts::from_json_str(
            r#"{"mount": {"height_m": -1, "tilt_down_deg": 5.0},
                "field": {"row_spacing_m": 0.76, "robot_width_m": 0.32}}"#,
            p,
        );
        let err = parts.and_then(|p| p.rig(Some(&Rig::default_rig().camera)));
        let m = err.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            m.contains("parts.json") && m.contains("mount.height_m"),
            "{m}"
        );
    }
}
