//! Evaluation and prediction with a trained checkpoint (`adacrop eval`, `adacrop predict`):
//! the checkpoint's encoder and camera are checked against the data, images are encoded, the
//! decoder's heatmaps decoded, and per image the keypoints, confidences, errors against labels
//! and the geometry crate's heading and lateral offset are reported.

use std::path::Path;

use adacrop_data::{Dataset, Progress, Side, Split};
use adacrop_geometry::navigation::navigation_from_keypoints;
use adacrop_geometry::projection::Camera;
use adacrop_geometry::{KeypointTriple, Rig};
use adacrop_model::backend::default_device;
use adacrop_model::encoder::{EncoderSpec, build_encoder};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::config::ImageSelection;
use crate::error::TrainError;
use crate::features::{FeatureTable, ImageRef, split_images};
use crate::metrics::{ErrorAccumulator, Metrics, l1_px};
use crate::model::TrainedModel;
use crate::source::INFERENCE_BATCH;

/// The prediction for one image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImagePrediction {
    /// Frame id (dataset), or the file name (loose images).
    pub frame_id: String,
    /// `left` or `right`.
    pub side: String,
    /// Image path (relative to the dataset folder, or as given).
    pub image: String,
    /// Predicted keypoints in the image's pixels (intercepts on the bottom row).
    pub keypoints: KeypointTriple,
    /// Per keypoint (VP, left, right): the heatmap peak (targets peak at 1).
    pub confidence: [f64; 3],
    /// The label, when the image has one.
    pub label: Option<KeypointTriple>,
    /// L1 error per keypoint against the label, pixels.
    pub l1_px: Option<[f64; 3]>,
    /// Heading from the predicted keypoints and the IMU roll, degrees (+ = yawed right);
    /// `None` when the geometry is degenerate or no rig is known.
    pub heading_deg: Option<f64>,
    /// Lateral offset from the corridor centre, metres (+ = right).
    pub lateral_offset_m: Option<f64>,
}

/// Evaluation result of a split.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// Metrics over the labelled images.
    pub metrics: Metrics,
    /// Every evaluated image.
    pub predictions: Vec<ImagePrediction>,
}

/// Build the checkpoint's encoder (or `encoder_override`, which must have the same id).
fn checked_encoder(
    model: &TrainedModel,
    encoder_override: Option<&EncoderSpec>,
) -> Result<Box<dyn adacrop_model::encoder::Encoder>, TrainError> {
    let spec = encoder_override.unwrap_or(&model.meta.encoder_spec);
    let encoder = build_encoder(spec, &default_device())?;
    model.check_encoder(&encoder.id())?;
    Ok(encoder)
}

fn predict_images(
    model: &TrainedModel,
    encoder: &dyn adacrop_model::encoder::Encoder,
    images: &[&RgbImage],
    progress: &dyn Progress,
) -> Result<Vec<(KeypointTriple, [f64; 3])>, TrainError> {
    let table = FeatureTable::encode(
        encoder,
        images,
        false,
        INFERENCE_BATCH,
        &default_device(),
        progress,
    )?;
    predict_table(model, &table, images.len())
}

fn predict_table(
    model: &TrainedModel,
    table: &FeatureTable,
    count: usize,
) -> Result<Vec<(KeypointTriple, [f64; 3])>, TrainError> {
    let device = default_device();
    let items: Vec<(usize, bool)> = (0..count).map(|i| (i, false)).collect();
    let mut out = Vec::with_capacity(count);
    for chunk in items.chunks(INFERENCE_BATCH) {
        for d in model.predict(table.batch(chunk, &device)?)? {
            out.push((d.keypoints, d.confidence.map(f64::from)));
        }
    }
    Ok(out)
}

fn navigation(
    keypoints: &KeypointTriple,
    roll_deg: f64,
    rig: &Rig,
    side: Side,
) -> (Option<f64>, Option<f64>) {
    let camera = match side {
        Side::Left => Camera::Left,
        Side::Right => Camera::Right,
    };
    match navigation_from_keypoints(keypoints, roll_deg.to_radians(), rig, camera) {
        Ok(n) if n.heading.is_finite() && n.lateral_offset_m.is_finite() => {
            (Some(n.heading.to_degrees()), Some(n.lateral_offset_m))
        }
        _ => (None, None),
    }
}

/// Predict every image of `split` (left images, and right images when `selection` says so).
/// The dataset's camera must be the checkpoint's. Heading and offset use the dataset's rig and
/// each frame's IMU roll (0 when unknown).
pub fn predict_split(
    model: &TrainedModel,
    data_dir: &Path,
    split: Split,
    selection: ImageSelection,
    encoder_override: Option<&EncoderSpec>,
    progress: &dyn Progress,
) -> Result<Vec<ImagePrediction>, TrainError> {
    let dataset = Dataset::load(data_dir)?;
    model.check_camera(
        &dataset.rig.camera.intrinsics(),
        &format!("dataset {}", data_dir.display()),
    )?;
    let encoder = checked_encoder(model, encoder_override)?;
    let refs: Vec<ImageRef> = split_images(&dataset, split, selection, false);
    if refs.is_empty() {
        return Err(TrainError::EmptySplit {
            data: data_dir.display().to_string(),
            split,
            lacks: "image",
        });
    }
    let table =
        FeatureTable::from_cache(data_dir, &dataset, &refs, encoder.as_ref(), false, progress)?;
    let predicted = predict_table(model, &table, refs.len())?;
    Ok(refs
        .iter()
        .zip(predicted)
        .map(|(r, (keypoints, confidence))| {
            let frame = &dataset.frames[r.frame];
            let (heading_deg, lateral_offset_m) = navigation(
                &keypoints,
                frame.imu_roll_deg.unwrap_or(0.0),
                &dataset.rig,
                r.side,
            );
            let l1 = r.keypoints.map(|t| {
                let (p, t) = (keypoints.to_array(), t.to_array());
                [l1_px(p[0], t[0]), l1_px(p[1], t[1]), l1_px(p[2], t[2])]
            });
            ImagePrediction {
                frame_id: frame.id.clone(),
                side: r.side.to_string(),
                image: r.path.clone(),
                keypoints,
                confidence,
                label: r.keypoints,
                l1_px: l1,
                heading_deg,
                lateral_offset_m,
            }
        })
        .collect())
}

/// Evaluate the labelled left images of `split`: metrics plus per-image predictions.
pub fn evaluate_split(
    model: &TrainedModel,
    data_dir: &Path,
    split: Split,
    encoder_override: Option<&EncoderSpec>,
    progress: &dyn Progress,
) -> Result<Evaluation, TrainError> {
    let predictions: Vec<ImagePrediction> = predict_split(
        model,
        data_dir,
        split,
        ImageSelection::Left,
        encoder_override,
        progress,
    )?
    .into_iter()
    .filter(|p| p.label.is_some())
    .collect();
    let mut acc = ErrorAccumulator::new();
    for p in &predictions {
        if let Some(label) = &p.label {
            acc.push(&p.keypoints, label)?;
        }
    }
    let metrics = acc.summary().map_err(|_| TrainError::EmptySplit {
        data: data_dir.display().to_string(),
        split,
        lacks: "labelled image to evaluate",
    })?;
    Ok(Evaluation {
        metrics,
        predictions,
    })
}

/// Predict loose image files. Their size must be the training camera's; heading and offset are
/// computed when `rig` is given (its camera must match too), with roll 0.
pub fn predict_files(
    model: &TrainedModel,
    paths: &[&Path],
    rig: Option<&Rig>,
    encoder_override: Option<&EncoderSpec>,
    progress: &dyn Progress,
) -> Result<Vec<ImagePrediction>, TrainError> {
    if let Some(rig) = rig {
        model.check_camera(&rig.camera.intrinsics(), "--rig")?;
    }
    let encoder = checked_encoder(model, encoder_override)?;
    let mut images = Vec::with_capacity(paths.len());
    for path in paths {
        let image = adacrop_data::read_rgb(path)?;
        let (w, h) = image.dimensions();
        let (tw, th) = (model.meta.camera.width, model.meta.camera.height);
        if (w, h) != (tw, th) {
            return Err(TrainError::ImageSize {
                path: path.to_path_buf(),
                width: w,
                height: h,
                expected_width: tw,
                expected_height: th,
            });
        }
        images.push(image);
    }
    let image_refs: Vec<&RgbImage> = images.iter().collect();
    let predicted = predict_images(model, encoder.as_ref(), &image_refs, progress)?;
    Ok(paths
        .iter()
        .zip(predicted)
        .map(|(path, (keypoints, confidence))| {
            let (heading_deg, lateral_offset_m) = match rig {
                Some(rig) => navigation(&keypoints, 0.0, rig, Side::Left),
                None => (None, None),
            };
            ImagePrediction {
                frame_id: path
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                side: Side::Left.to_string(),
                image: path.display().to_string(),
                keypoints,
                confidence,
                label: None,
                l1_px: None,
                heading_deg,
                lateral_offset_m,
            }
        })
        .collect())
}
