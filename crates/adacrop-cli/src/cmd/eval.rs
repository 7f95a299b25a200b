//! `adacrop eval`: accuracy of a checkpoint on a labelled split — mean L1 per keypoint as in the
//! paper's Table I, the median and PCK at 5 / 10 / 20 px; `--json` prints a stable object and
//! `--overlays` draws each prediction next to its label.

use std::path::PathBuf;

use adacrop_data::Split;
use adacrop_model::backend::default_device;
use adacrop_model::encoder::EncoderSpec;
use adacrop_train::evaluate::{Evaluation, evaluate_split};
use adacrop_train::metrics::{KEYPOINT_LABELS, PCK_THRESHOLDS_PX};
use adacrop_train::model::TrainedModel;
use anyhow::Context;
use serde::Serialize;

use crate::cmd::args::{EncoderOverride, SplitChoice};
use crate::cmd::predict::write_overlays;
use crate::progress::Bar;

/// Which metrics to print.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MetricChoice {
    /// Mean and median L1 per keypoint.
    L1,
    /// PCK at 5 / 10 / 20 px per keypoint.
    Pck,
    /// Both.
    All,
}

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Run folder (its checkpoint/) or checkpoint folder.
    #[arg(long, value_name = "RUN")]
    pub checkpoint: PathBuf,
    /// Labelled dataset folder.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Split to evaluate (left images with labels).
    #[arg(long, value_enum, default_value = "val")]
    pub split: SplitChoice,
    /// Metrics to print.
    #[arg(long, value_enum, default_value = "l1")]
    pub metric: MetricChoice,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write one overlay PNG per image (labels left, predictions right) into DIR.
    #[arg(long, value_name = "DIR")]
    pub overlays: Option<PathBuf>,
    /// Encoder override (must equal the checkpoint's encoder).
    #[command(flatten)]
    pub encoder: EncoderOverride,
}

/// The `--json` object (stable keys).
#[derive(Debug, Serialize)]
struct EvalJson<'a> {
    checkpoint: String,
    data: String,
    split: &'static str,
    encoder: String,
    images: usize,
    keypoints: &'a [adacrop_train::metrics::KeypointMetrics],
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let model = TrainedModel::load(&args.checkpoint, &default_device())
        .with_context(|| format!("loading checkpoint {}", args.checkpoint.display()))?;
    let spec: Option<EncoderSpec> = args.encoder.spec()?;
    let bar = Bar::new();
    let split = args.split.split();
    let eval = evaluate_split(&model, &args.data, split, spec.as_ref(), &bar)?;
    if let Some(dir) = &args.overlays {
        write_overlays(dir, &args.data, &eval.predictions)?;
    }
    if args.json {
        let out = EvalJson {
            checkpoint: args.checkpoint.display().to_string(),
            data: args.data.display().to_string(),
            split: split.as_str(),
            encoder: model.meta.encoder_id.slug(),
            images: eval.metrics.images,
            keypoints: &eval.metrics.keypoints,
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_table(&eval, args.metric, split);
    }
    Ok(())
}

fn print_table(eval: &Evaluation, metric: MetricChoice, split: Split) {
    println!(
        "{} images of split `{}`",
        eval.metrics.images,
        split.as_str()
    );
    let mut header = format!("{:<18}", "Keypoint");
    if matches!(metric, MetricChoice::L1 | MetricChoice::All) {
        header.push_str(&format!("{:>14}{:>16}", "Mean L1 (px)", "Median L1 (px)"));
    }
    if matches!(metric, MetricChoice::Pck | MetricChoice::All) {
        for t in PCK_THRESHOLDS_PX {
            header.push_str(&format!("{:>10}", format!("PCK@{t}")));
        }
    }
    println!("{header}");
    for (k, m) in eval.metrics.keypoints.iter().enumerate() {
        let mut line = format!("{:<18}", KEYPOINT_LABELS[k]);
        if matches!(metric, MetricChoice::L1 | MetricChoice::All) {
            line.push_str(&format!("{:>14.2}{:>16.2}", m.mean_l1_px, m.median_l1_px));
        }
        if matches!(metric, MetricChoice::Pck | MetricChoice::All) {
            for p in &m.pck {
                line.push_str(&format!("{:>10.3}", p.fraction));
            }
        }
        println!("{line}");
    }
}
