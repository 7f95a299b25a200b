//! Which step's weights a run keeps: `stage2.keep = evidence` (each step judged against its
//! predecessor by the label-free evidence) and `most_accepted` (the step the selection accepts
//! most labels of).

use std::time::Instant;

use adacrop_data::flip_triple_horizontal;
use adacrop_geometry::{KeypointTriple, PseudoLabeler};
use adacrop_model::codec::HeatmapCodec;
use adacrop_model::decoder::KeypointDecoder;
use burn::tensor::Device;

use super::Ctx;
use super::config::{AdaptConfig, KeepRule, Method};
use super::evidence::{self, Evidence, StepDecision};
use super::report::{self, AdaptReport, KeptStep, StepEvidence};
use super::run::{ProgressState, Step};
use super::stage2::select;
use super::target::{PreparedTarget, predict_items, predict_rows};
use crate::error::TrainError;
use crate::runlog::write_json;

/// Whether the run keeps its best-scored step (`stage2.keep = most_accepted`; never for
/// `oracle`, whose selection accepts every image whatever the weights).
pub(super) fn keeps_best(config: &AdaptConfig) -> bool {
    config.stage2.keep == KeepRule::MostAccepted && config.method != Method::Oracle
}

/// Score the weights of the last completed step (`state.last_step`) by the number of images
/// the method's selection accepted with them; a strictly better score than the best so far
/// makes them the best (saved to `state/best/`).
pub(super) fn score_step(
    ctx: &Ctx<'_>,
    state: &mut ProgressState,
    best: &mut Option<KeypointDecoder>,
    decoder: &KeypointDecoder,
    images: usize,
) -> Result<(), TrainError> {
    if state.scores.last().is_some_and(|s| s.0 == state.last_step) {
        return Ok(());
    }
    state.scores.push((state.last_step, images));
    if state.best.is_none_or(|b| images > b.1) {
        state.best = Some((state.last_step, images));
        *best = Some(decoder.clone());
        ctx.trained(decoder, &state.last_step.to_string())
            .save(&ctx.run.state_best())?;
    }
    Ok(())
}

/// Scores as the report writes them: `(step name, intercept labels accepted)`.
fn named(scores: &[(Step, usize)]) -> Vec<(String, usize)> {
    scores.iter().map(|(s, n)| (s.to_string(), *n)).collect()
}

/// The end of stage 2: note an intercept that got no pseudo-label in any iteration; with
/// `stage2.keep = most_accepted`, score the final weights too (one more prediction and
/// selection) and write the best-scored step's weights to `checkpoint/`; record what was kept
/// in the report.
pub(super) fn finish_keep(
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
            step: state.last_step.to_string(),
            labels_accepted: None,
            scores: named(&state.scores),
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
    let (step, labels) = state.best.unwrap_or((state.last_step, 0));
    let scores = named(&state.scores);
    report.kept = Some(KeptStep {
        step: step.to_string(),
        labels_accepted: Some(labels),
        scores: scores.clone(),
    });
    if step != state.last_step {
        report.notes.push(format!(
            "kept the weights after {step} ({labels} intercept labels accepted; scores {scores:?})"
        ));
    }
    let step = step.to_string();
    let kept = best.as_ref().map(|b| (b, step.as_str()));
    ctx.commit(
        decoder,
        &state.last_step.to_string(),
        state.clone(),
        report,
        kept,
    )?;
    Ok(())
}

/// The label-free evidence of `decoder` on `target`'s pairs: plain and mirrored predictions of
/// every image (mirrored back), measured with the target's prior test `labeler`.
pub fn model_evidence(
    labeler: &PseudoLabeler,
    decoder: &KeypointDecoder,
    codec: &HeatmapCodec,
    target: &PreparedTarget,
    device: &Device,
) -> Result<Evidence, TrainError> {
    let rows = target.truth.len();
    let items: Vec<(usize, bool)> = (0..rows)
        .map(|i| (i, false))
        .chain((0..rows).map(|i| (i, true)))
        .collect();
    let predicted = predict_items(decoder, codec, &target.table, &items, device)?;
    let width = codec.config().image_width;
    let (plain, flipped) = predicted.split_at(rows);
    let plain: Vec<KeypointTriple> = plain.iter().map(|p| p.keypoints).collect();
    let mirrored: Vec<KeypointTriple> = flipped
        .iter()
        .map(|p| flip_triple_horizontal(&p.keypoints, width))
        .collect();
    Ok(evidence::evidence(
        labeler,
        &target.pairs,
        &plain,
        &mirrored,
    ))
}

impl Ctx<'_> {
    /// The label-free evidence of `decoder` on the adapt pairs (plain and mirrored predictions
    /// of every adapt image); recorded in `report.evidence` under `step` (once per step).
    pub(super) fn evidence_of(
        &self,
        labeler: &PseudoLabeler,
        decoder: &KeypointDecoder,
        step: &str,
        report: &mut AdaptReport,
    ) -> Result<Evidence, TrainError> {
        if let Some(e) = report.evidence.iter().find(|e| e.step == step) {
            return Ok(e.evidence);
        }
        let e = self.measure_evidence(labeler, decoder, report)?;
        report.evidence.push(StepEvidence {
            step: step.to_string(),
            evidence: e,
            score: e.score(),
        });
        Ok(e)
    }

    /// The label-free evidence of `decoder` on the adapt pairs ([`model_evidence`]), timed into
    /// the report, not recorded under a step.
    pub(super) fn measure_evidence(
        &self,
        labeler: &PseudoLabeler,
        decoder: &KeypointDecoder,
        report: &mut AdaptReport,
    ) -> Result<Evidence, TrainError> {
        let t = Instant::now();
        let e = model_evidence(
            labeler,
            decoder,
            &self.source.codec,
            self.target,
            &self.infer,
        )?;
        *report.timings.entry("evidence".into()).or_default() += t.elapsed().as_secs_f64();
        Ok(e)
    }

    /// Whether the run judges its steps by the evidence (`stage2.keep = evidence`, not for
    /// `oracle` or `none`).
    pub(super) fn judges(&self) -> bool {
        self.config.stage2.keep == KeepRule::Evidence
            && !matches!(self.config.method, Method::Oracle | Method::None)
    }

    /// `keep = evidence`: judge `step` against the last kept step (`kept`, whose evidence is in
    /// the report), record the decision, and say whether the step is kept. Always `true` when
    /// the run does not judge.
    pub(super) fn judge(
        &self,
        labeler: &PseudoLabeler,
        decoder: &KeypointDecoder,
        step: Step,
        kept: Step,
        report: &mut AdaptReport,
    ) -> Result<bool, TrainError> {
        let after = self.evidence_of(labeler, decoder, &step.to_string(), report)?;
        if !self.judges() {
            return Ok(true);
        }
        let kept_name = kept.to_string();
        let before = report
            .evidence
            .iter()
            .find(|e| e.step == kept_name)
            .map(|e| e.evidence)
            .ok_or(TrainError::NoEvidence { step: kept })?;
        let verdict = self.config.stage2.evidence.judge(&before, &after);
        report.notes.push(format!(
            "{step} {} ({} against {kept})",
            if verdict.kept { "kept" } else { "undone" },
            verdict.why
        ));
        let kept_now = verdict.kept;
        report.decisions.push(StepDecision {
            step: step.to_string(),
            predecessor: kept_name,
            score_before: before.score(),
            score_after: after.score(),
            before,
            after,
            verdict,
        });
        Ok(kept_now)
    }
}
