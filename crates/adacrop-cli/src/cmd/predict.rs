//! `adacrop predict`: keypoints, confidences, heading and lateral offset per image of a dataset
//! split or of loose image files, as JSON (written atomically) plus overlay PNGs; with
//! `--latency`, per-frame latency at batch 1 (encoder, decoder, codec + geometry: p50 / p99 /
//! max); with `--mcap`, the left images' predictions as an MCAP file for Foxglove
//! ([`adacrop_bag::foxglove`]).

use std::path::{Path, PathBuf};

use adacrop_geometry::Rig;
use adacrop_model::backend::default_device;
use adacrop_plot::draw::{BACKGROUND, Style, draw_triple, hstack, pad};
use adacrop_train::config::ImageSelection;
use adacrop_train::evaluate::{
    ImagePrediction, LatencySummary, predict_files, predict_files_timed, predict_split,
    predict_split_timed,
};
use adacrop_train::metrics::Percentiles;
use adacrop_train::model::TrainedModel;
use anyhow::Context;
use serde::Serialize;

use crate::cmd::args::{EncoderOverride, SplitChoice};
use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["data", "images"])))]
pub struct Args {
    /// Run folder (its checkpoint/) or checkpoint folder.
    #[arg(long, value_name = "RUN")]
    pub checkpoint: PathBuf,
    /// Dataset folder (predicts the left and right images of --split).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Split of --data.
    #[arg(long, value_enum, default_value = "val", requires = "data")]
    pub split: SplitChoice,
    /// Image files (the training camera's size).
    #[arg(long, value_name = "PNG", num_args = 1..)]
    pub images: Vec<PathBuf>,
    /// Rig of --images, for heading and lateral offset (its camera must be the checkpoint's).
    #[arg(long, value_name = "FILE", conflicts_with = "data")]
    pub rig: Option<PathBuf>,
    /// Output folder: predictions.json and overlays/.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Measure per-frame latency: run each image alone (batch 1, features computed fresh instead
    /// of read from the feature cache, after one untimed warm-up image), time the encoder
    /// (with preprocessing), the decoder and codec + geometry, and report p50 / p99 / max of
    /// each and of the total (printed, and as `latency` in predictions.json).
    #[arg(long)]
    pub latency: bool,
    /// Also write the left images' predictions (frames in dataset order) as an MCAP file for
    /// Foxglove: `foxglove.ImageAnnotations` on /adacrop/annotations (keypoints and row lines)
    /// and `adacrop.RowEstimate` on /adacrop/rows, at each frame's `stamp_ns`. When a predicted
    /// frame has no `stamp_ns`, every frame gets the synthetic time index x 100 ms (said on
    /// stderr).
    #[arg(long, value_name = "OUT.mcap", requires = "data")]
    pub mcap: Option<PathBuf>,
    /// Encoder override (must equal the checkpoint's encoder).
    #[command(flatten)]
    pub encoder: EncoderOverride,
}

#[derive(Debug, Serialize)]
struct PredictJson<'a> {
    format: &'static str,
    checkpoint: String,
    encoder: String,
    source: String,
    images: &'a [ImagePrediction],
    /// With `--latency` only.
    #[serde(skip_serializing_if = "Option::is_none")]
    latency: Option<LatencySummary>,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(mcap) = &args.mcap {
        check_output_folder(mcap)?;
    }
    let model = TrainedModel::load(&args.checkpoint, &default_device())
        .with_context(|| format!("loading checkpoint {}", args.checkpoint.display()))?;
    let spec = args.encoder.spec()?;
    let bar = Bar::new();
    let (predictions, latency, base, source) = match &args.data {
        Some(data) => {
            let (split, selection) = (args.split.split(), ImageSelection::LeftAndRight);
            let (predictions, latency) = if args.latency {
                let (p, l) =
                    predict_split_timed(&model, data, split, selection, spec.as_ref(), &bar)?;
                (p, Some(l))
            } else {
                let p = predict_split(&model, data, split, selection, spec.as_ref(), &bar)?;
                (p, None)
            };
            let source = format!("{} split {}", data.display(), split.as_str());
            (predictions, latency, Some(data.clone()), source)
        }
        None => {
            let rig = match &args.rig {
                Some(path) => Some(Rig::from_json_file(path)?),
                None => None,
            };
            let paths: Vec<&Path> = args.images.iter().map(PathBuf::as_path).collect();
            let (predictions, latency) = if args.latency {
                let (p, l) =
                    predict_files_timed(&model, &paths, rig.as_ref(), spec.as_ref(), &bar)?;
                (p, Some(l))
            } else {
                let p = predict_files(&model, &paths, rig.as_ref(), spec.as_ref(), &bar)?;
                (p, None)
            };
            let source = format!("{} image files", paths.len());
            (predictions, latency, None, source)
        }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let json = PredictJson {
        format: "adacrop-predictions/1",
        checkpoint: args.checkpoint.display().to_string(),
        encoder: model.meta.encoder_id.slug(),
        source,
        images: &predictions,
        latency,
    };
    let path = args.out.join("predictions.json");
    let text = serde_json::to_string_pretty(&json)?;
    adacrop_data::write_atomic(&path, format!("{text}\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    let overlay_dir = args.out.join("overlays");
    match &base {
        Some(base) => write_overlays(&overlay_dir, base, &predictions)?,
        None => write_overlays(&overlay_dir, Path::new(""), &predictions)?,
    }
    println!(
        "{} predictions -> {} (overlays in {})",
        predictions.len(),
        path.display(),
        overlay_dir.display()
    );
    if let Some(l) = &latency {
        print_latency(l);
    }
    if let (Some(mcap), Some(data)) = (&args.mcap, &base) {
        let frames = mcap_frames(data, &predictions)?;
        adacrop_bag::write_predictions_mcap(mcap, &frames)
            .with_context(|| format!("writing {}", mcap.display()))?;
        println!(
            "{} left-image predictions -> {} (topics {}, {})",
            frames.len(),
            mcap.display(),
            adacrop_bag::foxglove::ANNOTATIONS_TOPIC,
            adacrop_bag::foxglove::ROWS_TOPIC
        );
    }
    Ok(())
}

/// Fail before predicting when `--mcap`'s folder does not exist.
fn check_output_folder(path: &Path) -> anyhow::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        anyhow::bail!(
            "--mcap {}: folder {} does not exist",
            path.display(),
            dir.display()
        );
    }
    Ok(())
}

/// The left images' predictions in dataset order, at the times
/// [`adacrop_bag::foxglove::dataset_frame_stamps`] gives them (their frames' `stamp_ns`, or the
/// synthetic `index x 100 ms` for all when one has none, said on stderr).
fn mcap_frames(
    data: &Path,
    predictions: &[ImagePrediction],
) -> anyhow::Result<Vec<adacrop_bag::FramePrediction>> {
    let dataset = adacrop_data::Dataset::read(data)?;
    let left: Vec<&ImagePrediction> = predictions.iter().filter(|p| p.side == "left").collect();
    let ids: Vec<&str> = left.iter().map(|p| p.frame_id.as_str()).collect();
    let stamps = adacrop_bag::foxglove::dataset_frame_stamps(&dataset, &ids);
    if let Some(note) = stamps.note() {
        eprintln!("note: {note}");
    }
    Ok(left
        .iter()
        .zip(stamps.stamps_ns)
        .map(|(p, stamp_ns)| adacrop_bag::FramePrediction {
            frame_id: p.frame_id.clone(),
            stamp_ns,
            keypoints: p.keypoints.to_array(),
            confidence: p.confidence,
            heading_deg: p.heading_deg,
            lateral_offset_m: p.lateral_offset_m,
        })
        .collect())
}

/// The latency table: one row per part, p50 / p99 / max in milliseconds.
fn print_latency(l: &LatencySummary) {
    println!(
        "latency per frame at batch {} ({} frames after {} warm-up), ms:",
        l.batch, l.frames, l.warmup_frames
    );
    println!("  {:<18}{:>10}{:>10}{:>10}", "part", "p50", "p99", "max");
    let rows: [(&str, &Percentiles); 4] = [
        ("encoder", &l.encoder_ms),
        ("decoder", &l.decoder_ms),
        ("codec + geometry", &l.codec_geometry_ms),
        ("total", &l.total_ms),
    ];
    for (name, p) in rows {
        println!("  {name:<18}{:>10.3}{:>10.3}{:>10.3}", p.p50, p.p99, p.max);
    }
}

/// Margin around each overlay panel, so intercepts a little beyond the border stay visible.
const OVERLAY_PAD: u32 = 64;

/// One PNG per prediction in `dir`: the label (yellow) on the left panel when there is one,
/// the prediction (magenta) on the right; images are read relative to `base`.
pub fn write_overlays(
    dir: &Path,
    base: &Path,
    predictions: &[ImagePrediction],
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut used = std::collections::HashSet::new();
    for p in predictions {
        let image = adacrop_data::read_rgb(&base.join(&p.image))?;
        let origin = (OVERLAY_PAD as i32, OVERLAY_PAD as i32);
        let mut predicted = pad(&image, OVERLAY_PAD, BACKGROUND);
        draw_triple(&mut predicted, &p.keypoints, origin, &Style::prediction());
        let canvas = match &p.label {
            Some(label) => {
                let mut labelled = pad(&image, OVERLAY_PAD, BACKGROUND);
                draw_triple(&mut labelled, label, origin, &Style::label());
                hstack(&[&labelled, &predicted], 8, BACKGROUND)
            }
            None => predicted,
        };
        // Frame ids are unique in a dataset, but loose `--images` are named by their file stem,
        // which two folders can share: number the repeats instead of overwriting.
        let stem = format!("{}_{}", sanitize(&p.frame_id), p.side);
        let mut name = format!("{stem}.png");
        let mut repeat = 1;
        while !used.insert(name.clone()) {
            repeat += 1;
            name = format!("{stem}-{repeat}.png");
        }
        adacrop_data::write_png_atomic(&dir.join(name), &canvas)?;
    }
    Ok(())
}

fn sanitize(id: &str) -> String {
    id.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}
