//! Two-stage self-supervised adaptation (AdaCropFollow, `adacrop adapt`) and its baselines.
//!
//! On the target's `adapt` split (stereo pairs, IMU roll, the target's own rig; never its
//! labels, except with `--method oracle`):
//! 1. **Gate + stage 1** ([`stage1`]): the source model predicts every pair; if the left/right VP
//!    disparity exceeds `gate.vp_disparity_px` on more than `gate.min_fraction` of the pairs,
//!    the decoder is trained on the stereo VP loss `|VP_left - VP_right|` (soft-argmax, batch
//!    of 64 pairs, AdamW with weight decay 0.01) plus a tether to the source VPs; otherwise
//!    stage 1 is skipped and the report says so with the fraction.
//! 2. **Stage 2** ([`stage2`]): for `stage2.iterations` iterations, predict all pairs, select
//!    pseudo-labels with the geometric prior (`PseudoLabeler::select`: attitude from the VP
//!    and roll, canonical intercepts, bounds, base width, stereo disparity, transfer to the
//!    mate), and fine-tune head + block 2 + block-1 batch norms on them with flip augmentation.
//!
//! Baselines ([`Method`]): `entropy` (stage 2 selects by heatmap confidence alone), `none`,
//! `oracle` (true labels). Run folder:
//!
//! ```text
//! runs/NAME/
//!   config.json        the resolved AdaptConfig (method included)
//!   checkpoint/        the adapted decoder (adacrop-model's checkpoint format): the kept step
//!                      (`stage2.keep`), until then the last good step
//!   report.json        AdaptReport, rewritten after every completed step
//!   table.md           before/after mean L1 per keypoint (with --eval)
//!   stage1.png, labels.png   plots (drawn by the CLI)
//!   state/progress.json, state/model/   resume point: the last completed step
//!   state/best/        the best-scored step so far (`stage2.keep = most_accepted`)
//! ```

pub mod config;
pub mod evidence;
pub mod report;
pub mod stage1;
pub mod stage2;

#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use adacrop_data::{Dataset, Progress, Side, Split, flip_triple_horizontal};
use adacrop_geometry::{KeypointTriple, PseudoLabeler};
use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_model::codec::{DecodedKeypoints, HeatmapCodec};
use adacrop_model::decoder::{KeypointDecoder, TrainableParts};
use adacrop_model::encoder::build_encoder;
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

pub use config::{AdabnScope, AdaptConfig, BorderReference, KeepRule, Method};
pub use evidence::{Evidence, EvidenceRule, StepDecision, Verdict};
pub use report::{
    AdaptReport, BorderCandidate, EvalPoint, GateDecision, IterationReport, KeptStep, LabelCounts,
    StepEvidence, StepFit, border_choice,
};
pub use stage2::{Sample, Selection, TargetPair};

use crate::config::{ImageSelection, ScheduleConfig, ScheduleKind};
use crate::error::TrainError;
use crate::features::{FeatureTable, ImageRef, load_images, split_images};
use crate::loss::weighted_heatmap_mse;
use crate::model::TrainedModel;
use crate::runlog::{RunInputs, dataset_sha256, read_json, write_json};
use crate::source::{INFERENCE_BATCH, epoch_order, validate};
use crate::trainer::Trainer;
use report::{REPORT_FORMAT, Stage1Report, Stage1Step, table_markdown};

/// Format tag of `state/progress.json`.
pub const PROGRESS_FORMAT: &str = "adacrop-adapt-state/1";

/// Paths of an adaptation run folder.
#[derive(Debug, Clone)]
pub struct AdaptRun {
    /// The folder.
    pub root: PathBuf,
}

impl AdaptRun {
    /// The run folder at `root` (nothing is created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    /// `inputs.json` ([`RunInputs`]: SHA-256 of the source weights, the target's and the
    /// evaluation set's `dataset.json`; checked by `--resume`).
    pub fn inputs(&self) -> PathBuf {
        self.root.join("inputs.json")
    }
    /// `config.json`.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.json")
    }
    /// `checkpoint/`.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }
    /// `report.json`.
    pub fn report(&self) -> PathBuf {
        self.root.join("report.json")
    }
    /// `table.md`.
    pub fn table(&self) -> PathBuf {
        self.root.join("table.md")
    }
    /// `stage1.png`.
    pub fn stage1_plot(&self) -> PathBuf {
        self.root.join("stage1.png")
    }
    /// `labels.png`.
    pub fn labels_plot(&self) -> PathBuf {
        self.root.join("labels.png")
    }
    /// `state/progress.json`.
    pub fn progress(&self) -> PathBuf {
        self.root.join("state").join("progress.json")
    }
    /// `state/model/` (checkpoint of the last completed step).
    pub fn state_model(&self) -> PathBuf {
        self.root.join("state").join("model")
    }
    /// `state/best/` (checkpoint of the best-scored step, `stage2.keep = most_accepted`).
    pub fn state_best(&self) -> PathBuf {
        self.root.join("state").join("best")
    }
}

/// `state/progress.json`: the last completed step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProgressState {
    /// Always [`PROGRESS_FORMAT`].
    pub format: String,
    /// Stage 1 is done (run or skipped).
    pub stage1_done: bool,
    /// Completed stage-2 iterations.
    pub iterations_done: usize,
    /// Stage 2 ended early (no pseudo-label): nothing is left to do.
    pub finished: bool,
    /// The last completed step, named as in the evaluations (`before`, `AdaBN`, `stage 1`,
    /// `iteration N`).
    #[serde(default)]
    pub last_step: String,
    /// `stage2.keep = most_accepted`: the best-scored step so far and its accepted images
    /// (its weights are in `state/best/`), and every score so far.
    #[serde(default)]
    pub best: Option<(String, usize)>,
    /// Every scored step: `(step, intercept labels accepted)`.
    #[serde(default)]
    pub scores: Vec<(String, usize)>,
}

/// How to run.
pub struct AdaptOptions<'a> {
    /// The source checkpoint (folder, or a run folder holding `checkpoint/`); only read.
    pub checkpoint: &'a Path,
    /// The target dataset folder (its `adapt` split is used).
    pub target: &'a Path,
    /// The run folder to create (or continue with `resume`).
    pub out: &'a Path,
    /// A labelled dataset whose `val` split is evaluated after every step.
    pub eval: Option<&'a Path>,
    /// Continue the run in `out` from its last completed step.
    pub resume: bool,
    /// Diagnostics: read the adapt split's labels to log each iteration's pseudo-label error
    /// (never used for selection or training). Off by default.
    pub diagnose_labels: bool,
    /// Progress.
    pub progress: &'a dyn Progress,
    /// Simulated kill: stop after this many completed steps (stage 1 is step 1, iteration k is
    /// step 1 + k), leaving a resumable run.
    pub stop_after_steps: Option<usize>,
}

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

fn model_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Model(e.to_string())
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
        return Err(TrainError::EmptySplit(format!(
            "{}: the `adapt` split has no frame",
            dir.display()
        )));
    }
    let stereo = pairs.iter().any(|p| p.right.is_some());
    let infer = default_device();
    let encoder = build_encoder(&model.meta.encoder_spec, &infer).map_err(model_err)?;
    model.check_encoder(&encoder.id())?;
    let images = load_images(&dataset, dir, &refs, progress)?;
    let image_refs: Vec<&image::RgbImage> = images.iter().collect();
    let table = FeatureTable::encode(
        encoder.as_ref(),
        &image_refs,
        true,
        INFERENCE_BATCH,
        &infer,
        progress,
    )?;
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
        return Err(TrainError::EmptySplit(format!(
            "--eval {}: the `val` split has no labelled image",
            dir.display()
        )));
    }
    let infer = default_device();
    let encoder = build_encoder(&model.meta.encoder_spec, &infer).map_err(model_err)?;
    model.check_encoder(&encoder.id())?;
    let images = load_images(&dataset, dir, &refs, progress)?;
    let image_refs: Vec<&image::RgbImage> = images.iter().collect();
    let table = FeatureTable::encode(
        encoder.as_ref(),
        &image_refs,
        false,
        INFERENCE_BATCH,
        &infer,
        progress,
    )?;
    Ok(PreparedEval { refs, table })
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
fn predict_items(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    table: &FeatureTable,
    items: &[(usize, bool)],
    device: &Device,
) -> Result<Vec<DecodedKeypoints>, TrainError> {
    let model = decoder.valid();
    let mut out = Vec::with_capacity(items.len());
    for chunk in items.chunks(INFERENCE_BATCH) {
        out.extend(
            codec
                .decode_batch(model.forward(table.batch(chunk, device)?))
                .map_err(model_err)?,
        );
    }
    Ok(out)
}

/// AdaBN: `decoder` with its batch norms' running statistics (those of `scope`) recomputed over
/// the features of rows `0..rows` (unflipped), in inference mode (the weights are unchanged).
fn recompute_batch_norm(
    decoder: &KeypointDecoder,
    table: &FeatureTable,
    rows: usize,
    scope: AdabnScope,
    device: &Device,
) -> Result<KeypointDecoder, TrainError> {
    let items: Vec<(usize, bool)> = (0..rows).map(|i| (i, false)).collect();
    let batches = items
        .chunks(INFERENCE_BATCH)
        .map(|chunk| table.batch(chunk, device))
        .collect::<Result<Vec<_>, _>>()?;
    // `valid()` runs the batch norms on their running statistics; `train()` restores gradient
    // tracking and training flags.
    let mut out = decoder
        .valid()
        .with_batch_norm_statistics_of(&batches)
        .train();
    if scope == AdabnScope::Block1 {
        out.block2 = decoder.block2.clone();
    }
    Ok(out)
}

/// The source model's soft predictions (points and entropies) of every row `0..rows`
/// (inference mode): the references of the stage-1 guards.
fn soft_references(
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    table: &FeatureTable,
    rows: usize,
    device: &Device,
) -> Result<Vec<stage1::SoftReference>, TrainError> {
    let model = decoder.valid();
    let items: Vec<(usize, bool)> = (0..rows).map(|i| (i, false)).collect();
    let mut out = Vec::with_capacity(rows);
    let to_vec = |t: burn::tensor::TensorData| {
        t.convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| model_err(format!("{e:?}")))
    };
    for chunk in items.chunks(INFERENCE_BATCH) {
        let (points, entropy) =
            stage1::soft_predictions(&model, codec, table.batch(chunk, device)?);
        let points = to_vec(points.into_data())?;
        let entropy = to_vec(entropy.into_data())?;
        out.extend(
            points
                .chunks(6)
                .zip(entropy.chunks(3))
                .map(|(p, e)| stage1::SoftReference {
                    points: [[p[0], p[1]], [p[2], p[3]], [p[4], p[5]]],
                    entropy: [e[0], e[1], e[2]],
                }),
        );
    }
    Ok(out)
}

fn stereo_predictions(
    pairs: &[TargetPair],
    predicted: &[DecodedKeypoints],
) -> Vec<(KeypointTriple, KeypointTriple)> {
    pairs
        .iter()
        .filter_map(|p| {
            p.right
                .map(|r| (predicted[p.left].keypoints, predicted[r].keypoints))
        })
        .collect()
}

fn std_u(points: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = points.filter(|x| x.is_finite()).collect();
    if v.len() < 2 {
        return 0.0;
    }
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
}

/// The whole command: load the source checkpoint, prepare target (and eval), adapt, write the run
/// folder. Returns the report.
pub fn adapt(
    config: &AdaptConfig,
    opts: &AdaptOptions<'_>,
    on_step: &mut dyn FnMut(&AdaptRun, &AdaptReport),
) -> Result<AdaptReport, TrainError> {
    config.validate()?;
    let t0 = Instant::now();
    let device = default_autodiff_device();
    let source = TrainedModel::load(opts.checkpoint, &device)?;
    let read_labels = config.method == Method::Oracle || opts.diagnose_labels;
    let target = prepare_target(&source, opts.target, read_labels, opts.progress)?;
    let encoding = t0.elapsed().as_secs_f64();
    let t_eval = Instant::now();
    let eval = opts
        .eval
        .map(|dir| prepare_eval(&source, dir, opts.progress))
        .transpose()?;
    let eval_seconds = t_eval.elapsed().as_secs_f64();
    let mut report = adapt_prepared(&source, &target, eval.as_ref(), config, opts, on_step)?;
    report.timings.insert("encoding".into(), encoding);
    *report.timings.entry("eval".into()).or_default() += eval_seconds;
    report
        .timings
        .insert("total".into(), t0.elapsed().as_secs_f64());
    write_json(&AdaptRun::new(opts.out).report(), &report)?;
    Ok(report)
}

struct Ctx<'a> {
    run: AdaptRun,
    source: &'a TrainedModel,
    target: &'a PreparedTarget,
    eval: Option<&'a PreparedEval>,
    config: &'a AdaptConfig,
    opts: &'a AdaptOptions<'a>,
    infer: Device,
    device: Device,
}

impl Ctx<'_> {
    fn rows(&self) -> usize {
        self.target.truth.len()
    }

    fn evaluate(
        &self,
        decoder: &KeypointDecoder,
        after: &str,
    ) -> Result<Option<EvalPoint>, TrainError> {
        let Some(e) = self.eval else {
            return Ok(None);
        };
        let acc = validate(decoder, &self.source.codec, &e.table, &e.refs, &self.infer)?;
        Ok(Some(EvalPoint {
            after: after.to_string(),
            mean_l1_px: acc.mean_l1(),
        }))
    }

    /// Record the label-free prior fit of `step`'s predictions on the adapt pairs (once per
    /// step); `predicted` when the caller already has them, else one prediction pass.
    fn record_fit(
        &self,
        labeler: &PseudoLabeler,
        decoder: &KeypointDecoder,
        predicted: Option<&[DecodedKeypoints]>,
        step: &str,
        report: &mut AdaptReport,
    ) -> Result<(), TrainError> {
        if report.prior_fit.iter().any(|f| f.step == step) {
            return Ok(());
        }
        let t = Instant::now();
        let owned;
        let predicted = match predicted {
            Some(p) => p,
            None => {
                owned = predict_rows(
                    decoder,
                    &self.source.codec,
                    &self.target.table,
                    self.rows(),
                    &self.infer,
                )?;
                &owned
            }
        };
        report.prior_fit.push(stage2::prior_fit(
            labeler,
            &self.target.pairs,
            predicted,
            step,
        ));
        *report.timings.entry("prior_fit".into()).or_default() += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// The label-free evidence of `decoder` on the adapt pairs (plain and mirrored predictions
    /// of every adapt image); recorded in `report.evidence` under `step` (once per step).
    fn evidence_of(
        &self,
        labeler: &PseudoLabeler,
        decoder: &KeypointDecoder,
        step: &str,
        report: &mut AdaptReport,
    ) -> Result<Evidence, TrainError> {
        if let Some(e) = report.evidence.iter().find(|e| e.step == step) {
            return Ok(e.evidence);
        }
        let t = Instant::now();
        let rows = self.rows();
        let items: Vec<(usize, bool)> = (0..rows)
            .map(|i| (i, false))
            .chain((0..rows).map(|i| (i, true)))
            .collect();
        let predicted = predict_items(
            decoder,
            &self.source.codec,
            &self.target.table,
            &items,
            &self.infer,
        )?;
        let width = self.source.codec.config().image_width;
        let (plain, flipped) = predicted.split_at(rows);
        let plain: Vec<KeypointTriple> = plain.iter().map(|p| p.keypoints).collect();
        let mirrored: Vec<KeypointTriple> = flipped
            .iter()
            .map(|p| flip_triple_horizontal(&p.keypoints, width))
            .collect();
        let e = evidence::evidence(labeler.prior(), &self.target.pairs, &plain, &mirrored);
        report.evidence.push(StepEvidence {
            step: step.to_string(),
            evidence: e,
            score: e.score(),
        });
        *report.timings.entry("evidence".into()).or_default() += t.elapsed().as_secs_f64();
        Ok(e)
    }

    /// Whether the run judges its steps by the evidence (`stage2.keep = evidence`, not for
    /// `oracle` or `none`).
    fn judges(&self) -> bool {
        self.config.stage2.keep == KeepRule::Evidence
            && !matches!(self.config.method, Method::Oracle | Method::None)
    }

    /// `keep = evidence`: judge `step` against the last kept step (`kept`, whose evidence is in
    /// the report), record the decision, and say whether the step is kept. Always `true` when
    /// the run does not judge.
    fn judge(
        &self,
        labeler: &PseudoLabeler,
        decoder: &KeypointDecoder,
        step: &str,
        kept: &str,
        report: &mut AdaptReport,
    ) -> Result<bool, TrainError> {
        let after = self.evidence_of(labeler, decoder, step, report)?;
        if !self.judges() {
            return Ok(true);
        }
        let before = report
            .evidence
            .iter()
            .find(|e| e.step == kept)
            .map(|e| e.evidence)
            .ok_or_else(|| {
                TrainError::RunFolder(format!(
                    "report.json has no evidence of the kept step `{kept}`"
                ))
            })?;
        let verdict = self.config.stage2.evidence.judge(&before, &after);
        report.notes.push(format!(
            "{step} {} ({} against {kept})",
            if verdict.kept { "kept" } else { "undone" },
            verdict.why
        ));
        let kept_now = verdict.kept;
        report.decisions.push(StepDecision {
            step: step.to_string(),
            predecessor: kept.to_string(),
            score_before: before.score(),
            score_after: after.score(),
            before,
            after,
            verdict,
        });
        Ok(kept_now)
    }

    fn trained(&self, decoder: &KeypointDecoder, step: &str) -> TrainedModel {
        let mut meta = self.source.meta.clone();
        meta.provenance = serde_json::json!({
            "trained_by": "adapt",
            "method": self.config.method.name(),
            "source_checkpoint": self.opts.checkpoint.display().to_string(),
            "source_provenance": self.source.meta.provenance,
            "target": self.opts.target.display().to_string(),
            "step": step,
            "seed": self.config.seed,
        });
        TrainedModel {
            decoder: decoder.valid(),
            codec: self.source.codec.clone(),
            meta,
        }
    }

    /// Commit a completed step: checkpoint, resume state, report.
    fn commit(
        &self,
        decoder: &KeypointDecoder,
        step: &str,
        state: ProgressState,
        report: &AdaptReport,
        kept: Option<(&KeypointDecoder, &str)>,
    ) -> Result<(), TrainError> {
        let model = self.trained(decoder, step);
        match kept {
            Some((k, k_step)) => self.trained(k, k_step).save(&self.run.checkpoint())?,
            None => model.save(&self.run.checkpoint())?,
        }
        model.save(&self.run.state_model())?;
        write_json(&self.run.report(), report)?;
        if let Some(parent) = self.run.progress().parent() {
            std::fs::create_dir_all(parent).map_err(|e| TrainError::io(parent, e))?;
        }
        write_json(&self.run.progress(), &state)?;
        if !report.eval.is_empty() {
            adacrop_data::write_atomic(&self.run.table(), table_markdown(report).as_bytes())
                .map_err(|e| TrainError::io(self.run.table(), e))?;
        }
        Ok(())
    }
}

/// Adapt with an already prepared target (the benchmark's entry point: features cached). Writes
/// the run folder `opts.out`; `on_step` runs after every completed step.
pub fn adapt_prepared(
    source: &TrainedModel,
    target: &PreparedTarget,
    eval: Option<&PreparedEval>,
    config: &AdaptConfig,
    opts: &AdaptOptions<'_>,
    on_step: &mut dyn FnMut(&AdaptRun, &AdaptReport),
) -> Result<AdaptReport, TrainError> {
    config.validate()?;
    let run = AdaptRun::new(opts.out);
    let ctx = Ctx {
        run: run.clone(),
        source,
        target,
        eval,
        config,
        opts,
        infer: default_device(),
        device: default_autodiff_device(),
    };
    let mut state = ProgressState {
        format: PROGRESS_FORMAT.to_string(),
        stage1_done: false,
        iterations_done: 0,
        finished: false,
        last_step: "before".to_string(),
        best: None,
        scores: Vec::new(),
    };
    let labeler = PseudoLabeler::new(&target.dataset.rig, config.stage2.tolerances)
        .map_err(|e| model_err(format!("target rig {}: {e}", opts.target.display())))?
        .with_rule(config.stage2.selection);
    let mut decoder = source.decoder.clone();
    let mut best: Option<KeypointDecoder> = None;
    let mut report;
    let mut inputs = vec![
        (
            "source checkpoint (--checkpoint)".to_string(),
            source.meta.weights_sha256.clone(),
        ),
        (
            "target (--target)".to_string(),
            dataset_sha256(opts.target)?,
        ),
    ];
    if let Some(eval) = opts.eval {
        inputs.push(("evaluation set (--eval)".to_string(), dataset_sha256(eval)?));
    }
    let inputs = RunInputs(inputs.into_iter().collect());
    if opts.resume {
        if !run.progress().is_file() {
            return Err(TrainError::RunFolder(format!(
                "{}: nothing to resume (no state/progress.json; start the run without --resume)",
                run.root.display()
            )));
        }
        let stored: AdaptConfig = read_json(&run.config())?;
        if stored != *config {
            return Err(TrainError::RunFolder(format!(
                "{}: the given config or method differs from the run's config.json; --resume continues with the run's own config",
                run.root.display()
            )));
        }
        inputs.record_or_check(&run.inputs(), true)?;
        state = read_json(&run.progress())?;
        report = read_json(&run.report())?;
        decoder = TrainedModel::load(&run.state_model(), &ctx.device)?.decoder;
        if state.best.is_some() {
            best = Some(TrainedModel::load(&run.state_best(), &ctx.device)?.decoder);
        }
    } else {
        if run.report().exists() || run.progress().exists() {
            return Err(TrainError::RunFolder(format!(
                "{}: already holds a run; use --resume to continue it or choose another --out",
                run.root.display()
            )));
        }
        std::fs::create_dir_all(&run.root).map_err(|e| TrainError::io(&run.root, e))?;
        write_json(&run.config(), config)?;
        inputs.record_or_check(&run.inputs(), false)?;
        report = AdaptReport {
            format: REPORT_FORMAT.to_string(),
            method: config.method.name().to_string(),
            source_checkpoint: opts.checkpoint.display().to_string(),
            target: opts.target.display().to_string(),
            pairs: target.pairs.len(),
            stereo: target.stereo,
            notes: Vec::new(),
            gate: None,
            stage1: None,
            iterations: Vec::new(),
            stopped: None,
            kept: None,
            eval: Vec::new(),
            prior_fit: Vec::new(),
            evidence: Vec::new(),
            decisions: Vec::new(),
            timings: BTreeMap::new(),
        };
        if !target.stereo {
            report.notes.push(
                "monocular target (no right images or no stereo baseline): stage 1 and the stereo \
                 disparity constraint are skipped"
                    .to_string(),
            );
        }
        // Until a step completes, the run's checkpoint is the source model itself.
        ctx.trained(&decoder, "source").save(&run.checkpoint())?;
        let t = Instant::now();
        if let Some(p) = ctx.evaluate(&decoder, "before")? {
            report.eval.push(p);
        }
        *report.timings.entry("eval".into()).or_default() += t.elapsed().as_secs_f64();
        ctx.record_fit(&labeler, &decoder, None, "before", &mut report)?;
        ctx.evidence_of(&labeler, &decoder, "before", &mut report)?;
    }
    let mut steps_this_call = 0usize;
    let stop_now = |n: usize| opts.stop_after_steps.is_some_and(|s| n >= s);

    // ---- Stage 1 (AdaBN first, where configured).
    if !state.stage1_done {
        // The source model, before AdaBN (`stage1.border_reference = source`).
        let pre_adabn = decoder.clone();
        if config.adabn != AdabnScope::Off && config.method != Method::None {
            let t = Instant::now();
            decoder = recompute_batch_norm(
                &decoder,
                &target.table,
                ctx.rows(),
                config.adabn,
                &ctx.infer,
            )?;
            report.notes.push(format!(
                "AdaBN ({}): batch-norm statistics recomputed over the {} target images",
                match config.adabn {
                    AdabnScope::All => "all batch norms",
                    _ => "block 1",
                },
                ctx.rows()
            ));
            report
                .timings
                .insert("adabn".into(), t.elapsed().as_secs_f64());
            let te = Instant::now();
            if let Some(p) = ctx.evaluate(&decoder, "AdaBN")? {
                report.eval.push(p);
            }
            *report.timings.entry("eval".into()).or_default() += te.elapsed().as_secs_f64();
            ctx.record_fit(&labeler, &decoder, None, "AdaBN", &mut report)?;
            if ctx.judge(&labeler, &decoder, "AdaBN", &state.last_step, &mut report)? {
                state.last_step = "AdaBN".to_string();
            } else {
                decoder = pre_adabn.clone();
            }
        }
        let before_stage1 = decoder.clone();
        let t = Instant::now();
        let s1 = run_stage1(
            &ctx,
            &labeler,
            &mut decoder,
            &pre_adabn,
            &state.last_step,
            &mut report,
        )?;
        let mut s1 = s1;
        s1.seconds = t.elapsed().as_secs_f64();
        let ran = s1.status == "ran";
        report.stage1 = Some(s1);
        report
            .timings
            .insert("stage1".into(), t.elapsed().as_secs_f64());
        if ran {
            let te = Instant::now();
            if let Some(p) = ctx.evaluate(&decoder, "stage 1")? {
                report.eval.push(p);
            }
            *report.timings.entry("eval".into()).or_default() += te.elapsed().as_secs_f64();
        }
        if ran {
            if ctx.judge(&labeler, &decoder, "stage 1", &state.last_step, &mut report)? {
                state.last_step = "stage 1".to_string();
            } else {
                decoder = before_stage1;
            }
        }
        state.stage1_done = true;
        if config.method == Method::None || config.stage2.iterations == 0 {
            state.finished = true;
        }
        ctx.commit(&decoder, "stage1", state.clone(), &report, None)?;
        on_step(&run, &report);
        steps_this_call += 1;
        if stop_now(steps_this_call) {
            return Ok(report);
        }
    }

    // ---- Stage 2.
    while !state.finished && state.iterations_done < config.stage2.iterations {
        let k = state.iterations_done + 1;
        let t = Instant::now();
        let predicted = predict_rows(
            &decoder,
            &source.codec,
            &target.table,
            ctx.rows(),
            &ctx.infer,
        )?;
        ctx.record_fit(
            &labeler,
            &decoder,
            Some(&predicted),
            &state.last_step,
            &mut report,
        )?;
        let mut selection = select(&ctx, &labeler, &predicted);
        let dropped = stage2::drop_unencodable(&mut selection, &source.codec);
        if dropped > 0 {
            report.notes.push(format!(
                "stage 2 iteration {k}: {dropped} selected image(s) dropped: the codec cannot \
                 encode their label (a row line that misses the image above the bottom row)"
            ));
        }
        if keeps_best(config) {
            score_step(
                &ctx,
                &mut state,
                &mut best,
                &decoder,
                selection.counts.accepted_intercepts(),
            )?;
        }
        if selection.samples.is_empty() {
            let msg = format!(
                "stage 2 iteration {k}: no pseudo-label accepted ({} pairs; rejections {:?}); stopping with the weights of the last completed step",
                selection.counts.pairs, selection.counts.rejections
            );
            report.stopped = Some(msg.clone());
            report.notes.push(msg);
            state.finished = true;
            let kept = best.as_ref().zip(state.best.as_ref().map(|b| b.0.as_str()));
            ctx.commit(
                &decoder,
                &format!("iteration {}", k - 1),
                state.clone(),
                &report,
                kept,
            )?;
            on_step(&run, &report);
            break;
        }
        let label_l1 = if opts.diagnose_labels {
            stage2::label_errors(&selection.samples, &target.truth)
        } else {
            None
        };
        let before_iteration = decoder.clone();
        let loss = match run_stage2_iteration(&ctx, &mut decoder, &selection.samples, k) {
            Ok(l) => l,
            Err(TrainError::NonFiniteLoss { step, value }) => {
                let msg = format!(
                    "stage 2 iteration {k}: the loss is not finite ({value}) at step {step}; aborted, {} holds the last good weights",
                    run.checkpoint().display()
                );
                report.stopped = Some(msg.clone());
                report.notes.push(msg.clone());
                write_json(&run.report(), &report)?;
                return Err(TrainError::RunFolder(msg));
            }
            Err(e) => return Err(e),
        };
        report.iterations.push(IterationReport {
            iteration: k,
            counts: selection.counts,
            loss,
            label_l1_px: label_l1,
            seconds: t.elapsed().as_secs_f64(),
        });
        *report.timings.entry("stage2".into()).or_default() += t.elapsed().as_secs_f64();
        let te = Instant::now();
        if let Some(p) = ctx.evaluate(&decoder, &format!("iteration {k}"))? {
            report.eval.push(p);
        }
        *report.timings.entry("eval".into()).or_default() += te.elapsed().as_secs_f64();
        state.iterations_done = k;
        let step = format!("iteration {k}");
        if ctx.judge(&labeler, &decoder, &step, &state.last_step, &mut report)? {
            state.last_step = step;
        } else {
            decoder = before_iteration;
            let msg = format!(
                "stage 2 stops after iteration {k}: undone by the evidence; the run keeps the weights after {}",
                state.last_step
            );
            report.stopped = Some(msg.clone());
            report.notes.push(msg);
            state.finished = true;
        }
        let kept = best.as_ref().zip(state.best.as_ref().map(|b| b.0.as_str()));
        ctx.commit(&decoder, &state.last_step, state.clone(), &report, kept)?;
        on_step(&run, &report);
        steps_this_call += 1;
        if stop_now(steps_this_call) {
            return Ok(report);
        }
    }
    if report.kept.is_none() && config.method != Method::None {
        ctx.record_fit(&labeler, &decoder, None, &state.last_step, &mut report)?;
        finish_keep(&ctx, &labeler, &mut state, &mut best, &decoder, &mut report)?;
    }
    Ok(report)
}

/// The method's pseudo-label selection over the target pairs' predictions.
fn select(ctx: &Ctx<'_>, labeler: &PseudoLabeler, predicted: &[DecodedKeypoints]) -> Selection {
    let (config, target) = (ctx.config, ctx.target);
    match config.method {
        Method::Geometric => stage2::select_geometric(labeler, &target.pairs, predicted),
        Method::Entropy => {
            stage2::select_confident(&target.pairs, predicted, config.entropy.min_confidence)
        }
        Method::Oracle => stage2::select_oracle(&target.pairs, &target.truth),
        Method::None => Selection::default(),
    }
}

/// Whether the run keeps its best-scored step (`stage2.keep = most_accepted`; never for
/// `oracle`, whose selection accepts every image whatever the weights).
fn keeps_best(config: &AdaptConfig) -> bool {
    config.stage2.keep == KeepRule::MostAccepted && config.method != Method::Oracle
}

/// Score the weights of the last completed step (`state.last_step`) by the number of images
/// the method's selection accepted with them; a strictly better score than the best so far
/// makes them the best (saved to `state/best/`).
fn score_step(
    ctx: &Ctx<'_>,
    state: &mut ProgressState,
    best: &mut Option<KeypointDecoder>,
    decoder: &KeypointDecoder,
    images: usize,
) -> Result<(), TrainError> {
    if state.scores.last().is_some_and(|s| s.0 == state.last_step) {
        return Ok(());
    }
    state.scores.push((state.last_step.clone(), images));
    if state.best.as_ref().is_none_or(|b| images > b.1) {
        state.best = Some((state.last_step.clone(), images));
        *best = Some(decoder.clone());
        ctx.trained(decoder, &state.last_step)
            .save(&ctx.run.state_best())?;
    }
    Ok(())
}

/// The end of stage 2: note an intercept that got no pseudo-label in any iteration; with
/// `stage2.keep = most_accepted`, score the final weights too (one more prediction and
/// selection) and write the best-scored step's weights to `checkpoint/`; record what was kept
/// in the report.
fn finish_keep(
    ctx: &Ctx<'_>,
    labeler: &PseudoLabeler,
    state: &mut ProgressState,
    best: &mut Option<KeypointDecoder>,
    decoder: &KeypointDecoder,
    report: &mut AdaptReport,
) -> Result<(), TrainError> {
    if let Some(note) =
        report::unlabelled_intercept_note(&report.iterations, ctx.config.stage2.flip)
        && !report.notes.contains(&note)
    {
        report.notes.push(note);
    }
    if !keeps_best(ctx.config) {
        report.kept = Some(KeptStep {
            step: state.last_step.clone(),
            labels_accepted: None,
            scores: state.scores.clone(),
        });
        write_json(&ctx.run.report(), report)?;
        return Ok(());
    }
    if !state.scores.iter().any(|s| s.0 == state.last_step) {
        let predicted = predict_rows(
            decoder,
            &ctx.source.codec,
            &ctx.target.table,
            ctx.rows(),
            &ctx.infer,
        )?;
        let labels = select(ctx, labeler, &predicted)
            .counts
            .accepted_intercepts();
        score_step(ctx, state, best, decoder, labels)?;
    }
    let (step, labels) = state
        .best
        .clone()
        .unwrap_or_else(|| (state.last_step.clone(), 0));
    report.kept = Some(KeptStep {
        step: step.clone(),
        labels_accepted: Some(labels),
        scores: state.scores.clone(),
    });
    if step != state.last_step {
        report.notes.push(format!(
            "kept the weights after {step} ({labels} intercept labels accepted; scores {:?})",
            state.scores
        ));
    }
    let kept = best.as_ref().map(|b| (b, step.as_str()));
    ctx.commit(decoder, &state.last_step, state.clone(), report, kept)?;
    Ok(())
}

/// The gate and stage 1; `decoder` is updated when stage 1 runs.
fn run_stage1(
    ctx: &Ctx<'_>,
    labeler: &PseudoLabeler,
    decoder: &mut KeypointDecoder,
    pre_adabn: &KeypointDecoder,
    kept: &str,
    report: &mut AdaptReport,
) -> Result<Stage1Report, TrainError> {
    let config = ctx.config;
    let codec = &ctx.source.codec;
    let target = ctx.target;
    let skipped = |status: String| Stage1Report {
        status,
        steps: Vec::new(),
        after: None,
        vp_spread_px: [0.0; 2],
        vp_shift_px: 0.0,
        border_candidates: Vec::new(),
        seconds: 0.0,
    };
    if !target.stereo {
        return Ok(skipped("skipped: monocular target".into()));
    }
    let predicted = predict_rows(decoder, codec, &target.table, ctx.rows(), &ctx.infer)?;
    let mut gate = stage1::gate(
        &stereo_predictions(&target.pairs, &predicted),
        config.gate.vp_disparity_px,
        config.gate.min_fraction,
    );
    let cam = &target.dataset.rig.camera;
    let horizon_band = stage1::horizon_band(
        cam.fy,
        cam.cy,
        target.dataset.rig.mount.tilt_down_deg,
        config.stage1.max_pitch_deg,
    );
    if let Some(limit) = config.gate.horizon_fraction {
        let rows: Vec<f64> = predicted
            .iter()
            .map(|p| p.keypoints.vanishing_point[1])
            .collect();
        let outside = stage1::outside_horizon_fraction(&rows, horizon_band);
        gate.outside_horizon_fraction = Some(outside);
        if !gate.adapt && gate.pairs > 0 && outside > limit {
            gate.adapt = true;
            report.notes.push(format!(
                "gate: the VPs agree between the views ({:.1} % of pairs over {} px) but {:.1} % of \
                 the VP rows lie outside the horizon band [{:.1}, {:.1}] px (more than {:.0} %): \
                 stage 1 runs",
                100.0 * gate.fraction,
                gate.threshold_px,
                100.0 * outside,
                horizon_band[0],
                horizon_band[1],
                100.0 * limit
            ));
        }
    }
    report.gate = Some(gate.clone());
    match config.method {
        Method::None => return Ok(skipped("skipped: method none".into())),
        Method::Oracle => {
            return Ok(skipped(
                "skipped: method oracle (stage 2 fine-tunes on the true labels)".into(),
            ));
        }
        _ => {}
    }
    if !gate.adapt {
        let msg = format!(
            "stage 1 skipped: {:.1} % of the pairs ({} of {}) have a VP disparity over {} px, not more than {:.0} %",
            100.0 * gate.fraction,
            gate.over_threshold,
            gate.pairs,
            gate.threshold_px,
            100.0 * gate.min_fraction
        );
        report.notes.push(msg.clone());
        return Ok(skipped(msg));
    }
    if config.stage1.steps == 0 {
        return Ok(skipped("skipped: stage1.steps is 0".into()));
    }
    let spread_before = std_u(
        target
            .pairs
            .iter()
            .map(|p| predicted[p.left].keypoints.vanishing_point[0]),
    );
    let adapted = soft_references(decoder, codec, &target.table, ctx.rows(), &ctx.infer)?;
    let candidates: &[BorderReference] = match config.stage1.border_reference {
        BorderReference::BestFit => &[BorderReference::Adapted, BorderReference::Source],
        BorderReference::Adapted => &[BorderReference::Adapted],
        BorderReference::Source => &[BorderReference::Source],
    };
    let judging = ctx.judges();
    let run_candidate = |reference: BorderReference,
                         protect: f64,
                         report: &mut AdaptReport|
     -> Result<Stage1Run, TrainError> {
        let mut references = adapted.clone();
        if reference == BorderReference::Source {
            let before_adabn =
                soft_references(pre_adabn, codec, &target.table, ctx.rows(), &ctx.infer)?;
            stage1::take_border_points(&mut references, &before_adabn);
        }
        let (model, steps) =
            train_stage1(ctx, decoder, &references, horizon_band, reference, protect)?;
        let predicted = predict_rows(&model, codec, &target.table, ctx.rows(), &ctx.infer)?;
        let label = if protect > 1.0 {
            format!("{}, intercepts protected", reference.name())
        } else {
            reference.name().to_string()
        };
        let name = format!("stage 1 ({label})");
        let fit = (candidates.len() > 1)
            .then(|| stage2::prior_fit(labeler, &target.pairs, &predicted, &name));
        let (worst_ratio, kept_by_evidence) = if judging {
            let after = ctx.evidence_of(labeler, &model, &name, report)?;
            let before = ctx.evidence_of(labeler, decoder, kept, report)?;
            let rule = &ctx.config.stage2.evidence;
            (
                Some(rule.worst_ratio(&before, &after)),
                rule.judge(&before, &after).kept,
            )
        } else {
            (None, true)
        };
        Ok(Stage1Run {
            model,
            steps,
            predicted,
            kept_by_evidence,
            candidate: BorderCandidate {
                border_reference: label,
                fit,
                worst_ratio,
                chosen: false,
            },
        })
    };
    let mut tried: Vec<Stage1Run> = Vec::new();
    for &reference in candidates {
        tried.push(run_candidate(reference, 1.0, report)?);
    }
    // Protection: where the evidence rejects every candidate (typically a VP that moved while an
    // intercept got worse), stage 1 runs once more from each border reference with the border
    // and intercept tethers `STAGE1_PROTECT` times stronger.
    if judging && !tried.iter().any(|t| t.kept_by_evidence) {
        report.notes.push(format!(
            "stage 1: every candidate worse on a keypoint by the evidence; running again with the \
             border and intercept tethers x{STAGE1_PROTECT}"
        ));
        for &reference in candidates {
            tried.push(run_candidate(reference, STAGE1_PROTECT, report)?);
        }
    }
    // With `stage2.keep = evidence`, the candidate whose worst keypoint changed least (or
    // improved most) by the evidence wins; otherwise the lowest median prior misfit. The first
    // candidate (`adapted`) on a tie or where nothing could be measured.
    let score = |c: &BorderCandidate| {
        c.worst_ratio
            .or_else(|| c.fit.as_ref().and_then(|f| f.median_px))
            .filter(|v| v.is_finite())
            .unwrap_or(f64::INFINITY)
    };
    let mut chosen = 0;
    for (i, t) in tried.iter().enumerate().skip(1) {
        if score(&t.candidate) < score(&tried[chosen].candidate) {
            chosen = i;
        }
    }
    tried[chosen].candidate.chosen = true;
    let border_candidates: Vec<BorderCandidate> = if tried.len() > 1 {
        tried.iter().map(|t| t.candidate.clone()).collect()
    } else {
        Vec::new()
    };
    if let Some(choice) = report::border_choice(&border_candidates) {
        report.notes.push(format!(
            "stage 1: border reference chosen by the label-free evidence: {choice}"
        ));
    }
    let Stage1Run {
        model,
        steps,
        predicted: after_pred,
        ..
    } = tried.swap_remove(chosen);
    *decoder = model;
    let after = stage1::gate(
        &stereo_predictions(&target.pairs, &after_pred),
        config.gate.vp_disparity_px,
        config.gate.min_fraction,
    );
    let spread_after = std_u(
        target
            .pairs
            .iter()
            .map(|p| after_pred[p.left].keypoints.vanishing_point[0]),
    );
    let shift: Vec<f64> = target
        .pairs
        .iter()
        .map(|p| {
            stage1::distance(
                predicted[p.left].keypoints.vanishing_point,
                after_pred[p.left].keypoints.vanishing_point,
            )
        })
        .filter(|d| d.is_finite())
        .collect();
    Ok(Stage1Report {
        status: "ran".into(),
        steps,
        border_candidates,
        after: Some(after),
        vp_spread_px: [spread_before, spread_after],
        vp_shift_px: shift.iter().sum::<f64>() / shift.len().max(1) as f64,
        seconds: 0.0,
    })
}

/// One stage-1 run of a border-reference candidate: the trained model, its step log, its
/// predictions on the adapt rows and its report entry.
struct Stage1Run {
    model: KeypointDecoder,
    steps: Vec<Stage1Step>,
    predicted: Vec<DecodedKeypoints>,
    /// Whether the evidence rule would keep it over the model stage 1 starts from (`true` when
    /// the run does not judge).
    kept_by_evidence: bool,
    candidate: BorderCandidate,
}

/// How much stronger the border and intercept tethers are in stage 1's protected run.
const STAGE1_PROTECT: f64 = 10.0;

/// Stage 1's optimiser steps from `start` with the tethers' `references` (one per feature
/// row); returns the trained model and the per-step log.
fn train_stage1(
    ctx: &Ctx<'_>,
    start: &KeypointDecoder,
    source: &[stage1::SoftReference],
    horizon_band: [f64; 2],
    reference: BorderReference,
    protect: f64,
) -> Result<(KeypointDecoder, Vec<Stage1Step>), TrainError> {
    let config = ctx.config;
    let codec = &ctx.source.codec;
    let target = ctx.target;
    let stereo: Vec<&TargetPair> = target.pairs.iter().filter(|p| p.right.is_some()).collect();
    let n = stereo.len();
    let batch = config.stage1.batch_pairs.min(n).max(1);
    let per_epoch = n.div_ceil(batch);
    let s1 = &config.stage1;
    let mut trainer = Trainer::new(
        start
            .clone()
            .with_trainable(TrainableParts::from(s1.parts))
            .with_batch_statistics(s1.batch_statistics),
        &s1.optimizer,
        s1.schedule,
        s1.steps,
    );
    let mut steps = Vec::with_capacity(s1.steps);
    ctx.opts.progress.start(
        s1.steps as u64,
        &format!("stage 1 (stereo VP, border reference {})", reference.name()),
    );
    for step in 0..s1.steps {
        let order = epoch_order(n, config.seed, step / per_epoch, false);
        let chunk: Vec<usize> = order
            .chunks(batch)
            .nth(step % per_epoch)
            .map(|c| c.iter().map(|x| x.0).collect())
            .unwrap_or_default();
        let left_rows: Vec<usize> = chunk.iter().map(|&i| stereo[i].left).collect();
        let right_rows: Vec<usize> = chunk.iter().filter_map(|&i| stereo[i].right).collect();
        let li: Vec<(usize, bool)> = left_rows.iter().map(|&r| (r, false)).collect();
        let ri: Vec<(usize, bool)> = right_rows.iter().map(|&r| (r, false)).collect();
        let fl = target.table.batch(&li, &ctx.device)?;
        let fr = target.table.batch(&ri, &ctx.device)?;
        let sl: Vec<stage1::SoftReference> = left_rows.iter().map(|&r| source[r]).collect();
        let sr: Vec<stage1::SoftReference> = right_rows.iter().map(|&r| source[r]).collect();
        let weights = stage1::Stage1Weights {
            tether: s1.tether_weight,
            sharpness: s1.sharpness_weight,
            border_tether: s1.border_tether_weight * protect,
            intercept_tether: s1.intercept_tether_weight * protect,
            horizon: s1.horizon_weight,
            horizon_band,
        };
        let mut terms = None;
        let loss = trainer
            .step(|m| {
                let l = stage1::stage1_loss(m, codec, fl, fr, &sl, &sr, weights);
                terms = Some((
                    l.disparity.detach(),
                    l.tether.detach(),
                    l.sharpness.detach(),
                    l.border_tether.detach(),
                    l.horizon.detach(),
                    l.intercept_tether.detach(),
                    l.pair_disparity,
                ));
                l.total
            })
            .map_err(|e| match e {
                TrainError::NonFiniteLoss { step, value } => TrainError::RunFolder(format!(
                    "stage 1: the loss is not finite ({value}) at step {step}; aborted; the run's checkpoint/ keeps the last good (source) weights"
                )),
                other => other,
            })?;
        let (disparity, tether, sharpness, border, horizon, intercepts, per_pair) =
            terms.ok_or(TrainError::NothingToTrain)?;
        let per_pair: Vec<f32> = per_pair
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| model_err(format!("{e:?}")))?;
        let over = per_pair
            .iter()
            .filter(|d| !(f64::from(**d) <= config.gate.vp_disparity_px))
            .count();
        steps.push(Stage1Step {
            step: step + 1,
            loss,
            disparity_px: f64::from(disparity.into_scalar::<f32>()),
            tether_px: f64::from(tether.into_scalar::<f32>()),
            sharpness_nats: f64::from(sharpness.into_scalar::<f32>()),
            border_tether_px: f64::from(border.into_scalar::<f32>()),
            horizon_px: f64::from(horizon.into_scalar::<f32>()),
            intercept_tether_px: f64::from(intercepts.into_scalar::<f32>()),
            fraction_over_threshold: over as f64 / per_pair.len().max(1) as f64,
        });
        ctx.opts.progress.inc(1);
        ctx.opts.progress.status(&format!("loss {loss:.3}"));
    }
    ctx.opts.progress.finish();
    Ok((trainer.into_model(), steps))
}

/// One stage-2 fine-tuning pass over `samples`; returns the mean loss per epoch.
fn run_stage2_iteration(
    ctx: &Ctx<'_>,
    decoder: &mut KeypointDecoder,
    samples: &[Sample],
    iteration: usize,
) -> Result<Vec<f64>, TrainError> {
    let s2 = &ctx.config.stage2;
    let codec = &ctx.source.codec;
    let width = codec.config().image_width;
    let n = samples.len();
    let per_epoch = n.div_ceil(s2.batch_size);
    let mut trainer = Trainer::new(
        decoder
            .clone()
            .with_trainable(TrainableParts::from(s2.parts))
            .with_batch_statistics(s2.batch_statistics),
        &s2.optimizer,
        ScheduleConfig {
            kind: ScheduleKind::Constant,
            warmup_fraction: 0.0,
            min_lr_ratio: 1.0,
        },
        per_epoch * s2.epochs_per_iteration,
    );
    let seed = ctx.config.seed ^ (iteration as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    let mut losses = Vec::with_capacity(s2.epochs_per_iteration);
    ctx.opts.progress.start(
        (per_epoch * s2.epochs_per_iteration) as u64,
        &format!("stage 2 iteration {iteration} ({n} images)"),
    );
    for epoch in 0..s2.epochs_per_iteration {
        let order = epoch_order(n, seed, epoch, s2.flip);
        let mut sum = 0.0;
        for chunk in order.chunks(s2.batch_size) {
            let items: Vec<(usize, bool)> =
                chunk.iter().map(|&(i, f)| (samples[i].row, f)).collect();
            let labels: Vec<KeypointTriple> = chunk
                .iter()
                .map(|&(i, f)| {
                    if f {
                        flip_triple_horizontal(&samples[i].label, width)
                    } else {
                        samples[i].label
                    }
                })
                .collect();
            // Keypoints the selection did not label (a masked-out intercept) get weight 0.
            let mask: Vec<f32> = chunk
                .iter()
                .flat_map(|&(i, f)| {
                    let m = if f {
                        samples[i].flipped_mask()
                    } else {
                        samples[i].mask
                    };
                    m.map(f32::from)
                })
                .collect();
            let features = ctx.target.table.batch(&items, &ctx.device)?;
            let (targets, weights) = codec
                .encode_batch(&labels, &ctx.device)
                .map_err(model_err)?;
            let mask = Tensor::<2>::from_data(TensorData::new(mask, [chunk.len(), 3]), &ctx.device);
            let weights = weights * mask;
            sum += trainer.step(|m| weighted_heatmap_mse(m.forward(features), targets, weights))?;
            ctx.opts.progress.inc(1);
        }
        losses.push(sum / per_epoch as f64);
        ctx.opts
            .progress
            .status(&format!("loss {:.4}", sum / per_epoch as f64));
    }
    ctx.opts.progress.finish();
    *decoder = trainer.into_model();
    Ok(losses)
}
