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
//! 3. **Keep rule** (`stage2.keep = evidence`, [`evidence`]): every step (AdaBN, stage 1, each
//!    iteration) is judged against the last kept one by the label-free evidence, and undone
//!    when any keypoint's evidence got worse. With `stage2.evidence.vp_transfer` and
//!    `intercept_transfer`, an undone step whose VP or one of whose intercepts was better by
//!    that keypoint's own evidence may give it at the end; with `hold_unimproved`, a kept step
//!    whose score for a keypoint rose (within the slack) does not get that keypoint, which
//!    stays at its weights before the step. The kept model is composed with those keypoints
//!    (step `transfer`), kept when each is as the evidence says.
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
//!   state/vp/, state/left/, state/right/
//!                      the undone step that may give that keypoint (`stage2.evidence`'s
//!                      `vp_transfer`, `intercept_transfer`)
//!   state/held-vp/, state/held-left/, state/held-right/
//!                      the weights a keypoint is held at (`hold_unimproved`)
//! ```

mod adabn;
pub mod config;
pub mod evidence;
mod keep;
pub use keep::model_evidence;
pub mod report;
pub mod run;
pub mod stage1;
pub mod stage2;
mod target;

#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use adacrop_data::Progress;
use adacrop_geometry::PseudoLabeler;
use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_model::codec::DecodedKeypoints;
use adacrop_model::decoder::{BatchNormScope, KeypointDecoder};
use burn::module::Module;
use burn::tensor::Device;

pub use config::{AdabnScope, AdaptConfig, BorderReference, KeepRule, Method};
pub use evidence::{Evidence, EvidenceRule, KEYPOINTS, Part, StepDecision, TransferTry, Verdict};
pub use report::{
    AdaptReport, BorderCandidate, EvalPoint, GateDecision, IterationReport, KeptStep, LabelCounts,
    Stage1Skip, Stage1Status, StepEvidence, StepFit, border_choice,
};
pub use run::{AdaptRun, PROGRESS_FORMAT, ProgressState, Step, UnknownStep};
pub use stage2::{Sample, Selection, TargetPair};
pub use target::{PreparedEval, PreparedTarget, predict_rows, prepare_eval, prepare_target};

use crate::error::{RunFolderError, TrainError};
use crate::model::TrainedModel;
use crate::runlog::{RunInputs, dataset_sha256, read_json, write_json};
use crate::source::validate;
use adabn::recompute_batch_norm;
use keep::{finish_keep, keeps_best, score_step};
use report::{REPORT_FORMAT, table_markdown};
use stage1::run_stage1;
use stage2::{run_stage2_iteration, select};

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
    refuse_composed(&source, opts.checkpoint)?;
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
        after: Step,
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

    /// Evaluate `decoder` on `--eval` (when given) as `step`, into the report, timed.
    fn evaluate_into(
        &self,
        decoder: &KeypointDecoder,
        step: Step,
        report: &mut AdaptReport,
    ) -> Result<(), TrainError> {
        let t = Instant::now();
        if let Some(p) = self.evaluate(decoder, step)? {
            report.eval.push(p);
        }
        *report.timings.entry("eval".into()).or_default() += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Record the label-free prior fit of `step`'s predictions on the adapt pairs (once per
    /// step); `predicted` when the caller already has them, else one prediction pass.
    fn record_fit(
        &self,
        labeler: &PseudoLabeler,
        decoder: &KeypointDecoder,
        predicted: Option<&[DecodedKeypoints]>,
        step: Step,
        report: &mut AdaptReport,
    ) -> Result<(), TrainError> {
        let step = step.to_string();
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
            &step,
        ));
        *report.timings.entry("prior_fit".into()).or_default() += t.elapsed().as_secs_f64();
        Ok(())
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

/// The geometric prior's pseudo-label test of `target` (its rig, at `dir`) as `config` sets it.
pub fn target_labeler(
    target: &PreparedTarget,
    dir: &Path,
    config: &AdaptConfig,
) -> Result<PseudoLabeler, TrainError> {
    Ok(
        PseudoLabeler::new(&target.dataset.rig, config.stage2.tolerances)
            .map_err(|source| TrainError::TargetRig {
                path: dir.to_path_buf(),
                source,
            })?
            .with_rule(config.stage2.selection),
    )
}

/// A composed model (a keypoint from another trunk) is not trained further.
fn refuse_composed(source: &TrainedModel, path: &Path) -> Result<(), TrainError> {
    if source.decoder.is_composed() {
        return Err(TrainError::ComposedSource {
            path: path.to_path_buf(),
        });
    }
    Ok(())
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
    refuse_composed(source, opts.checkpoint)?;
    let ctx = Ctx {
        run: AdaptRun::new(opts.out),
        source,
        target,
        eval,
        config,
        opts,
        infer: default_device(),
        device: default_autodiff_device(),
    };
    let labeler = target_labeler(target, opts.target, config)?;
    let mut run = if opts.resume {
        Running::resume(&ctx, labeler)?
    } else {
        Running::start(&ctx, labeler)?
    };
    let mut steps_this_call = 0usize;
    let mut completed = |run: &Running<'_>| {
        on_step(&ctx.run, &run.report);
        steps_this_call += 1;
        opts.stop_after_steps.is_some_and(|s| steps_this_call >= s)
    };
    if !run.state.stage1_done {
        run.adabn_and_stage1()?;
        if completed(&run) {
            return Ok(run.report);
        }
    }
    while !run.state.finished && run.state.iterations_done < config.stage2.iterations {
        run.stage2_iteration()?;
        // A simulated kill after the last step still leaves `finish` to the resumed run.
        if completed(&run) && !run.state.finished {
            return Ok(run.report);
        }
    }
    run.finish()?;
    Ok(run.report)
}

/// A run in progress: its resume state, its report, the current weights and (`stage2.keep =
/// most_accepted`) the best-scored ones.
struct Running<'a> {
    ctx: &'a Ctx<'a>,
    labeler: PseudoLabeler,
    state: ProgressState,
    report: AdaptReport,
    decoder: KeypointDecoder,
    best: Option<KeypointDecoder>,
    /// `stage2.evidence`'s transfers: per keypoint (VP, left, right), the weights of the undone
    /// step that may give it at the end.
    donors: [Option<KeypointDecoder>; 3],
    /// `stage2.evidence.hold_unimproved`: per keypoint, the weights it is held at.
    held: [Option<KeypointDecoder>; 3],
}

/// A composition tried by a transfer ([`Running::compose`]).
struct Composition {
    decoder: KeypointDecoder,
    /// Where each keypoint (VP, left, right) comes from.
    parts: [Part; 3],
    /// The step each keypoint comes from.
    from: [Step; 3],
}

impl Composition {
    /// What it takes from elsewhere, in words (`the VP of stage 1 (undone), ...`).
    fn given(&self) -> String {
        (0..3)
            .filter_map(|k| {
                let how = match self.parts[k] {
                    Part::Kept => return None,
                    Part::Held => "held",
                    Part::Donor { .. } => "undone",
                };
                Some(format!("the {} of {} ({how})", KEYPOINTS[k], self.from[k]))
            })
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// After a failed transfer try: the top layer of each keypoint that failed is not used again (a
/// donor's keypoint falls back to its held weights or the kept model's, held weights to the kept
/// model's). Returns whether anything was dropped.
fn drop_failed(
    parts: [Part; 3],
    passed: [bool; 3],
    use_held: &mut [bool; 3],
    use_donor: &mut [bool; 3],
) -> bool {
    let mut dropped = false;
    for k in (0..3).filter(|&k| !passed[k]) {
        match parts[k] {
            Part::Donor { .. } => use_donor[k] = false,
            Part::Held => use_held[k] = false,
            Part::Kept => continue,
        }
        dropped = true;
    }
    dropped
}

impl<'a> Running<'a> {
    /// What `inputs.json` records: the source weights', the target's and the eval set's hashes.
    fn inputs(ctx: &Ctx<'_>) -> Result<RunInputs, TrainError> {
        let opts = ctx.opts;
        let mut inputs = vec![
            (
                "source checkpoint (--checkpoint)".to_string(),
                ctx.source.meta.weights_sha256.clone(),
            ),
            (
                "target (--target)".to_string(),
                dataset_sha256(opts.target)?,
            ),
        ];
        if let Some(eval) = opts.eval {
            inputs.push(("evaluation set (--eval)".to_string(), dataset_sha256(eval)?));
        }
        Ok(RunInputs(inputs.into_iter().collect()))
    }

    /// A new run folder: config, inputs, the source as the checkpoint, the source model's
    /// evaluation, prior fit and evidence.
    fn start(ctx: &'a Ctx<'a>, labeler: PseudoLabeler) -> Result<Self, TrainError> {
        let (run, config, target) = (&ctx.run, ctx.config, ctx.target);
        if run.report().exists() || run.progress().exists() {
            return Err(TrainError::run_folder(
                &run.root,
                RunFolderError::AlreadyHoldsRun,
            ));
        }
        std::fs::create_dir_all(&run.root).map_err(|e| TrainError::io(&run.root, e))?;
        write_json(&run.config(), config)?;
        Self::inputs(ctx)?.record_or_check(&run.inputs(), false)?;
        let mut report = AdaptReport {
            format: REPORT_FORMAT.to_string(),
            method: config.method,
            source_checkpoint: ctx.opts.checkpoint.display().to_string(),
            target: ctx.opts.target.display().to_string(),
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
            transfer: Vec::new(),
            timings: BTreeMap::new(),
        };
        if !target.stereo {
            report.notes.push(
                "monocular target (no right images or no stereo baseline): stage 1 and the stereo \
                 disparity constraint are skipped"
                    .to_string(),
            );
        }
        let decoder = ctx.source.decoder.clone();
        // Until a step completes, the run's checkpoint is the source model itself.
        ctx.trained(&decoder, "source").save(&run.checkpoint())?;
        ctx.evaluate_into(&decoder, Step::Before, &mut report)?;
        ctx.record_fit(&labeler, &decoder, None, Step::Before, &mut report)?;
        ctx.evidence_of(&labeler, &decoder, &Step::Before.to_string(), &mut report)?;
        Ok(Self {
            ctx,
            labeler,
            state: ProgressState {
                format: PROGRESS_FORMAT.to_string(),
                stage1_done: false,
                iterations_done: 0,
                finished: false,
                last_step: Step::Before,
                best: None,
                scores: Vec::new(),
                vp_donor: None,
                left_donor: None,
                right_donor: None,
                held: [None; 3],
            },
            report,
            decoder,
            best: None,
            donors: [None, None, None],
            held: [None, None, None],
        })
    }

    /// Continue the run in the folder from its last completed step (same config and inputs).
    fn resume(ctx: &'a Ctx<'a>, labeler: PseudoLabeler) -> Result<Self, TrainError> {
        let run = &ctx.run;
        if !run.progress().is_file() {
            return Err(TrainError::run_folder(
                &run.root,
                RunFolderError::NothingToResume {
                    state: "state/progress.json",
                },
            ));
        }
        let stored: AdaptConfig = read_json(&run.config())?;
        if stored != *ctx.config {
            return Err(TrainError::run_folder(
                &run.root,
                RunFolderError::AdaptConfigDiffers,
            ));
        }
        Self::inputs(ctx)?.record_or_check(&run.inputs(), true)?;
        let state: ProgressState = read_json(&run.progress())?;
        let best = match state.best {
            Some(_) => Some(TrainedModel::load(&run.state_best(), &ctx.device)?.decoder),
            None => None,
        };
        let mut donors = [None, None, None];
        let mut held = [None, None, None];
        for k in 0..3 {
            if state.donor(k).is_some() {
                donors[k] = Some(TrainedModel::load(&run.state_donor(k), &ctx.device)?.decoder);
            }
            if state.held[k].is_some() {
                held[k] = Some(TrainedModel::load(&run.state_held(k), &ctx.device)?.decoder);
            }
        }
        Ok(Self {
            ctx,
            labeler,
            report: read_json(&run.report())?,
            decoder: TrainedModel::load(&run.state_model(), &ctx.device)?.decoder,
            state,
            best,
            donors,
            held,
        })
    }

    /// Commit the completed step (checkpoint, resume state, report), `step` naming the weights.
    fn commit(&self, step: &str) -> Result<(), TrainError> {
        let best_step = self.state.best.map(|b| b.0.to_string());
        let kept = self.best.as_ref().zip(best_step.as_deref());
        self.ctx
            .commit(&self.decoder, step, self.state.clone(), &self.report, kept)
    }

    /// AdaBN (where configured), then the gate and stage 1; each judged by the keep rule.
    fn adabn_and_stage1(&mut self) -> Result<(), TrainError> {
        let (ctx, config) = (self.ctx, self.ctx.config);
        // The source model, before AdaBN (`stage1.border_reference = source`).
        let pre_adabn = self.decoder.clone();
        if let Some(scope) = config.adabn.batch_norms()
            && config.method != Method::None
        {
            let t = Instant::now();
            let adapted = recompute_batch_norm(
                &self.decoder,
                &ctx.target.table,
                ctx.rows(),
                scope,
                &ctx.infer,
            )?;
            self.report.notes.push(format!(
                "AdaBN ({}): batch-norm statistics recomputed over the {} target images",
                match scope {
                    BatchNormScope::All => "all batch norms",
                    BatchNormScope::Block1 => "block 1",
                },
                ctx.rows()
            ));
            self.report
                .timings
                .insert("adabn".into(), t.elapsed().as_secs_f64());
            ctx.evaluate_into(&adapted, Step::AdaBn, &mut self.report)?;
            ctx.record_fit(&self.labeler, &adapted, None, Step::AdaBn, &mut self.report)?;
            self.keep_or_undo(adapted, Step::AdaBn)?;
        }
        let t = Instant::now();
        let mut stage1_model = self.decoder.clone();
        let mut s1 = run_stage1(
            ctx,
            &self.labeler,
            &mut stage1_model,
            &pre_adabn,
            self.state.last_step,
            &mut self.report,
        )?;
        s1.seconds = t.elapsed().as_secs_f64();
        let ran = s1.status == Stage1Status::Ran;
        self.report.stage1 = Some(s1);
        self.report
            .timings
            .insert("stage1".into(), t.elapsed().as_secs_f64());
        if ran {
            ctx.evaluate_into(&stage1_model, Step::Stage1, &mut self.report)?;
            self.keep_or_undo(stage1_model, Step::Stage1)?;
        }
        self.state.stage1_done = true;
        if config.method == Method::None || config.stage2.iterations == 0 {
            self.state.finished = true;
        }
        self.ctx.commit(
            &self.decoder,
            "stage1",
            self.state.clone(),
            &self.report,
            None,
        )
    }

    /// The keep rule on a completed step's weights: they become the current ones (and
    /// `state.last_step`) when kept; otherwise the current ones stay. Returns whether kept.
    fn keep_or_undo(&mut self, candidate: KeypointDecoder, step: Step) -> Result<bool, TrainError> {
        let kept = self.ctx.judge(
            &self.labeler,
            &candidate,
            step,
            self.state.last_step,
            &mut self.report,
        )?;
        if kept {
            self.hold_unimproved(step)?;
            self.decoder = candidate;
            self.state.last_step = step;
        } else {
            self.consider_donor(candidate, step)?;
        }
        Ok(kept)
    }

    /// `hold_unimproved`, for a step about to be kept: each keypoint whose score the step raised
    /// against the weights the keypoint has now ([`EvidenceRule::holds`]) stays held at them
    /// (saved to `state/held-*/` when they are the current ones); every other keypoint is the
    /// step's from now on.
    fn hold_unimproved(&mut self, step: Step) -> Result<(), TrainError> {
        let rule = self.ctx.config.stage2.evidence;
        if !self.ctx.judges() || !rule.hold_unimproved {
            return Ok(());
        }
        let Some(after) = self.evidence(step) else {
            return Ok(());
        };
        for (k, keypoint) in KEYPOINTS.iter().enumerate() {
            let now = self.state.held[k].unwrap_or(self.state.last_step);
            let Some(held) = self.evidence(now) else {
                continue;
            };
            if !rule.holds(k, &held, &after) {
                self.state.held[k] = None;
                self.held[k] = None;
                continue;
            }
            self.report.notes.push(format!(
                "{keypoint} held at {now}: {step} did not improve it by the evidence (score \
                 {:.1} -> {:.1} px); the run gives it from {now} at the end",
                held.score()[k],
                after.score()[k]
            ));
            if self.state.held[k].is_none() {
                self.ctx
                    .trained(&self.decoder, &now.to_string())
                    .save(&self.ctx.run.state_held(k))?;
                self.state.held[k] = Some(now);
                self.held[k] = Some(self.decoder.clone());
            }
        }
        Ok(())
    }

    /// `vp_transfer`, `intercept_transfer`: an undone step becomes the donor of each keypoint
    /// that is better by that keypoint's evidence than its predecessor's ([`EvidenceRule::donor`])
    /// and ranks before the donor so far ([`EvidenceRule::donor_rank`]; its weights saved to
    /// `state/vp/`, `state/left/` or `state/right/`; the resume state is committed with the
    /// step).
    fn consider_donor(&mut self, candidate: KeypointDecoder, step: Step) -> Result<(), TrainError> {
        let rule = self.ctx.config.stage2.evidence;
        if !self.ctx.judges() || step == Step::Transfer {
            return Ok(());
        }
        let (Some(kept), Some(given)) = (self.evidence(self.state.last_step), self.evidence(step))
        else {
            return Ok(());
        };
        for k in 0..3 {
            let beats_donor = match self.state.donor(k).and_then(|d| self.evidence(d)) {
                Some(donor) => matches!(
                    (EvidenceRule::donor_rank(k, &given), EvidenceRule::donor_rank(k, &donor)),
                    (Some(a), Some(b)) if a < b
                ),
                None => true,
            };
            if rule.donor(k, &kept, &given) && beats_donor {
                self.ctx
                    .trained(&candidate, &step.to_string())
                    .save(&self.ctx.run.state_donor(k))?;
                self.state.set_donor(k, step);
                self.donors[k] = Some(candidate.clone());
            }
        }
        Ok(())
    }

    /// The recorded evidence of `step`.
    fn evidence(&self, step: Step) -> Option<Evidence> {
        let name = step.to_string();
        self.report
            .evidence
            .iter()
            .find(|e| e.step == name)
            .map(|e| e.evidence)
    }

    /// The kept model (`kept_step`, evidence `kept`) composed with each keypoint's held weights
    /// (where `use_held`) and then its donor's (where `use_donor`, and the donor's keypoint is
    /// still better by its evidence than the weights it would replace, held or kept;
    /// [`KeypointDecoder::with_keypoint_of`]); `None` when nothing is given. A donor that is
    /// not better is noted once.
    fn compose(
        &mut self,
        kept_step: Step,
        kept: Evidence,
        use_held: [bool; 3],
        use_donor: [bool; 3],
    ) -> Option<Composition> {
        let rule = self.ctx.config.stage2.evidence;
        let mut decoder = self.decoder.clone();
        let mut parts = [Part::Kept; 3];
        let mut from = [kept_step; 3];
        let mut notes = Vec::new();
        for k in 0..3 {
            let keypoint = KEYPOINTS[k];
            // The weights the keypoint has: held ones, else the kept model's.
            let mut has = (kept_step, kept);
            if use_held[k]
                && let (Some(step), Some(held)) = (self.state.held[k], self.held[k].as_ref())
                && let (Some(evidence), Some(with)) =
                    (self.evidence(step), decoder.with_keypoint_of(k, held))
            {
                decoder = with;
                parts[k] = Part::Held;
                from[k] = step;
                has = (step, evidence);
            }
            if !use_donor[k] {
                continue;
            }
            let (Some(step), Some(donor)) = (self.state.donor(k), self.donors[k].as_ref()) else {
                continue;
            };
            let Some(evidence) = self.evidence(step) else {
                continue;
            };
            if !rule.donor(k, &has.1, &evidence) {
                notes.push(format!(
                    "{keypoint} not transferred: the {keypoint} of {step} is not better by the \
                     evidence than that of {}",
                    has.0
                ));
                continue;
            }
            if let Some(with) = decoder.with_keypoint_of(k, donor) {
                decoder = with;
                parts[k] = Part::Donor { replaces: has.1 };
                from[k] = step;
            }
        }
        for note in notes {
            if !self.report.notes.contains(&note) {
                self.report.notes.push(note);
            }
        }
        parts
            .iter()
            .any(|p| *p != Part::Kept)
            .then_some(Composition {
                decoder,
                parts,
                from,
            })
    }

    /// `vp_transfer`, `intercept_transfer`, `hold_unimproved`, at the end of the run: compose
    /// the kept model with what its keypoints may take from elsewhere ([`Self::compose`]),
    /// measure the composition's evidence and judge it against the kept model
    /// ([`EvidenceRule::judge_transfer`]). A composition that fails is composed again without
    /// the parts that failed (a donor's keypoint falls back to its held weights or the kept
    /// model's, held weights to the kept model's) while any part is left; the last one tried
    /// is evaluated, recorded as step `transfer` and committed, kept or not (once per run: a
    /// resumed run does not judge it again).
    fn transfer(&mut self) -> Result<(), TrainError> {
        let ctx = self.ctx;
        let rule = ctx.config.stage2.evidence;
        let name = Step::Transfer.to_string();
        if !ctx.judges() || self.report.decisions.iter().any(|d| d.step == name) {
            return Ok(());
        }
        let kept_step = self.state.last_step;
        let Some(kept) = self.evidence(kept_step) else {
            return Ok(());
        };
        self.report.transfer.clear();
        let (mut use_held, mut use_donor) = ([true; 3], [true; 3]);
        let Some(mut tried) = self.compose(kept_step, kept, use_held, use_donor) else {
            return Ok(());
        };
        let (composed, after, verdict) = loop {
            let after = ctx.measure_evidence(&self.labeler, &tried.decoder, &mut self.report)?;
            let (verdict, passed) = rule.judge_transfer(&kept, &after, tried.parts);
            self.report.transfer.push(TransferTry {
                from: tried.from.map(|s| s.to_string()),
                evidence: after,
                passed,
                verdict: verdict.clone(),
            });
            // Kept, or nothing to drop (a failed try always fails a part from elsewhere).
            if verdict.kept || !drop_failed(tried.parts, passed, &mut use_held, &mut use_donor) {
                break (tried, after, verdict);
            }
            match self.compose(kept_step, kept, use_held, use_donor) {
                Some(next) => {
                    let failed: Vec<&str> = (0..3)
                        .filter(|&k| !passed[k])
                        .map(|k| KEYPOINTS[k])
                        .collect();
                    self.report.notes.push(format!(
                        "transfer of {} with the rest of {kept_step} {}; composed again without \
                         the {} from there",
                        tried.given(),
                        verdict.why,
                        failed.join(" and ")
                    ));
                    tried = next;
                }
                None => break (tried, after, verdict),
            }
        };
        self.report.notes.push(format!(
            "transfer: {} with the rest of {kept_step}",
            composed.given()
        ));
        if !self.report.eval.iter().any(|e| e.after == name) {
            ctx.evaluate_into(&composed.decoder, Step::Transfer, &mut self.report)?;
        }
        ctx.record_fit(
            &self.labeler,
            &composed.decoder,
            None,
            Step::Transfer,
            &mut self.report,
        )?;
        self.report.evidence.retain(|e| e.step != name);
        self.report.evidence.push(StepEvidence {
            step: name.clone(),
            evidence: after,
            score: after.score(),
        });
        self.report.notes.push(format!(
            "{name} {} ({} against {kept_step})",
            if verdict.kept { "kept" } else { "undone" },
            verdict.why
        ));
        let kept_now = verdict.kept;
        self.report.decisions.push(StepDecision {
            step: name,
            predecessor: kept_step.to_string(),
            score_before: kept.score(),
            score_after: after.score(),
            before: kept,
            after,
            verdict,
        });
        if kept_now {
            self.decoder = composed.decoder;
            self.state.last_step = Step::Transfer;
        }
        self.commit(&self.state.last_step.to_string())
    }

    /// `stage2.label_with_donors`: the model iteration `k` predicts its pseudo-labels with, the
    /// current weights composed with each keypoint's held weights and donor ([`Self::compose`]),
    /// noted in the report; `None` when off or when nothing is given (the current weights label).
    fn labelling_model(&mut self, k: usize) -> Option<KeypointDecoder> {
        if !self.ctx.config.stage2.label_with_donors || !self.ctx.judges() {
            return None;
        }
        let kept_step = self.state.last_step;
        let kept = self.evidence(kept_step)?;
        let composed = self.compose(kept_step, kept, [true; 3], [true; 3])?;
        self.report.notes.push(format!(
            "stage 2 iteration {k} pseudo-labels with {} and the rest of {kept_step}",
            composed.given()
        ));
        Some(composed.decoder)
    }

    /// One stage-2 iteration: predict, select, (score,) fine-tune, evaluate, judge, commit.
    fn stage2_iteration(&mut self) -> Result<(), TrainError> {
        let ctx = self.ctx;
        let (source, target, config) = (ctx.source, ctx.target, ctx.config);
        let k = self.state.iterations_done + 1;
        let t = Instant::now();
        let predicted = predict_rows(
            &self.decoder,
            &source.codec,
            &target.table,
            ctx.rows(),
            &ctx.infer,
        )?;
        ctx.record_fit(
            &self.labeler,
            &self.decoder,
            Some(&predicted),
            self.state.last_step,
            &mut self.report,
        )?;
        let labelled_by = self
            .labelling_model(k)
            .map(|d| predict_rows(&d, &source.codec, &target.table, ctx.rows(), &ctx.infer))
            .transpose()?;
        let mut selection = select(
            ctx,
            &self.labeler,
            labelled_by.as_deref().unwrap_or(&predicted),
        );
        let dropped = stage2::drop_unencodable(&mut selection, &source.codec);
        if dropped > 0 {
            self.report.notes.push(format!(
                "stage 2 iteration {k}: {dropped} selected image(s) dropped: the codec cannot \
                 encode their label (a row line that misses the image above the bottom row)"
            ));
        }
        if keeps_best(config) {
            score_step(
                ctx,
                &mut self.state,
                &mut self.best,
                &self.decoder,
                selection.counts.accepted_intercepts(),
            )?;
        }
        if selection.samples.is_empty() {
            let msg = format!(
                "stage 2 iteration {k}: no pseudo-label accepted ({} pairs; rejections {:?}); stopping with the weights of the last completed step",
                selection.counts.pairs, selection.counts.rejections
            );
            self.report.stopped = Some(msg.clone());
            self.report.notes.push(msg);
            self.state.finished = true;
            return self.commit(&Step::Iteration(k - 1).to_string());
        }
        let label_l1 = if ctx.opts.diagnose_labels {
            stage2::label_errors(&selection.samples, &target.truth)
        } else {
            None
        };
        let mut trained = self.decoder.clone();
        let loss = match run_stage2_iteration(ctx, &mut trained, &selection.samples, k) {
            Ok(l) => l,
            Err(TrainError::NonFiniteLoss { step, value }) => {
                let err = TrainError::Stage2NotFinite {
                    iteration: k,
                    step,
                    value,
                    checkpoint: ctx.run.checkpoint(),
                };
                let msg = err.to_string();
                self.report.stopped = Some(msg.clone());
                self.report.notes.push(msg);
                write_json(&ctx.run.report(), &self.report)?;
                return Err(err);
            }
            Err(e) => return Err(e),
        };
        self.report.iterations.push(IterationReport {
            iteration: k,
            counts: selection.counts,
            loss,
            label_l1_px: label_l1,
            seconds: t.elapsed().as_secs_f64(),
        });
        *self.report.timings.entry("stage2".into()).or_default() += t.elapsed().as_secs_f64();
        let step = Step::Iteration(k);
        ctx.evaluate_into(&trained, step, &mut self.report)?;
        self.state.iterations_done = k;
        if !self.keep_or_undo(trained, step)? {
            let msg = format!(
                "stage 2 stops after iteration {k}: undone by the evidence; the run keeps the weights after {}",
                self.state.last_step
            );
            self.report.stopped = Some(msg.clone());
            self.report.notes.push(msg);
            self.state.finished = true;
        }
        self.commit(&self.state.last_step.to_string())
    }

    /// The end: record the final fit and which step's weights `checkpoint/` holds.
    fn finish(&mut self) -> Result<(), TrainError> {
        if self.report.kept.is_some() || self.ctx.config.method == Method::None {
            return Ok(());
        }
        self.transfer()?;
        self.ctx.record_fit(
            &self.labeler,
            &self.decoder,
            None,
            self.state.last_step,
            &mut self.report,
        )?;
        finish_keep(
            self.ctx,
            &self.labeler,
            &mut self.state,
            &mut self.best,
            &self.decoder,
            &mut self.report,
        )
    }
}
