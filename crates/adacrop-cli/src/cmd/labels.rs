//! `adacrop labels`: crop-row labels to and from annotation tools. `labels import` reads the
//! two rows a person drew per image (CVAT XML, Label Studio JSON) into a dataset's left-image
//! labels; `labels export` writes a dataset's labels, or a checkpoint's predictions as
//! pre-annotations, in the same shapes. The formats live in `adacrop-labels`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use adacrop_data::{Dataset, Split};
use adacrop_labels::{Format, ImageNaming, ImageSize, RowLabels};
use adacrop_model::backend::default_device;
use adacrop_train::config::ImageSelection;
use adacrop_train::evaluate::predict_split;
use adacrop_train::model::TrainedModel;
use anyhow::Context;

use crate::cmd::args::SplitChoice;
use crate::progress::Bar;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub action: Action,
}

/// Import or export.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Label a dataset's frames from the two crop rows drawn per image in CVAT or Label Studio
    ///
    /// Each row (a polyline, or two or more points along it, labelled --left-label and
    /// --right-label) becomes a total-least-squares line; the vanishing point is the lines'
    /// intersection and the intercepts their crossings of the bottom image row. Images match
    /// the frames' left images by path or file name; images the dataset does not know are
    /// listed, images with no row are left as they were, and an image with one row or with
    /// rows that give no valid vanishing point is an error naming it (nothing is written).
    /// dataset.json is rewritten atomically. See docs/real-data.md, "Labelling the val block".
    Import(ImportArgs),
    /// Write a dataset's labels (or a checkpoint's predictions) for CVAT or Label Studio
    ///
    /// Each row is a polyline from its intercept towards the vanishing point, clipped to the
    /// image; `labels import` of the file gives the same keypoints back. Left images only;
    /// unlabelled frames are listed without rows.
    Export(ExportArgs),
}

/// The annotation tool's format.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FormatChoice {
    /// "CVAT for images 1.1" XML (polylines, or points shapes).
    Cvat,
    /// Label Studio JSON export (VectorLabels results, or KeyPointLabels points).
    LabelStudio,
}

impl FormatChoice {
    fn format(self) -> Format {
        match self {
            FormatChoice::Cvat => Format::Cvat,
            FormatChoice::LabelStudio => Format::LabelStudio,
        }
    }
}

/// The row label names shared by import and export.
#[derive(Debug, Clone, clap::Args)]
pub struct LabelNames {
    /// The tool's label of the left crop row.
    #[arg(long, default_value = "left_row", value_name = "LABEL")]
    pub left_label: String,
    /// The tool's label of the right crop row.
    #[arg(long, default_value = "right_row", value_name = "LABEL")]
    pub right_label: String,
}

impl LabelNames {
    fn labels(&self) -> anyhow::Result<RowLabels> {
        anyhow::ensure!(
            self.left_label != self.right_label,
            "--left-label and --right-label must differ (both are `{}`)",
            self.left_label
        );
        Ok(RowLabels {
            left: self.left_label.clone(),
            right: self.right_label.clone(),
        })
    }
}

/// Arguments of `labels import`.
#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// The tool's export: a CVAT annotations.xml or a Label Studio JSON export.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// The file's format.
    #[arg(long, value_enum)]
    pub format: FormatChoice,
    /// Dataset folder whose dataset.json gets the labels.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    #[command(flatten)]
    pub names: LabelNames,
}

/// Arguments of `labels export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The format to write.
    #[arg(long, value_enum)]
    pub format: FormatChoice,
    /// Dataset folder.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Run folder (its checkpoint/) or checkpoint folder: export its predictions as
    /// pre-annotations (CVAT: source "auto"; Label Studio: task predictions) instead of the
    /// dataset's labels.
    #[arg(long, value_name = "RUN")]
    pub checkpoint: Option<PathBuf>,
    /// Only the frames of this split (default: every frame).
    #[arg(long, value_enum)]
    pub split: Option<SplitChoice>,
    /// Output file (written atomically).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Prepended to each image name, e.g. `/data/local-files/?d=my-field/` for images Label
    /// Studio serves from local storage.
    #[arg(long, default_value = "", value_name = "PREFIX")]
    pub image_prefix: String,
    /// Name images by file name (`000001.png`) instead of their path in the dataset folder
    /// (`left/000001.png`), e.g. for a CVAT task made from the left/ files themselves.
    #[arg(long)]
    pub file_names: bool,
    #[command(flatten)]
    pub names: LabelNames,
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.action {
        Action::Import(args) => import(args),
        Action::Export(args) => export(args),
    }
}

fn size_of(dataset: &Dataset) -> ImageSize {
    ImageSize {
        width: dataset.rig.camera.width,
        height: dataset.rig.camera.height,
    }
}

fn import(args: ImportArgs) -> anyhow::Result<()> {
    let labels = args.names.labels()?;
    let format = args.format.format();
    let mut dataset =
        Dataset::read(&args.data).with_context(|| format!("--data {}", args.data.display()))?;
    let context = args.file.display().to_string();
    let text = std::fs::read_to_string(&args.file)
        .with_context(|| format!("reading {}", args.file.display()))?;
    let rows = format.parse(&text, &labels, size_of(&dataset), &context)?;
    let report = adacrop_labels::import_rows(&mut dataset, &rows, &labels, &context)?;
    println!(
        "read {} images from {} ({}): {} labelled, {} without rows (left as they were), {} not in the dataset",
        report.images,
        args.file.display(),
        format.as_str(),
        report.labelled.len(),
        report.without_rows.len(),
        report.unknown.len()
    );
    if !report.unknown.is_empty() {
        println!("unknown: {}", list(&report.unknown));
    }
    if report.right_cleared > 0 {
        println!(
            "note: {} frames had right-image labels of other left labels; they are now null",
            report.right_cleared
        );
    }
    if report.labelled.is_empty() {
        println!("nothing to write: {} unchanged", args.data.display());
        return Ok(());
    }
    let mut per_split: Vec<(Split, usize)> = Vec::new();
    for &frame in &report.labelled {
        let split = dataset.frames[frame].split;
        match per_split.iter_mut().find(|(s, _)| *s == split) {
            Some((_, n)) => *n += 1,
            None => per_split.push((split, 1)),
        }
    }
    dataset
        .write(&args.data)
        .with_context(|| format!("--data {}", args.data.display()))?;
    let splits: Vec<String> = per_split
        .iter()
        .map(|(s, n)| format!("{} {n}", s.as_str()))
        .collect();
    println!(
        "wrote {} ({} frames labelled: {})",
        args.data.join(adacrop_data::DATASET_FILE).display(),
        report.labelled.len(),
        splits.join(", ")
    );
    Ok(())
}

/// At most ten names, then a count.
fn list(names: &[String]) -> String {
    let shown: Vec<&str> = names.iter().take(10).map(String::as_str).collect();
    match names.len() {
        n if n > 10 => format!("{} and {} more", shown.join(", "), n - 10),
        _ => shown.join(", "),
    }
}

fn export(args: ExportArgs) -> anyhow::Result<()> {
    let labels = args.names.labels()?;
    let format = args.format.format();
    let dataset =
        Dataset::read(&args.data).with_context(|| format!("--data {}", args.data.display()))?;
    let naming = ImageNaming {
        prefix: args.image_prefix.clone(),
        file_name_only: args.file_names,
    };
    let split = args.split.map(SplitChoice::split);
    let mut images = adacrop_labels::export_labels(&dataset, split, &naming);
    let model_name = match &args.checkpoint {
        Some(checkpoint) => {
            let predicted = predictions(checkpoint, &args.data, &dataset, split)?;
            for (image, frame) in images.iter_mut().zip(
                dataset
                    .frames
                    .iter()
                    .filter(|f| split.is_none_or(|s| f.split == s)),
            ) {
                let p = predicted.get(frame.id.as_str());
                image.keypoints = p.map(|(k, _)| *k);
                image.score = p.map(|(_, s)| *s);
            }
            Some(checkpoint.display().to_string())
        }
        None => None,
    };
    let text = format.write(&images, &labels, size_of(&dataset), model_name.as_deref())?;
    adacrop_data::write_atomic(&args.out, text.as_bytes())
        .with_context(|| format!("writing {}", args.out.display()))?;
    let with_rows = images
        .iter()
        .filter(|i| {
            i.keypoints
                .as_ref()
                .is_some_and(|k| adacrop_labels::row_polylines(k, size_of(&dataset)).is_some())
        })
        .count();
    let what = if model_name.is_some() {
        "predicted"
    } else {
        "labelled"
    };
    println!(
        "wrote {} images ({with_rows} {what}, {} without rows) to {} ({})",
        images.len(),
        images.len() - with_rows,
        args.out.display(),
        format.as_str()
    );
    Ok(())
}

/// A checkpoint's left-image predictions per frame id, with their mean confidence.
fn predictions(
    checkpoint: &Path,
    data: &Path,
    dataset: &Dataset,
    split: Option<Split>,
) -> anyhow::Result<HashMap<String, (adacrop_geometry::KeypointTriple, f64)>> {
    let model = TrainedModel::load(checkpoint, &default_device())
        .with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
    let bar = Bar::new();
    let mut out = HashMap::new();
    for s in [Split::Train, Split::Adapt, Split::Val] {
        let wanted = split.is_none_or(|x| x == s);
        if !wanted || !dataset.frames.iter().any(|f| f.split == s) {
            continue;
        }
        let predicted = predict_split(&model, data, s, ImageSelection::Left, None, &bar)?;
        for p in predicted.into_iter().filter(|p| p.side == "left") {
            let score = p.confidence.iter().sum::<f64>() / 3.0;
            out.insert(p.frame_id, (p.keypoints, score.clamp(0.0, 1.0)));
        }
    }
    Ok(out)
}
