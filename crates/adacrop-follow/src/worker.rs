//! The background adaptation: when each job is due ([`Schedule`]), and one job ([`Worker::run_job`]):
//! the paper's stage 1 or one stage-2 iteration, run by `adapt` on a snapshot of the ring
//! buffer with the current model as its source, then the swap rule on the recent buffer.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use adacrop_data::{Dataset, NoProgress};
use adacrop_geometry::PseudoLabeler;
use adacrop_model::backend::{default_autodiff_device, default_device};
use adacrop_model::encoder::{Encoder, EncoderSpec, PATCH, build_encoder};
use adacrop_model::preprocess::preprocess_items;
use adacrop_train::TrainError;
use adacrop_train::adapt::{
    AdaptOptions, Evidence, EvidenceRule, PreparedTarget, Verdict, adapt_prepared, model_evidence,
    target_labeler,
};
use adacrop_train::model::TrainedModel;
use burn::tensor::Device;
use image::RgbImage;

use crate::buffer::{BufferedPair, ExtraFeatures, ModelSlot, Published, prepared_target};
use crate::config::{FollowConfig, ScheduleConfig};
use crate::error::FollowError;
use crate::report::{JobReport, SwapRecord};

/// A background job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobKind {
    /// AdaBN, the stage-1 gate and stage 1.
    Stage1,
    /// Stage-2 iteration `k` (1-based).
    Stage2(usize),
}

impl JobKind {
    /// `stage 1`, `stage 2 iteration K`.
    pub fn name(&self) -> String {
        match self {
            JobKind::Stage1 => "stage 1".to_string(),
            JobKind::Stage2(k) => format!("stage 2 iteration {k}"),
        }
    }

    fn slug(&self) -> String {
        match self {
            JobKind::Stage1 => "stage1".to_string(),
            JobKind::Stage2(k) => format!("stage2-{k}"),
        }
    }
}

/// When each job is due, counted in pairs that entered the buffer.
#[derive(Debug, Clone)]
pub struct Schedule {
    config: ScheduleConfig,
    stage1_started: bool,
    stage2_started: usize,
    last_at: usize,
}

impl Schedule {
    /// Nothing run yet.
    pub fn new(config: ScheduleConfig) -> Self {
        Self {
            config,
            stage1_started: false,
            stage2_started: 0,
            last_at: 0,
        }
    }

    /// The job due once `admitted` pairs have entered, if any.
    pub fn due(&self, admitted: usize) -> Option<JobKind> {
        if !self.stage1_started {
            return (admitted >= self.config.stage1_at_pairs).then_some(JobKind::Stage1);
        }
        (self.stage2_started < self.config.stage2_jobs
            && admitted >= self.last_at + self.config.stage2_every_pairs)
            .then_some(JobKind::Stage2(self.stage2_started + 1))
    }

    /// `kind` starts with `admitted` pairs entered.
    pub fn start(&mut self, kind: JobKind, admitted: usize) {
        match kind {
            JobKind::Stage1 => self.stage1_started = true,
            JobKind::Stage2(k) => self.stage2_started = k,
        }
        self.last_at = admitted;
    }

    /// Jobs not started yet.
    pub fn remaining(&self) -> usize {
        usize::from(!self.stage1_started) + (self.config.stage2_jobs - self.stage2_started)
    }
}

/// The swap rule's comparison of the current model and a candidate on the recent buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct SwapJudgement {
    /// The current model's label-free evidence.
    pub before: Evidence,
    /// The candidate's (`None`: its predictions could not be decoded, e.g. NaN heatmaps).
    pub after: Option<Evidence>,
    /// Whether the candidate may replace the current model, and why.
    pub verdict: Verdict,
}

/// Judge `candidate` against `current` on `target` (the recent buffer) with the swap rule: it
/// may replace the current model only when no veto signal of any keypoint is worse and one
/// keypoint's score is better by `rule.min_better`. A candidate with non-finite evidence (a
/// NaN in its weights or outputs) is never kept.
pub fn judge_swap(
    rule: &EvidenceRule,
    labeler: &PseudoLabeler,
    current: &TrainedModel,
    candidate: &TrainedModel,
    target: &PreparedTarget,
    device: &Device,
) -> Result<SwapJudgement, FollowError> {
    let before = model_evidence(labeler, &current.decoder, &current.codec, target, device)?;
    let (after, verdict) = match model_evidence(
        labeler,
        &candidate.decoder,
        &candidate.codec,
        target,
        device,
    ) {
        Ok(after) => (Some(after), rule.judge(&before, &after)),
        Err(e) => (
            None,
            Verdict {
                kept: false,
                why: format!("the candidate's predictions are not usable: {e}"),
            },
        ),
    };
    Ok(SwapJudgement {
        before,
        after,
        verdict,
    })
}

/// What the worker did.
#[derive(Debug, Clone, Default)]
pub struct WorkerLog {
    /// Jobs, in order.
    pub jobs: Vec<JobReport>,
    /// Swaps, in order.
    pub swaps: Vec<SwapRecord>,
}

/// The background adaptation's state.
pub struct Worker {
    config: FollowConfig,
    dataset: Dataset,
    drive_dir: PathBuf,
    source_checkpoint: PathBuf,
    slot: Arc<ModelSlot>,
    encoder: Box<dyn Encoder>,
    jobs_dir: PathBuf,
    checkpoint_out: PathBuf,
    infer: Device,
    timed: bool,
    /// When jobs are due.
    pub schedule: Schedule,
    /// What it did.
    pub log: WorkerLog,
}

/// Where a job runs and what it may touch.
pub struct WorkerPaths<'a> {
    /// The drive (dataset folder).
    pub drive: &'a Path,
    /// The source checkpoint (recorded in provenance; never written).
    pub source_checkpoint: &'a Path,
    /// Folder of the jobs' `adapt` runs.
    pub jobs: PathBuf,
    /// The run's checkpoint, rewritten at every swap.
    pub checkpoint: PathBuf,
}

impl Worker {
    /// A worker with its own encoder (`encoder` as the checkpoint's); `timed = false` records
    /// no wall times (`--deterministic`).
    pub fn new(
        config: FollowConfig,
        dataset: Dataset,
        paths: WorkerPaths<'_>,
        slot: Arc<ModelSlot>,
        encoder: &EncoderSpec,
        timed: bool,
    ) -> Result<Self, FollowError> {
        let infer = default_device();
        let encoder = build_encoder(encoder, &infer).map_err(TrainError::from)?;
        Ok(Self {
            config,
            dataset,
            drive_dir: paths.drive.to_path_buf(),
            source_checkpoint: paths.source_checkpoint.to_path_buf(),
            slot,
            encoder,
            jobs_dir: paths.jobs,
            checkpoint_out: paths.checkpoint,
            infer,
            timed,
            schedule: Schedule::new(config.schedule),
            log: WorkerLog::default(),
        })
    }

    /// The right image's and the mirrored images' token grids.
    fn encode_extra(
        encoder: &dyn Encoder,
        device: &Device,
        left: &RgbImage,
        right: Option<&RgbImage>,
    ) -> Result<ExtraFeatures, FollowError> {
        let mut items: Vec<(&RgbImage, bool)> = vec![(left, true)];
        if let Some(r) = right {
            items.push((r, false));
            items.push((r, true));
        }
        let x = preprocess_items(&items, encoder.input_size(), device).map_err(TrainError::from)?;
        let values = encoder
            .encode(x)
            .map_err(TrainError::from)?
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(TrainError::from)?;
        let (ih, iw) = encoder.input_size();
        let per = encoder.dim() * (ih / PATCH) * (iw / PATCH);
        if per == 0 || values.len() != per * items.len() {
            return Err(TrainError::EncoderOutput {
                got: values.len(),
                images: items.len(),
                per_image: per,
            }
            .into());
        }
        let mut rows = values.chunks(per).map(Arc::<[f32]>::from);
        let left_flipped = rows.next().unwrap_or_else(|| Arc::from(Vec::new()));
        Ok(ExtraFeatures {
            right: rows.next(),
            left_flipped,
            right_flipped: rows.next(),
        })
    }

    fn target(&self, pairs: &[Arc<BufferedPair>]) -> Result<PreparedTarget, FollowError> {
        let (ih, iw) = self.encoder.input_size();
        let encoder = self.encoder.as_ref();
        let device = &self.infer;
        prepared_target(
            pairs,
            &self.dataset,
            encoder.dim(),
            (ih / PATCH, iw / PATCH),
            &mut |l, r| Self::encode_extra(encoder, device, l, r),
        )
    }

    /// Run `kind` on `snapshot` (the buffer when it became due, `due_at` pairs entered), then
    /// judge its model against the current one on `recent()` (the buffer when it finished)
    /// and publish it if the swap rule keeps it. `frame()` is the frame being predicted. A
    /// failing job is recorded and changes nothing.
    pub fn run_job(
        &mut self,
        kind: JobKind,
        due_at: usize,
        snapshot: &[Arc<BufferedPair>],
        frame: &dyn Fn() -> (usize, f64),
        recent: &dyn Fn() -> Vec<Arc<BufferedPair>>,
    ) {
        let index = self.log.jobs.len() + 1;
        let t = Instant::now();
        let folder = self.jobs_dir.join(format!("{index:02}-{}", kind.slug()));
        let mut job = JobReport {
            index,
            kind: kind.name(),
            due_at_pairs: due_at,
            started_at_frame: frame().0,
            finished_at_frame: 0,
            pairs: snapshot.len(),
            seconds: 0.0,
            folder: format!("jobs/{index:02}-{}", kind.slug()),
            gate: None,
            stage1: None,
            labels: None,
            kept_step: None,
            swap_verdict: None,
            swapped: false,
            error: None,
            notes: Vec::new(),
        };
        if let Err(e) = self.job(kind, index, &folder, snapshot, frame, recent, &mut job) {
            job.error = Some(e.to_string());
        }
        job.finished_at_frame = frame().0;
        if self.timed {
            job.seconds = t.elapsed().as_secs_f64();
        }
        self.log.jobs.push(job);
    }

    #[allow(clippy::too_many_arguments)]
    fn job(
        &mut self,
        kind: JobKind,
        index: usize,
        folder: &Path,
        snapshot: &[Arc<BufferedPair>],
        frame: &dyn Fn() -> (usize, f64),
        recent: &dyn Fn() -> Vec<Arc<BufferedPair>>,
        job: &mut JobReport,
    ) -> Result<(), FollowError> {
        let target = self.target(snapshot)?;
        let current = self.slot.current();
        let config = match kind {
            JobKind::Stage1 => self.config.stage1_job(),
            JobKind::Stage2(_) => self.config.stage2_job(),
        };
        let opts = AdaptOptions {
            checkpoint: &self.source_checkpoint,
            target: &self.drive_dir,
            out: folder,
            eval: None,
            resume: false,
            diagnose_labels: false,
            progress: &NoProgress,
            stop_after_steps: None,
        };
        let report = adapt_prepared(
            &current.model,
            &target,
            None,
            &config,
            &opts,
            &mut |_, _| {},
        )?;
        job.gate = report.gate.clone();
        if kind == JobKind::Stage1 {
            job.stage1 = report.stage1.as_ref().map(|s| s.status.to_string());
        }
        job.notes = report.notes.clone();
        job.labels = report.iterations.first().map(|i| i.counts.clone());
        let kept = report.kept.as_ref().map(|k| k.step.clone());
        job.kept_step = kept.clone();
        let candidate = match kept {
            Some(s) if s != "before" => Some((
                s,
                TrainedModel::load(&folder.join("checkpoint"), &default_autodiff_device())?,
            )),
            _ => None,
        };
        // The job folder keeps its report and config; its weights live on in `checkpoint/`
        // when published.
        for bulky in ["checkpoint", "state"] {
            let p = folder.join(bulky);
            if p.exists() {
                std::fs::remove_dir_all(&p).map_err(|e| FollowError::io(&p, e))?;
            }
        }
        let Some((step, mut candidate)) = candidate else {
            return Ok(());
        };
        let recent = recent();
        let same = recent.len() == snapshot.len()
            && recent.iter().zip(snapshot).all(|(a, b)| a.seq == b.seq);
        let judged_on = if same { target } else { self.target(&recent)? };
        let labeler = target_labeler(&judged_on, &self.drive_dir, &config)?;
        let SwapJudgement {
            before,
            after,
            verdict,
        } = judge_swap(
            &self.config.swap,
            &labeler,
            &current.model,
            &candidate,
            &judged_on,
            &self.infer,
        )?;
        job.swap_verdict = Some(verdict.why.clone());
        let Some(after) = after.filter(|_| verdict.kept) else {
            return Ok(());
        };
        let version = current.version + 1;
        candidate.meta.provenance = serde_json::json!({
            "trained_by": "follow",
            "version": version,
            "job": index,
            "step": format!("{} ({step})", kind.name()),
            "drive": self.drive_dir.display().to_string(),
            "adapt": candidate.meta.provenance,
        });
        candidate.save(&self.checkpoint_out)?;
        self.slot.publish(Published::new(
            version,
            format!("{} ({step})", kind.name()),
            candidate,
        ));
        let (at_frame, at_s) = frame();
        self.log.swaps.push(SwapRecord {
            frame: at_frame,
            at_s,
            version,
            job: index,
            step,
            score_before: before.score(),
            score_after: after.score(),
            before,
            after,
            why: verdict.why,
        });
        job.swapped = true;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schedule_runs_stage1_once_then_spaced_stage2_jobs() {
        let mut s = Schedule::new(ScheduleConfig {
            stage1_at_pairs: 4,
            stage2_every_pairs: 2,
            stage2_jobs: 2,
        });
        assert_eq!(s.due(3), None);
        assert_eq!(s.due(4), Some(JobKind::Stage1));
        s.start(JobKind::Stage1, 4);
        assert_eq!(s.due(5), None);
        assert_eq!(s.due(6), Some(JobKind::Stage2(1)));
        // A job that started late counts its spacing from when it started.
        s.start(JobKind::Stage2(1), 9);
        assert_eq!(s.due(10), None);
        assert_eq!(s.due(11), Some(JobKind::Stage2(2)));
        s.start(JobKind::Stage2(2), 11);
        assert_eq!(s.due(1000), None);
        assert_eq!(s.remaining(), 0);
    }
}
