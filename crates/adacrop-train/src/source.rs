//! Supervised source training (`adacrop train-source`): the decoder learns Gaussian keypoint
//! heatmaps on the `train` split (left images, and right images as further monocular samples)
//! with flip augmentation, AdamW and a learning-rate schedule; it is validated on `val` (mean L1
//! per keypoint) after every epoch, the best epoch is kept as the run's checkpoint, and every
//! epoch leaves a resumable state (see [`crate::runlog`] for the run folder).

use std::path::Path;
use std::time::Instant;

use adacrop_data::{Dataset, Progress, Split, flip_triple_horizontal};
use adacrop_geometry::KeypointTriple;
use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_model::checkpoint::CheckpointMeta;
use adacrop_model::codec::{HeatmapCodec, HeatmapCodecConfig};
use adacrop_model::decoder::{KeypointDecoder, KeypointDecoderConfig};
use adacrop_model::encoder::build_encoder;
use burn::module::Module;
use burn::tensor::Device;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::config::{ImageSelection, SourceTrainConfig};
use crate::error::{RunFolderError, TrainError};
use crate::features::{FeatureTable, ImageRef, split_images};
use crate::loss::weighted_heatmap_mse;
use crate::metrics::ErrorAccumulator;
use crate::model::TrainedModel;
use crate::phase::TrainPhase;
use crate::runlog::{
    EpochRecord, ResumeState, RunFolder, RunInputs, STATE_FORMAT, TrainLog, dataset_sha256,
    read_json, write_bytes, write_json,
};
use crate::trainer::{Trainer, seeded};

/// Images per encoder / validation forward call.
pub const INFERENCE_BATCH: usize = 16;

/// Where and how to run.
pub struct SourceOptions<'a> {
    /// The labelled source dataset folder.
    pub data_dir: &'a Path,
    /// The run folder (`runs/NAME`).
    pub out: &'a Path,
    /// Continue the run in `out` from its last completed epoch.
    pub resume: bool,
    /// Progress of encoding and of each epoch (status: loss and val L1).
    pub progress: &'a dyn Progress,
    /// Stop after this many completed epochs (of the configured schedule), leaving a resumable
    /// run; `None` trains to the end.
    pub stop_after_epochs: Option<usize>,
}

/// The order of one epoch: `(sample index, flipped)`, shuffled, flips drawn with probability
/// 1/2 when `flip` — a pure function of `(seed, epoch)`, so a resumed run repeats it exactly.
pub fn epoch_order(samples: usize, seed: u64, epoch: usize, flip: bool) -> Vec<(usize, bool)> {
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed ^ (epoch as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut order: Vec<usize> = (0..samples).collect();
    order.shuffle(&mut rng);
    order
        .into_iter()
        .map(|i| (i, flip && rand::Rng::random_bool(&mut rng, 0.5)))
        .collect()
}

/// Mean L1 per keypoint of `decoder` on the labelled images `refs` whose (unflipped) features
/// are `table`'s rows `0..refs.len()`.
pub fn validate(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    table: &FeatureTable,
    refs: &[ImageRef],
    device: &Device,
) -> Result<ErrorAccumulator, TrainError> {
    let model = decoder.valid();
    let mut acc = ErrorAccumulator::new();
    let items: Vec<(usize, bool)> = (0..refs.len()).map(|i| (i, false)).collect();
    for chunk in items.chunks(INFERENCE_BATCH) {
        let features = table.batch(chunk, device)?;
        let decoded = codec.decode_batch(model.forward(features))?;
        for (&(i, _), d) in chunk.iter().zip(&decoded) {
            if let Some(truth) = &refs[i].keypoints {
                acc.push(&d.keypoints, truth)?;
            }
        }
    }
    Ok(acc)
}

/// Train the decoder on `opts.data_dir`'s `train` split; returns the final log.
/// `on_epoch` runs after every completed epoch (the CLI redraws the plot there).
pub fn train_source(
    config: &SourceTrainConfig,
    opts: &SourceOptions<'_>,
    on_epoch: &mut dyn FnMut(&RunFolder, &TrainLog),
) -> Result<TrainLog, TrainError> {
    config.validate()?;
    let run = RunFolder::new(opts.out);
    if opts.resume {
        if !run.state_json().is_file() {
            return Err(TrainError::run_folder(
                &run.root,
                RunFolderError::NothingToResume {
                    state: "state/state.json",
                },
            ));
        }
        let stored: SourceTrainConfig = read_json(&run.config())?;
        if stored != *config {
            return Err(TrainError::run_folder(
                &run.root,
                RunFolderError::ConfigDiffers,
            ));
        }
    } else if run.log().exists() || run.state_json().exists() {
        return Err(TrainError::run_folder(
            &run.root,
            RunFolderError::AlreadyHoldsRun,
        ));
    }
    let inputs = RunInputs(
        [(
            "dataset (--data)".to_string(),
            dataset_sha256(opts.data_dir)?,
        )]
        .into(),
    );
    run.create()?;
    inputs.record_or_check(&run.inputs(), opts.resume)?;
    write_json(&run.config(), config)?;

    let dataset = Dataset::load(opts.data_dir)?;
    let camera = dataset.rig.camera.intrinsics();
    let train_refs = split_images(&dataset, Split::Train, config.images, true);
    if train_refs.is_empty() {
        return Err(TrainError::EmptySplit {
            data: opts.data_dir.display().to_string(),
            split: Split::Train,
            lacks: "labelled image",
        });
    }
    let val_refs = split_images(&dataset, Split::Val, ImageSelection::Left, true);

    let infer = default_device();
    let device = default_autodiff_device();
    let spec = config.encoder.spec();
    let encoder = build_encoder(&spec, &infer)?;
    write_json(&run.encoder(), &encoder.id())?;

    let t_cache = Instant::now();
    let train_table = FeatureTable::from_cache(
        opts.data_dir,
        &dataset,
        &train_refs,
        encoder.as_ref(),
        config.flip,
        opts.progress,
    )?;
    let val_table = FeatureTable::from_cache(
        opts.data_dir,
        &dataset,
        &val_refs,
        encoder.as_ref(),
        false,
        opts.progress,
    )?;
    let cache_seconds = t_cache.elapsed().as_secs_f64();

    let decoder_config = KeypointDecoderConfig::new().with_in_channels(encoder.dim());
    let heatmap_hw = decoder_config.heatmap_size(train_table.grid());
    let codec_config = HeatmapCodecConfig {
        sigma: config.heatmap_sigma,
        max_line_extension: config.max_line_extension,
        ..HeatmapCodecConfig::new((camera.width, camera.height), heatmap_hw)
    };
    let codec = HeatmapCodec::new(codec_config.clone())?;
    check_labels(&codec, &dataset, &train_refs, config.flip, camera.width)?;
    let decoder = seeded(&device, config.seed, || decoder_config.init(&device))
        .with_trainable(TrainPhase::Source.default_parts());

    let n = train_refs.len();
    let steps_per_epoch = n.div_ceil(config.batch_size);
    let mut trainer = Trainer::new(
        decoder,
        &config.optimizer,
        config.schedule,
        steps_per_epoch * config.epochs,
    );
    let mut log = TrainLog::new(n, val_refs.len());
    let mut start_epoch = 0;
    if opts.resume {
        let state: ResumeState = read_json(&run.state_json())?;
        let model_bytes =
            std::fs::read(run.state_model()).map_err(|e| TrainError::io(run.state_model(), e))?;
        let optim_bytes = std::fs::read(run.state_optimizer())
            .map_err(|e| TrainError::io(run.state_optimizer(), e))?;
        trainer.restore(&model_bytes, &optim_bytes, state.steps_done)?;
        if run.log().is_file() {
            log = read_json(&run.log())?;
        }
        // A run killed after writing the log but before committing the state reruns that epoch.
        log.epochs.truncate(state.epochs_done);
        recompute_best(&mut log);
        start_epoch = state.epochs_done;
    }
    log.cache_seconds = cache_seconds;

    let base_meta = CheckpointMeta::new(
        decoder_config.clone(),
        codec_config.clone(),
        encoder.id(),
        spec.clone(),
        camera,
    );

    let width = camera.width;
    let end_epoch = opts
        .stop_after_epochs
        .map_or(config.epochs, |n| n.min(config.epochs));
    for epoch in start_epoch..end_epoch {
        let t_epoch = Instant::now();
        opts.progress.start(
            steps_per_epoch as u64,
            &format!("epoch {}/{}", epoch + 1, config.epochs),
        );
        let order = epoch_order(n, config.seed, epoch, config.flip);
        let mut loss_sum = 0.0;
        for chunk in order.chunks(config.batch_size) {
            let features = train_table.batch(chunk, &device)?;
            let labels: Vec<KeypointTriple> = chunk
                .iter()
                .map(|&(i, flipped)| {
                    let kp = train_refs[i]
                        .keypoints
                        .ok_or(TrainError::UnlabelledSample {
                            frame: train_refs[i].frame,
                            side: train_refs[i].side,
                        })?;
                    Ok(if flipped {
                        flip_triple_horizontal(&kp, width)
                    } else {
                        kp
                    })
                })
                .collect::<Result<_, TrainError>>()?;
            let (targets, weights) = codec.encode_batch(&labels, &device)?;
            let loss =
                trainer.step(|m| weighted_heatmap_mse(m.forward(features), targets, weights))?;
            loss_sum += loss;
            opts.progress.inc(1);
            opts.progress.status(&status_line(loss, log.epochs.last()));
        }
        let train_loss = loss_sum / steps_per_epoch as f64;
        let validate_now = !val_refs.is_empty()
            && ((epoch + 1) % config.val_every == 0 || epoch + 1 == config.epochs);
        let val_l1 = if validate_now {
            Some(validate(trainer.model(), &codec, &val_table, &val_refs, &infer)?.mean_l1())
        } else {
            None
        };
        let val_mean = val_l1.map(|l| l.iter().sum::<f64>() / 3.0);
        let record = EpochRecord {
            epoch: epoch + 1,
            train_loss,
            lr: trainer.current_lr(),
            val_l1_px: val_l1,
            val_mean_l1_px: val_mean,
            seconds: t_epoch.elapsed().as_secs_f64(),
        };
        opts.progress
            .status(&status_line(train_loss, Some(&record)));
        opts.progress.finish();
        // Best checkpoint: lowest val mean L1; without a val split, the latest epoch.
        let is_best = match (val_mean, log.best_val_mean_l1_px) {
            (Some(v), Some(best)) => v < best,
            (Some(_), None) => true,
            (None, _) => val_refs.is_empty(),
        };
        log.epochs.push(record);
        if is_best {
            let model = TrainedModel {
                decoder: trainer.model().valid(),
                codec: codec.clone(),
                meta: CheckpointMeta {
                    provenance: serde_json::json!({
                        "trained_by": "train-source",
                        "data": opts.data_dir.display().to_string(),
                        "epoch": epoch + 1,
                        "val_l1_px": val_l1,
                        "seed": config.seed,
                    }),
                    ..base_meta.clone()
                },
            };
            model.save(&run.checkpoint())?;
            log.best_epoch = Some(epoch + 1);
            log.best_val_mean_l1_px = val_mean;
        }
        write_json(&run.log(), &log)?;
        let (model_bytes, optim_bytes) = trainer.state_bytes()?;
        write_bytes(&run.state_model(), &model_bytes)?;
        write_bytes(&run.state_optimizer(), &optim_bytes)?;
        write_json(
            &run.state_json(),
            &ResumeState {
                format: STATE_FORMAT.to_string(),
                epochs_done: epoch + 1,
                steps_done: trainer.steps_done(),
            },
        )?;
        on_epoch(&run, &log);
    }
    Ok(log)
}

/// Every training label (and its mirror image, with flip augmentation) must be one the codec
/// can encode (e.g. a vanishing point above the bottom row, row lines that cross the image):
/// checked before the first epoch, so that a bad label is reported with its frame, not as a
/// failed batch.
fn check_labels(
    codec: &HeatmapCodec,
    dataset: &Dataset,
    refs: &[ImageRef],
    flip: bool,
    width: u32,
) -> Result<(), TrainError> {
    for r in refs {
        let Some(kp) = r.keypoints else { continue };
        let mirrored = flip.then(|| flip_triple_horizontal(&kp, width));
        for (label, mirrored) in [(Some(kp), false), (mirrored, true)] {
            if let Some(Err(source)) = label.map(|l| codec.target_points(&l)) {
                return Err(TrainError::UnencodableLabel {
                    frame: dataset.frames[r.frame].id.clone(),
                    side: r.side,
                    mirrored,
                    source,
                });
            }
        }
    }
    Ok(())
}

fn status_line(loss: f64, last: Option<&EpochRecord>) -> String {
    match last.and_then(|r| r.val_l1_px) {
        Some([vp, l, r]) => format!("loss {loss:.4} | val L1 VP {vp:.1} L {l:.1} R {r:.1} px"),
        None => format!("loss {loss:.4}"),
    }
}

fn recompute_best(log: &mut TrainLog) {
    log.best_epoch = None;
    log.best_val_mean_l1_px = None;
    for r in &log.epochs {
        if let Some(v) = r.val_mean_l1_px
            && log.best_val_mean_l1_px.is_none_or(|b| v < b)
        {
            log.best_epoch = Some(r.epoch);
            log.best_val_mean_l1_px = Some(v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epoch_order_is_a_seeded_permutation_with_flips() {
        let a = epoch_order(50, 3, 0, true);
        assert_eq!(a, epoch_order(50, 3, 0, true));
        assert_ne!(a, epoch_order(50, 3, 1, true));
        assert_ne!(a, epoch_order(50, 4, 0, true));
        let mut idx: Vec<usize> = a.iter().map(|x| x.0).collect();
        idx.sort_unstable();
        assert_eq!(idx, (0..50).collect::<Vec<_>>());
        let flips = a.iter().filter(|x| x.1).count();
        assert!(flips > 10 && flips < 40, "{flips}");
        assert!(epoch_order(50, 3, 0, false).iter().all(|x| !x.1));
    }
}
