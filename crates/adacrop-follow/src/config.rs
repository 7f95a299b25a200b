//! `configs/follow.json`: the ring buffer, when the background adaptation runs, the swap rule,
//! the threads, and the adaptation itself (an `adapt` config; every field in `docs/configs.md`).

use std::path::Path;

use adacrop_geometry::SelectionRule;
use adacrop_train::ConfigError;
use adacrop_train::adapt::{AdaptConfig, EvidenceRule};
use serde::{Deserialize, Serialize};

/// The ring buffer of recent stereo pairs the background adaptation works on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BufferConfig {
    /// Pairs held; the oldest is dropped when a new one arrives.
    pub pairs: usize,
    /// One frame in this many enters the buffer (neighbouring frames of a drive are near
    /// duplicates).
    pub every_frames: usize,
}

impl Default for BufferConfig {
    fn default() -> Self {
        Self {
            pairs: 96,
            every_frames: 3,
        }
    }
}

/// When the background adaptation runs, counted in pairs that entered the buffer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// AdaBN, the stage-1 gate and stage 1 run once this many pairs have entered the buffer.
    pub stage1_at_pairs: usize,
    /// A stage-2 iteration runs each time this many more pairs have entered after the
    /// previous job.
    pub stage2_every_pairs: usize,
    /// Stage-2 iterations in all (each on the buffer of its time).
    pub stage2_jobs: usize,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            stage1_at_pairs: 64,
            stage2_every_pairs: 32,
            stage2_jobs: 5,
        }
    }
}

/// How the operating system schedules the background worker's threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainPolicy {
    /// `SCHED_IDLE` (Linux; the lowest "nice" elsewhere on Unix): training runs only on CPU
    /// time the predictor and the reader leave, so it never delays a frame's prediction.
    Idle,
    /// The same scheduling as the predictor.
    Normal,
}

/// Threads of each side (each side runs in a thread pool of its own, so training never takes
/// the predictor's cores).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThreadsConfig {
    /// Threads predicting frames.
    pub predict: usize,
    /// Threads of the background adaptation.
    pub train: usize,
    /// Scheduling of the background adaptation's threads.
    pub train_policy: TrainPolicy,
}

impl Default for ThreadsConfig {
    fn default() -> Self {
        Self {
            predict: 1,
            train: 1,
            train_policy: TrainPolicy::Idle,
        }
    }
}

/// The whole `follow` configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FollowConfig {
    /// The ring buffer.
    pub buffer: BufferConfig,
    /// When stage 1 and each stage-2 iteration run.
    pub schedule: ScheduleConfig,
    /// A candidate model replaces the current one only when this rule, applied to their
    /// label-free evidence on the recent buffer, keeps it (the `adapt` keep rule: no veto
    /// signal of any keypoint worse, one keypoint's score better by `min_better`).
    pub swap: EvidenceRule,
    /// Threads.
    pub threads: ThreadsConfig,
    /// The adaptation (as `configs/adapt.json`). Each job runs it on the buffer with the
    /// current model as its source: the stage-1 job with `stage2.iterations = 0`, each stage-2
    /// job with AdaBN off, `stage1.steps = 0` and one iteration.
    pub adapt: AdaptConfig,
}

impl Default for FollowConfig {
    fn default() -> Self {
        let mut adapt = AdaptConfig::default();
        // The demo's sizes: an online job must finish while the robot is still in the field.
        adapt.stage1.steps = 8;
        adapt.stage1.batch_pairs = 32;
        adapt.stage2.epochs_per_iteration = 1;
        // The jobs never compose a model (see `stage1_job`); the shipped file says so.
        adapt.stage2.evidence.vp_transfer = false;
        adapt.stage2.evidence.intercept_transfer = false;
        adapt.stage2.evidence.hold_unimproved = false;
        // Nothing is composed, so there are no donors to label with; the online jobs keep the
        // `intercept` pseudo-labels (the `fit` rule was chosen for offline `adapt` runs only).
        adapt.stage2.label_with_donors = false;
        adapt.stage2.selection = SelectionRule::Intercept;
        Self {
            buffer: BufferConfig::default(),
            schedule: ScheduleConfig::default(),
            swap: EvidenceRule::default(),
            threads: ThreadsConfig::default(),
            adapt,
        }
    }
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

impl FollowConfig {
    /// Read, parse and validate a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// Parse and validate a JSON document; `context` names it in errors.
    pub fn from_json(text: &str, context: &str) -> Result<Self, ConfigError> {
        let config: Self = serde_json::from_str(text).map_err(|source| ConfigError::Json {
            context: context.to_string(),
            source,
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Check every field's range; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let b = &self.buffer;
        if b.pairs < 2 {
            return Err(invalid(
                "buffer.pairs",
                format!("must be at least 2, got {}", b.pairs),
            ));
        }
        if b.every_frames == 0 {
            return Err(invalid("buffer.every_frames", "must be at least 1"));
        }
        let s = &self.schedule;
        if s.stage1_at_pairs == 0 || s.stage1_at_pairs > b.pairs {
            return Err(invalid(
                "schedule.stage1_at_pairs",
                format!(
                    "must be in [1, buffer.pairs = {}], got {}",
                    b.pairs, s.stage1_at_pairs
                ),
            ));
        }
        if s.stage2_every_pairs == 0 {
            return Err(invalid("schedule.stage2_every_pairs", "must be at least 1"));
        }
        let w = &self.swap;
        for (field, v) in [
            ("swap.max_worse", w.max_worse),
            ("swap.min_better", w.min_better),
            ("swap.slack_px", w.slack_px),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, format!("must be >= 0, got {v}")));
            }
        }
        if self.threads.predict == 0 {
            return Err(invalid("threads.predict", "must be at least 1"));
        }
        if self.threads.train == 0 {
            return Err(invalid("threads.train", "must be at least 1"));
        }
        self.adapt.validate()
    }

    /// The adapt config of the stage-1 job: AdaBN, the gate and stage 1, no stage-2 iteration.
    /// No job composes a model (`stage2.evidence`'s `vp_transfer`, `intercept_transfer` and
    /// `hold_unimproved` off):
    /// each adapts the current model again, and a composed one is not trained further.
    pub fn stage1_job(&self) -> AdaptConfig {
        let mut c = self.adapt;
        c.stage2.iterations = 0;
        c.stage2.evidence.vp_transfer = false;
        c.stage2.evidence.intercept_transfer = false;
        c.stage2.evidence.hold_unimproved = false;
        c
    }

    /// The adapt config of a stage-2 job: one iteration, no AdaBN, no stage 1 (and no
    /// transfer, as [`Self::stage1_job`]).
    pub fn stage2_job(&self) -> AdaptConfig {
        let mut c = self.adapt;
        c.stage2.evidence.vp_transfer = false;
        c.stage2.evidence.intercept_transfer = false;
        c.stage2.evidence.hold_unimproved = false;
        c.adabn = adacrop_train::adapt::AdabnScope::Off;
        c.stage1.steps = 0;
        c.stage2.iterations = 1;
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_config_is_the_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/follow.json");
        let shipped = FollowConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(shipped, FollowConfig::default());
    }

    #[test]
    fn out_of_range_fields_are_named() {
        for (json, field) in [
            (r#"{"buffer": {"pairs": 1}}"#, "buffer.pairs"),
            (r#"{"buffer": {"every_frames": 0}}"#, "buffer.every_frames"),
            (
                r#"{"schedule": {"stage1_at_pairs": 500}}"#,
                "schedule.stage1_at_pairs",
            ),
            (
                r#"{"schedule": {"stage2_every_pairs": 0}}"#,
                "schedule.stage2_every_pairs",
            ),
            (r#"{"swap": {"min_better": -1}}"#, "swap.min_better"),
            (r#"{"threads": {"train": 0}}"#, "threads.train"),
            (
                r#"{"adapt": {"stage1": {"batch_pairs": 0}}}"#,
                "stage1.batch_pairs",
            ),
        ] {
            let err = FollowConfig::from_json(json, "test")
                .err()
                .unwrap_or_else(|| panic!("{json} accepted"));
            assert!(err.to_string().contains(field), "{json}: {err}");
        }
        assert!(FollowConfig::from_json(r#"{"bufer": {}}"#, "test").is_err());
    }

    #[test]
    fn jobs_run_only_their_stage() {
        let c = FollowConfig::default();
        assert_eq!(c.stage1_job().stage2.iterations, 0);
        let mut composing = c;
        composing.adapt.stage2.evidence.vp_transfer = true;
        composing.adapt.stage2.evidence.intercept_transfer = true;
        composing.adapt.stage2.evidence.hold_unimproved = true;
        for job in [composing.stage1_job(), composing.stage2_job()] {
            let e = job.stage2.evidence;
            assert!(!e.vp_transfer && !e.intercept_transfer && !e.hold_unimproved);
        }
        let s2 = c.stage2_job();
        assert_eq!((s2.stage1.steps, s2.stage2.iterations), (0, 1));
        assert_eq!(s2.adabn, adacrop_train::adapt::AdabnScope::Off);
    }
}
