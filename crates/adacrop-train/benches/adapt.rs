//! Adaptation benchmark (`cargo xtask bench adapt`): a complete `geometric` adaptation (gate,
//! stage 1, five stage-2 iterations with `configs/adapt.json`) of 300 target pairs whose features
//! are already computed (encoding is timed separately); target: within 5 minutes on 2 cores.
//!
//! Inputs: `ADACROP_BENCH_CHECKPOINT` (a source checkpoint or run folder) and
//! `ADACROP_BENCH_TARGET` (a target with 300 `adapt` frames). Without them the benchmark makes
//! its own in a temporary folder: a 3-epoch early-corn source on 60 frames and a 300-pair
//! late-brown-corn target (this preparation is not timed).

/// The CLI's allocator (see `adacrop-cli`'s `main.rs`), so that the timings are the CLI's.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::{Path, PathBuf};
use std::time::Instant;

use adacrop_data::NoProgress;
use adacrop_geometry::Rig;
use adacrop_model::backend::default_autodiff_device;
use adacrop_synth::{
    Domain, GenerateSpec, PoseRanges, RenderOptions, SplitPlan, Synthesizer, generate,
};
use adacrop_train::adapt::{AdaptConfig, AdaptOptions, adapt_prepared, prepare_target};
use adacrop_train::config::SourceTrainConfig;
use adacrop_train::model::TrainedModel;
use adacrop_train::source::{SourceOptions, train_source};

type R<T> = Result<T, Box<dyn std::error::Error>>;

fn synth(dir: &Path, domain: &str, frames: usize, splits: &str) -> R<()> {
    let synth = Synthesizer::new(
        Domain::resolve(domain)?,
        &Rig::default_rig(),
        RenderOptions { supersample: 2 },
    )?;
    let spec = GenerateSpec {
        frames,
        seed: 11,
        splits: SplitPlan::parse(splits)?,
        poses: PoseRanges::default(),
    };
    generate(&synth, &spec, dir, &NoProgress)?;
    Ok(())
}

fn inputs(tmp: &Path) -> R<(PathBuf, PathBuf)> {
    let ckpt = std::env::var_os("ADACROP_BENCH_CHECKPOINT").map(PathBuf::from);
    let target = std::env::var_os("ADACROP_BENCH_TARGET").map(PathBuf::from);
    let ckpt = match ckpt {
        Some(c) => c,
        None => {
            eprintln!("preparing a source checkpoint (60 early-corn frames, 3 epochs) ...");
            let data = tmp.join("src");
            synth(&data, "early-corn", 60, "val=10")?;
            let config = SourceTrainConfig {
                epochs: 3,
                ..SourceTrainConfig::default()
            };
            let out = tmp.join("source");
            train_source(
                &config,
                &SourceOptions {
                    data_dir: &data,
                    out: &out,
                    resume: false,
                    progress: &NoProgress,
                    stop_after_epochs: None,
                },
                &mut |_, _| {},
            )?;
            out
        }
    };
    let target = match target {
        Some(t) => t,
        None => {
            eprintln!("rendering a 300-pair late-brown-corn target ...");
            let t = tmp.join("tgt");
            synth(&t, "late-brown-corn", 300, "adapt=300")?;
            t
        }
    };
    Ok((ckpt, target))
}

fn main() -> R<()> {
    let tmp = tempfile::tempdir()?;
    let (ckpt, target_dir) = inputs(tmp.path())?;
    let config =
        AdaptConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/adapt.json"))?;
    let source = TrainedModel::load(&ckpt, &default_autodiff_device())?;
    let t = Instant::now();
    let target = prepare_target(&source, &target_dir, false, &NoProgress)?;
    let encoding = t.elapsed().as_secs_f64();
    let out = tmp.path().join("run");
    let t = Instant::now();
    let report = adapt_prepared(
        &source,
        &target,
        None,
        &config,
        &AdaptOptions {
            checkpoint: &ckpt,
            target: &target_dir,
            out: &out,
            eval: None,
            resume: false,
            diagnose_labels: false,
            progress: &NoProgress,
            stop_after_steps: None,
        },
        &mut |_, _| {},
    )?;
    let total = t.elapsed().as_secs_f64();
    let threads = rayon::current_num_threads();
    println!(
        "adapt benchmark: {} pairs, {threads} rayon threads, encoder {}",
        report.pairs, source.meta.encoder_id.name
    );
    println!("  encoding (not part of the target): {encoding:.1} s");
    for (k, v) in &report.timings {
        println!("  {k}: {v:.1} s");
    }
    if let Some(g) = &report.gate {
        println!(
            "  gate: {:.1} % over {} px -> {}",
            100.0 * g.fraction,
            g.threshold_px,
            if g.adapt {
                "stage 1 ran"
            } else {
                "stage 1 skipped"
            }
        );
    }
    for it in &report.iterations {
        println!(
            "  iteration {}: {} images labelled, {:.1} s",
            it.iteration, it.counts.images, it.seconds
        );
    }
    println!(
        "  complete adaptation (features cached): {total:.1} s ({}, target 300 s)",
        if total <= 300.0 {
            "within target"
        } else {
            "OVER target"
        }
    );
    Ok(())
}
