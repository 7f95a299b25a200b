//! `adacrop inspect`: per-module parameter counts of the keypoint decoder (of a checkpoint, or
//! fresh for an encoder) and which parameters each training phase updates; `--json` for one
//! stable JSON object.

use std::path::PathBuf;

use adacrop_model::backend::default_device;
use adacrop_model::checkpoint::{load_checkpoint, resolve_checkpoint_dir};
use adacrop_model::decoder::{KeypointDecoder, KeypointDecoderConfig, ParamCounts, TrainableParts};
use adacrop_model::encoder::{EncoderId, EncoderSpec, PATCH, build_encoder};
use adacrop_train::TrainPhase;
use anyhow::Context;
use serde::Serialize;

use crate::cmd::args::parse_optional_input_size;

/// Arguments of `adacrop inspect`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Run folder or checkpoint folder to inspect (its decoder, encoder and camera).
    #[arg(long, value_name = "RUN", conflicts_with_all = ["encoder", "weights", "input_size"])]
    pub checkpoint: Option<PathBuf>,
    /// Inspect a fresh decoder for this encoder (`builtin` or `dinov2-*`; default `builtin`).
    #[arg(long)]
    pub encoder: Option<String>,
    /// Weight file of a DINOv2 encoder.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Encoder input size `HxW` in pixels, both multiples of the patch size 14.
    #[arg(long, value_name = "HxW")]
    pub input_size: Option<String>,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// The `--json` report (field names are stable).
#[derive(Debug, Serialize)]
struct Report {
    /// `checkpoint` or `fresh`.
    origin: &'static str,
    /// The checkpoint folder, when inspecting one.
    checkpoint: Option<PathBuf>,
    /// The encoder the decoder reads.
    encoder: EncoderId,
    /// Feature width D.
    feature_dim: usize,
    /// Token grid `[h, w]`.
    token_grid: [usize; 2],
    /// Heatmap size `[Hh, Wh]`.
    heatmap_size: [usize; 2],
    /// Decoder configuration.
    decoder: KeypointDecoderConfig,
    /// Parameter counts per module (running statistics excluded).
    param_counts: ParamCounts,
    /// Block 2 + block-1 batch norms: the paper's stage-2 count (111,360 for D = 384).
    paper_stage2_without_head: usize,
    /// Every parameter tensor.
    parameters: Vec<ParamRow>,
    /// What each phase updates.
    phases: Vec<PhaseRow>,
}

#[derive(Debug, Serialize)]
struct ParamRow {
    path: String,
    shape: Vec<usize>,
    num_elements: usize,
}

#[derive(Debug, Serialize)]
struct PhaseRow {
    /// `source`, `adapt-stage1`, `adapt-stage2`.
    name: &'static str,
    /// Parts it updates.
    parts: TrainableParts,
    /// Readable list of the updated modules.
    updates: Vec<&'static str>,
    /// Number of parameters updated.
    params: usize,
    /// Paths of the updated parameter tensors.
    tensors: Vec<String>,
}

/// Print the decoder's parameter counts and per-phase trainable parameters.
pub fn run(args: Args) -> anyhow::Result<()> {
    let device = default_device();
    let (origin, checkpoint, encoder, decoder_config, decoder) = match &args.checkpoint {
        Some(path) => {
            let dir = resolve_checkpoint_dir(path)
                .with_context(|| format!("{}: not a checkpoint or run folder", path.display()))?;
            let (decoder, meta) = load_checkpoint(&dir, &device)
                .with_context(|| format!("cannot load the checkpoint in {}", dir.display()))?;
            (
                "checkpoint",
                Some(dir),
                meta.encoder_id,
                meta.decoder,
                decoder,
            )
        }
        None => {
            let spec = EncoderSpec {
                name: args
                    .encoder
                    .clone()
                    .unwrap_or_else(|| "builtin".to_string()),
                weights: args.weights.clone(),
                input_size: parse_optional_input_size(args.input_size.as_deref())?,
            };
            let encoder = build_encoder(&spec, &device)
                .with_context(|| format!("cannot build encoder `{}`", spec.name))?;
            let config = KeypointDecoderConfig::new().with_in_channels(encoder.dim());
            let decoder = config.init(&device);
            ("fresh", None, encoder.id(), config, decoder)
        }
    };
    let report = build_report(origin, checkpoint, encoder, decoder_config, &decoder);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report));
    }
    Ok(())
}

fn describe(parts: TrainableParts) -> Vec<&'static str> {
    let mut out = Vec::new();
    match (parts.block1_convs, parts.block1_norms) {
        (true, true) => out.push("block1"),
        (true, false) => out.push("block1 convs"),
        (false, true) => out.push("block1 batch norms"),
        (false, false) => {}
    }
    if parts.block2 {
        out.push("block2");
    }
    if parts.head {
        out.push("head");
    }
    out
}

fn build_report(
    origin: &'static str,
    checkpoint: Option<PathBuf>,
    encoder: EncoderId,
    decoder_config: KeypointDecoderConfig,
    decoder: &KeypointDecoder,
) -> Report {
    let params = decoder.parameters();
    let counts = decoder.param_counts();
    let grid = (encoder.input_height / PATCH, encoder.input_width / PATCH);
    let heatmap = decoder_config.heatmap_size(grid);
    let phases = TrainPhase::ALL
        .iter()
        .map(|&phase| {
            let parts = phase.default_parts();
            PhaseRow {
                name: phase.name(),
                parts,
                updates: describe(parts),
                params: decoder.trainable_count(parts),
                tensors: params
                    .iter()
                    .filter(|p| parts.contains(&p.path))
                    .map(|p| p.path.clone())
                    .collect(),
            }
        })
        .collect();
    Report {
        origin,
        checkpoint,
        feature_dim: decoder.in_channels(),
        token_grid: [grid.0, grid.1],
        heatmap_size: [heatmap.0, heatmap.1],
        encoder,
        decoder: decoder_config,
        paper_stage2_without_head: counts.block2 + counts.block1_norms,
        param_counts: counts,
        parameters: params
            .into_iter()
            .map(|p| ParamRow {
                path: p.path,
                shape: p.shape,
                num_elements: p.num_elements,
            })
            .collect(),
        phases,
    }
}

/// `1234567` -> `1,234,567`.
fn thousands(n: usize) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

fn table(r: &Report) -> String {
    let mut out = String::new();
    let mut line = |s: String| {
        out.push_str(&s);
        out.push('\n');
    };
    let origin = match &r.checkpoint {
        Some(dir) => format!("checkpoint {}", dir.display()),
        None => "fresh decoder (random initialisation)".to_string(),
    };
    line(format!("keypoint decoder: {origin}"));
    line(format!(
        "  encoder {} (D = {}), token grid {}x{} -> heatmaps {}x{}",
        r.encoder.slug(),
        r.feature_dim,
        r.token_grid[0],
        r.token_grid[1],
        r.heatmap_size[0],
        r.heatmap_size[1]
    ));
    line(String::new());
    let c = &r.param_counts;
    line(format!("  {:<30} {:>10}", "module", "parameters"));
    for (name, n) in [
        ("block1 (up x2, 2x conv3x3+BN)", c.block1),
        ("  convolutions", c.block1_convs),
        ("  batch norms", c.block1_norms),
        ("block2 (up x2, 2x conv3x3+BN)", c.block2),
        ("head (conv1x1 + bias)", c.head),
    ] {
        line(format!("  {name:<30} {:>10}", thousands(n)));
    }
    let main = c.block1 + c.block2 + c.head;
    let d = &r.decoder;
    let trunks: Vec<&str> = [
        ("VP", d.vp_trunk),
        ("left", d.left_trunk),
        ("right", d.right_trunk),
    ]
    .into_iter()
    .filter_map(|(name, on)| on.then_some(name))
    .collect();
    if !trunks.is_empty() {
        line(format!(
            "  {:<30} {:>10}",
            format!("{} trunk (other models')", trunks.join(" + ")),
            thousands(c.total - main)
        ));
    }
    line(format!("  {:<30} {:>10}", "total", thousands(c.total)));
    if !trunks.is_empty() {
        line(String::new());
        line(format!(
            "  composed checkpoint (adapt's transfer): the {} from other models' trunks, the \
             rest from the main trunk; not trained further",
            trunks.join(" and ")
        ));
    }
    line(String::new());
    line(format!(
        "  {:<14} {:<36} {:>10}",
        "phase", "updates (default parts)", "parameters"
    ));
    for phase in &r.phases {
        line(format!(
            "  {:<14} {:<36} {:>10}",
            phase.name,
            phase.updates.join(", "),
            thousands(phase.params)
        ));
    }
    line(String::new());
    line(format!(
        "  block2 + block1 batch norms = {} (the paper's stage-2 count, which leaves out the head)",
        thousands(r.paper_stage2_without_head)
    ));
    line("  batch-norm running statistics are buffers and are not counted".to_string());
    out
}

#[cfg(test)]
mod tests {
    use super::thousands;

    #[test]
    fn thousands_separators() {
        assert_eq!(thousands(0), "0");
        assert_eq!(thousands(195), "195");
        assert_eq!(thousands(1000), "1,000");
        assert_eq!(thousands(590_336), "590,336");
        assert_eq!(thousands(1_234_567), "1,234,567");
    }
}
