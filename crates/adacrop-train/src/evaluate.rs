//! Evaluation and prediction with a trained checkpoint (`adacrop eval`, `adacrop predict`):
//! the checkpoint's encoder and camera are checked against the data, images are encoded, the
//! decoder's heatmaps decoded, and per image the keypoints, confidences, errors against labels
//! and the geometry crate's heading and lateral offset are reported. The `_timed` variants run
//! each image alone (batch 1, no feature cache) and time the encoder, the decoder and
//! codec + geometry separately ([`LatencySummary`]).

use std::path::Path;
use std::time::Instant;

use adacrop_data::{Dataset, Progress, Side, Split};
use adacrop_geometry::navigation::navigation_from_keypoints;
use adacrop_geometry::projection::Camera;
use adacrop_geometry::{KeypointTriple, Rig};
use adacrop_model::backend::default_device;
use adacrop_model::encoder::{Encoder, EncoderSpec, PATCH, build_encoder};
use adacrop_model::preprocess::preprocess_items;
use burn::module::Module;
use burn::tensor::{Tensor, TensorData};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::config::ImageSelection;
use crate::error::TrainError;
use crate::features::{FeatureTable, ImageRef, load_images, split_images};
use crate::metrics::{ErrorAccumulator, Metrics, Percentiles, l1_px, percentiles};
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

/// Wall-clock time of one image through the inference path at batch 1, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameLatency {
    /// Preprocessing (resize, ImageNet normalisation) and the frozen encoder, until its features
    /// are in host memory.
    pub encoder_ms: f64,
    /// The decoder's forward pass, until its heatmaps are in host memory.
    pub decoder_ms: f64,
    /// Heatmap decoding (the codec) and heading / lateral offset (the geometry crate).
    pub codec_geometry_ms: f64,
    /// The three together.
    pub total_ms: f64,
}

/// Per-frame latency percentiles of a timed prediction run, per part and in total
/// (milliseconds; [`FrameLatency`] says what each part covers).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencySummary {
    /// Timed frames (images).
    pub frames: usize,
    /// Images per encoder and decoder call: 1.
    pub batch: usize,
    /// Untimed frames run first (the first image), so one-time set-up is not counted.
    pub warmup_frames: usize,
    /// Preprocessing and encoder.
    pub encoder_ms: Percentiles,
    /// Decoder.
    pub decoder_ms: Percentiles,
    /// Codec and geometry.
    pub codec_geometry_ms: Percentiles,
    /// Whole frame.
    pub total_ms: Percentiles,
}

impl LatencySummary {
    /// Percentiles of `frames` (measured at batch 1 after `warmup_frames` untimed ones);
    /// `None` when empty or when a time is not finite.
    pub fn from_frames(frames: &[FrameLatency], warmup_frames: usize) -> Option<Self> {
        let part = |f: fn(&FrameLatency) -> f64| -> Option<Percentiles> {
            percentiles(&frames.iter().map(f).collect::<Vec<_>>())
        };
        Some(Self {
            frames: frames.len(),
            batch: 1,
            warmup_frames,
            encoder_ms: part(|f| f.encoder_ms)?,
            decoder_ms: part(|f| f.decoder_ms)?,
            codec_geometry_ms: part(|f| f.codec_geometry_ms)?,
            total_ms: part(|f| f.total_ms)?,
        })
    }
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

/// Heading (degrees) and lateral offset (metres) from `keypoints` of a `side` image with the
/// IMU roll `roll_deg` and `rig`; `None` when the geometry is degenerate.
pub fn navigation(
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

/// A dataset, the encoder that predicts it, and the images of one of its splits.
type PreparedSplit = (
    Dataset,
    Box<dyn adacrop_model::encoder::Encoder>,
    Vec<ImageRef>,
);

/// The dataset at `data_dir` (its camera checked against the checkpoint's), the encoder, and the
/// images of `split` that [`predict_split`] and [`predict_split_timed`] predict (never empty).
fn prepare_split(
    model: &TrainedModel,
    data_dir: &Path,
    split: Split,
    selection: ImageSelection,
    encoder_override: Option<&EncoderSpec>,
) -> Result<PreparedSplit, TrainError> {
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
    Ok((dataset, encoder, refs))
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
    let (dataset, encoder, refs) =
        prepare_split(model, data_dir, split, selection, encoder_override)?;
    let table =
        FeatureTable::from_cache(data_dir, &dataset, &refs, encoder.as_ref(), false, progress)?;
    let predicted = predict_table(model, &table, refs.len())?;
    Ok(refs
        .iter()
        .zip(predicted)
        .map(|(r, (keypoints, confidence))| {
            let frame = &dataset.frames[r.frame];
            let nav = navigation(
                &keypoints,
                frame.imu_roll_deg.unwrap_or(0.0),
                &dataset.rig,
                r.side,
            );
            split_prediction(&dataset, r, keypoints, confidence, nav)
        })
        .collect())
}

/// [`predict_split`] one image at a time, timed: each image of `split` is read, encoded
/// (batch 1, without the feature cache: features are computed in f32, where the cache stores
/// f16 by default, so keypoints can differ from [`predict_split`]'s in the last digits),
/// decoded, and its heading and offset computed, after one untimed warm-up image. Reading and
/// decoding the image files is not timed.
pub fn predict_split_timed(
    model: &TrainedModel,
    data_dir: &Path,
    split: Split,
    selection: ImageSelection,
    encoder_override: Option<&EncoderSpec>,
    progress: &dyn Progress,
) -> Result<(Vec<ImagePrediction>, LatencySummary), TrainError> {
    let (dataset, encoder, refs) =
        prepare_split(model, data_dir, split, selection, encoder_override)?;
    let images = load_images(&dataset, data_dir, &refs, progress)?;
    let image_refs: Vec<&RgbImage> = images.iter().collect();
    let navigate = |i: usize, keypoints: &KeypointTriple| match refs.get(i) {
        Some(r) => navigation(
            keypoints,
            dataset.frames[r.frame].imu_roll_deg.unwrap_or(0.0),
            &dataset.rig,
            r.side,
        ),
        None => (None, None),
    };
    let (timed, latency) =
        predict_timed(model, encoder.as_ref(), &image_refs, &navigate, progress)?;
    let predictions = refs
        .iter()
        .zip(timed)
        .map(|(r, t)| split_prediction(&dataset, r, t.keypoints, t.confidence, t.navigation))
        .collect();
    Ok((predictions, latency))
}

/// The prediction record of dataset image `r`.
fn split_prediction(
    dataset: &Dataset,
    r: &ImageRef,
    keypoints: KeypointTriple,
    confidence: [f64; 3],
    (heading_deg, lateral_offset_m): (Option<f64>, Option<f64>),
) -> ImagePrediction {
    let frame = &dataset.frames[r.frame];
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
}

/// Heading (degrees) and lateral offset (metres) of one image, `None` when unknown.
type Navigation = (Option<f64>, Option<f64>);

/// One image's timed prediction.
struct Timed {
    keypoints: KeypointTriple,
    confidence: [f64; 3],
    navigation: Navigation,
    latency: FrameLatency,
}

/// Milliseconds from `a` to `b`.
fn ms(a: Instant, b: Instant) -> f64 {
    b.duration_since(a).as_secs_f64() * 1e3
}

/// One image through the inference path at batch 1, each part timed ([`FrameLatency`]).
#[derive(Debug, Clone)]
pub struct FramePrediction {
    /// Predicted keypoints in the image's pixels.
    pub keypoints: KeypointTriple,
    /// Per keypoint (VP, left, right): the heatmap peak.
    pub confidence: [f64; 3],
    /// Heading (degrees) and lateral offset (metres), as `navigate` gave them.
    pub navigation: (Option<f64>, Option<f64>),
    /// The encoder's token grid of the image (`[D, h, w]`, flattened), when asked for.
    pub features: Option<Vec<f32>>,
    /// Time of each part.
    pub latency: FrameLatency,
}

/// Predict one image with `decoder` (in inference mode: `KeypointDecoder::valid`) on
/// `encoder`'s features, decode with `codec`, and ask `navigate` for its heading and offset;
/// each part timed. With `keep_features`, the encoder's output is returned too.
pub fn predict_frame(
    decoder: &adacrop_model::decoder::KeypointDecoder,
    codec: &adacrop_model::codec::HeatmapCodec,
    encoder: &dyn Encoder,
    image: &RgbImage,
    navigate: impl FnOnce(&KeypointTriple) -> Navigation,
    keep_features: bool,
    device: &burn::tensor::Device,
) -> Result<FramePrediction, TrainError> {
    let (ih, iw) = encoder.input_size();
    let shape = [1, encoder.dim(), ih / PATCH, iw / PATCH];
    let per: usize = shape.iter().product();
    let t0 = Instant::now();
    let x = preprocess_items(&[(image, false)], (ih, iw), device)?;
    let features = encoder.encode(x)?.into_data().try_into_vec_as::<f32>()?;
    if features.len() != per {
        return Err(TrainError::EncoderOutput {
            got: features.len(),
            images: 1,
            per_image: per,
        });
    }
    let t1 = Instant::now();
    let kept = keep_features.then(|| features.clone());
    let features = Tensor::from_data(TensorData::new(features, shape), device);
    let heatmaps = decoder
        .forward(features)
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()?;
    let t2 = Instant::now();
    let decoded = codec.decode(&heatmaps)?;
    let navigation = navigate(&decoded.keypoints);
    let t3 = Instant::now();
    Ok(FramePrediction {
        keypoints: decoded.keypoints,
        confidence: decoded.confidence.map(f64::from),
        navigation,
        features: kept,
        latency: FrameLatency {
            encoder_ms: ms(t0, t1),
            decoder_ms: ms(t1, t2),
            codec_geometry_ms: ms(t2, t3),
            total_ms: ms(t0, t3),
        },
    })
}

/// Predict `images` one at a time (batch 1), timing each part; `navigate(i, keypoints)` gives
/// image `i`'s heading and offset. The first image is run once untimed first (warm-up).
fn predict_timed(
    model: &TrainedModel,
    encoder: &dyn Encoder,
    images: &[&RgbImage],
    navigate: &dyn Fn(usize, &KeypointTriple) -> Navigation,
    progress: &dyn Progress,
) -> Result<(Vec<Timed>, LatencySummary), TrainError> {
    let device = default_device();
    let decoder = model.decoder.valid();
    let one = |i: usize, image: &RgbImage| -> Result<Timed, TrainError> {
        let p = predict_frame(
            &decoder,
            &model.codec,
            encoder,
            image,
            |k| navigate(i, k),
            false,
            &device,
        )?;
        Ok(Timed {
            keypoints: p.keypoints,
            confidence: p.confidence,
            navigation: p.navigation,
            latency: p.latency,
        })
    };
    let warmup = match images.first() {
        Some(first) => {
            one(0, first)?;
            1
        }
        None => 0,
    };
    progress.start(images.len() as u64, "predicting (batch 1, timed)");
    let mut out = Vec::with_capacity(images.len());
    for (i, image) in images.iter().enumerate() {
        out.push(one(i, image)?);
        progress.inc(1);
    }
    progress.finish();
    let frames: Vec<FrameLatency> = out.iter().map(|t| t.latency).collect();
    let summary = LatencySummary::from_frames(&frames, warmup).ok_or(TrainError::NonFinite {
        what: "frame latency (or no image)",
    })?;
    Ok((out, summary))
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
    let (encoder, images) = prepare_files(model, paths, rig, encoder_override)?;
    let image_refs: Vec<&RgbImage> = images.iter().collect();
    let predicted = predict_images(model, encoder.as_ref(), &image_refs, progress)?;
    Ok(paths
        .iter()
        .zip(predicted)
        .map(|(path, (keypoints, confidence))| {
            let nav = match rig {
                Some(rig) => navigation(&keypoints, 0.0, rig, Side::Left),
                None => (None, None),
            };
            file_prediction(path, keypoints, confidence, nav)
        })
        .collect())
}

/// [`predict_files`] one image at a time, timed, as [`predict_split_timed`] does.
pub fn predict_files_timed(
    model: &TrainedModel,
    paths: &[&Path],
    rig: Option<&Rig>,
    encoder_override: Option<&EncoderSpec>,
    progress: &dyn Progress,
) -> Result<(Vec<ImagePrediction>, LatencySummary), TrainError> {
    let (encoder, images) = prepare_files(model, paths, rig, encoder_override)?;
    let image_refs: Vec<&RgbImage> = images.iter().collect();
    let navigate = |_: usize, keypoints: &KeypointTriple| match rig {
        Some(rig) => navigation(keypoints, 0.0, rig, Side::Left),
        None => (None, None),
    };
    let (timed, latency) =
        predict_timed(model, encoder.as_ref(), &image_refs, &navigate, progress)?;
    let predictions = paths
        .iter()
        .zip(timed)
        .map(|(path, t)| file_prediction(path, t.keypoints, t.confidence, t.navigation))
        .collect();
    Ok((predictions, latency))
}

/// The checked encoder and the decoded image files (each of the training camera's size).
fn prepare_files(
    model: &TrainedModel,
    paths: &[&Path],
    rig: Option<&Rig>,
    encoder_override: Option<&EncoderSpec>,
) -> Result<(Box<dyn Encoder>, Vec<RgbImage>), TrainError> {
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
    Ok((encoder, images))
}

/// The prediction record of a loose image file.
fn file_prediction(
    path: &Path,
    keypoints: KeypointTriple,
    confidence: [f64; 3],
    (heading_deg, lateral_offset_m): (Option<f64>, Option<f64>),
) -> ImagePrediction {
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
}
