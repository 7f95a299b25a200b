//! The target's adapt split and the labelled evaluation split, encoded once with the source
//! checkpoint's frozen encoder, and batched prediction over their feature rows.

use std::path::Path;

use adacrop_data::{Dataset, Progress, Side, Split};
use adacrop_geometry::KeypointTriple;
use adacrop_model::backend::default_device;
use adacrop_model::codec::{DecodedKeypoints, HeatmapCodec};
use adacrop_model::decoder::KeypointDecoder;
use adacrop_model::encoder::build_encoder;
use burn::module::Module;
use burn::tensor::Device;

use super::stage2::TargetPair;
use crate::config::ImageSelection;
use crate::error::TrainError;
use crate::features::{FeatureTable, ImageRef, load_images, split_images};
use crate::model::TrainedModel;
use crate::source::INFERENCE_BATCH;

/// The adapt split of a target, encoded.
pub struct PreparedTarget {
    /// The dataset (its rig defines the prior).
    pub dataset: Dataset,
    /// The pairs.
    pub pairs: Vec<TargetPair>,
    /// Features of every image (rows as in `pairs`), plain and flipped.
    pub table: FeatureTable,
    /// True labels per row: only filled for `oracle` or label diagnostics, else all `None`.
    pub truth: Vec<Option<KeypointTriple>>,
    /// Whether the target is stereo (stereo rig and right images).
    pub stereo: bool,
}

/// A labelled evaluation split, encoded.
pub struct PreparedEval {
    /// The labelled left images of `val`.
    pub refs: Vec<ImageRef>,
    /// Their features.
    pub table: FeatureTable,
}

/// Load the target's `adapt` split and encode it with the source checkpoint's encoder. The
/// target's camera must be the checkpoint's. Labels are read only when `read_labels`.
pub fn prepare_target(
    model: &TrainedModel,
    dir: &Path,
    read_labels: bool,
    progress: &dyn Progress,
) -> Result<PreparedTarget, TrainError> {
    let dataset = Dataset::load(dir)?;
    model.check_camera(
        &dataset.rig.camera.intrinsics(),
        &format!("target {}", dir.display()),
    )?;
    let mut refs = Vec::new();
    let mut pairs = Vec::new();
    let mut truth = Vec::new();
    let stereo_rig = dataset.rig.camera.is_stereo();
    for (index, frame) in dataset.split_frames(Split::Adapt) {
        let left = refs.len();
        refs.push(ImageRef {
            frame: index,
            side: Side::Left,
            path: frame.left.clone(),
            keypoints: None,
        });
        truth.push(
            read_labels
                .then(|| frame.keypoints.map(|k| k.left))
                .flatten(),
        );
        let right = match (&frame.right, stereo_rig) {
            (Some(path), true) => {
                refs.push(ImageRef {
                    frame: index,
                    side: Side::Right,
                    path: path.clone(),
                    keypoints: None,
                });
                truth.push(
                    read_labels
                        .then(|| frame.keypoints.and_then(|k| k.right))
                        .flatten(),
                );
                Some(left + 1)
            }
            _ => None,
        };
        pairs.push(TargetPair {
            frame: index,
            left,
            right,
            roll: frame.imu_roll_deg.unwrap_or(0.0).to_radians(),
        });
    }
    if pairs.is_empty() {
        return Err(TrainError::EmptySplit {
            data: dir.display().to_string(),
            split: Split::Adapt,
            lacks: "frame",
        });
    }
    let stereo = pairs.iter().any(|p| p.right.is_some());
    let table = encode_images(model, &dataset, dir, &refs, true, progress)?;
    Ok(PreparedTarget {
        dataset,
        pairs,
        table,
        truth,
        stereo,
    })
}

/// Load and encode the labelled left images of `dir`'s `val` split.
pub fn prepare_eval(
    model: &TrainedModel,
    dir: &Path,
    progress: &dyn Progress,
) -> Result<PreparedEval, TrainError> {
    let dataset = Dataset::load(dir)?;
    model.check_camera(
        &dataset.rig.camera.intrinsics(),
        &format!("--eval {}", dir.display()),
    )?;
    let refs = split_images(&dataset, Split::Val, ImageSelection::Left, true);
    if refs.is_empty() {
        return Err(TrainError::EmptySplit {
            data: format!("--eval {}", dir.display()),
            split: Split::Val,
            lacks: "labelled image",
        });
    }
    let table = encode_images(model, &dataset, dir, &refs, false, progress)?;
    Ok(PreparedEval { refs, table })
}

/// The images `refs` of `dataset` (in `dir`) encoded with the checkpoint's own encoder (plain,
/// and mirrored too when `flipped`).
fn encode_images(
    model: &TrainedModel,
    dataset: &Dataset,
    dir: &Path,
    refs: &[ImageRef],
    flipped: bool,
    progress: &dyn Progress,
) -> Result<FeatureTable, TrainError> {
    let infer = default_device();
    let encoder = build_encoder(&model.meta.encoder_spec, &infer)?;
    model.check_encoder(&encoder.id())?;
    let images = load_images(dataset, dir, refs, progress)?;
    let image_refs: Vec<&image::RgbImage> = images.iter().collect();
    FeatureTable::encode(
        encoder.as_ref(),
        &image_refs,
        flipped,
        INFERENCE_BATCH,
        &infer,
        progress,
    )
}

/// Decoded predictions of every row `0..rows` of `table`.
pub fn predict_rows(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    table: &FeatureTable,
    rows: usize,
    device: &Device,
) -> Result<Vec<DecodedKeypoints>, TrainError> {
    let items: Vec<(usize, bool)> = (0..rows).map(|i| (i, false)).collect();
    predict_items(decoder, codec, table, &items, device)
}

/// Decoded predictions of the feature rows `items` (`(row, flipped)`), in order.
pub(super) fn predict_items(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    table: &FeatureTable,
    items: &[(usize, bool)],
    device: &Device,
) -> Result<Vec<DecodedKeypoints>, TrainError> {
    let model = decoder.valid();
    let mut out = Vec::with_capacity(items.len());
    for chunk in items.chunks(INFERENCE_BATCH) {
        out.extend(codec.decode_batch(model.forward(table.batch(chunk, device)?))?);
    }
    Ok(out)
}
