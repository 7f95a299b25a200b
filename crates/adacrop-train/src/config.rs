//! The source-training configuration (`configs/train-source.json`), its optimiser and
//! learning-rate schedule sections, and validation that names the offending field.
//! Every field is documented with its default in `docs/training.md`.

use std::path::{Path, PathBuf};

use adacrop_model::encoder::{EncoderSpec, PATCH};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a configuration could not be loaded or is not valid.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read config: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Malformed JSON, a wrong type, or an unknown field (serde's message names it).
    #[error("{context}: invalid config JSON: {source}")]
    Json {
        /// The file, or `config` for an in-memory document.
        context: String,
        /// serde's error.
        #[source]
        source: serde_json::Error,
    },
    /// A value out of its valid range.
    #[error("config field `{field}` {reason}")]
    Invalid {
        /// Dotted field name, e.g. `optimizer.lr`.
        field: &'static str,
        /// What is wrong, with the offending value.
        reason: String,
    },
    /// A pseudo-label tolerance out of its valid range (`stage2.tolerances`).
    #[error("config field `stage2.tolerances` {0}")]
    Tolerances(#[source] adacrop_geometry::GeometryError),
}

/// Parse a JSON config document and run its `validate`; `context` names it in errors. Shared by
/// every config type of this crate (source training, adaptation).
pub(crate) fn parse_validated<T: serde::de::DeserializeOwned>(
    text: &str,
    context: &str,
    validate: fn(&T) -> Result<(), ConfigError>,
) -> Result<T, ConfigError> {
    let config: T = serde_json::from_str(text).map_err(|source| ConfigError::Json {
        context: context.to_string(),
        source,
    })?;
    validate(&config)?;
    Ok(config)
}

/// Read a JSON config file, parse it and run its `validate`.
pub(crate) fn load_validated<T: serde::de::DeserializeOwned>(
    path: &Path,
    validate: fn(&T) -> Result<(), ConfigError>,
) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_validated(&text, &path.display().to_string(), validate)
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

/// The encoder section: which frozen encoder produces the features the decoder trains on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSection {
    /// `builtin` or a DINOv2 name (`dinov2-small`, ..., optionally `-reg`).
    #[serde(default = "default_encoder_name")]
    pub name: String,
    /// Weight file for DINOv2 (`null` for `builtin`).
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// Encoder input `[height, width]`, multiples of 14; `null` = the encoder's default.
    #[serde(default)]
    pub input_size: Option<[usize; 2]>,
}

fn default_encoder_name() -> String {
    "builtin".to_string()
}

impl Default for EncoderSection {
    fn default() -> Self {
        Self {
            name: default_encoder_name(),
            weights: None,
            input_size: Some([112, 154]),
        }
    }
}

impl EncoderSection {
    /// The model crate's encoder spec.
    pub fn spec(&self) -> EncoderSpec {
        EncoderSpec {
            name: self.name.clone(),
            weights: self.weights.clone(),
            input_size: self.input_size.map(|[h, w]| (h, w)),
        }
    }
}

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    /// Peak learning rate.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Decoupled weight decay.
    #[serde(default = "default_weight_decay")]
    pub weight_decay: f64,
    /// First-moment decay.
    #[serde(default = "default_beta1")]
    pub beta1: f64,
    /// Second-moment decay.
    #[serde(default = "default_beta2")]
    pub beta2: f64,
    /// Numerical-stability constant.
    #[serde(default = "default_epsilon")]
    pub epsilon: f64,
}

fn default_lr() -> f64 {
    3e-3
}
fn default_weight_decay() -> f64 {
    1e-4
}
fn default_beta1() -> f64 {
    0.9
}
fn default_beta2() -> f64 {
    0.999
}
fn default_epsilon() -> f64 {
    1e-8
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        Self {
            lr: default_lr(),
            weight_decay: default_weight_decay(),
            beta1: default_beta1(),
            beta2: default_beta2(),
            epsilon: default_epsilon(),
        }
    }
}

impl OptimizerConfig {
    /// Check ranges; errors name the field as `optimizer.<name>`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(invalid(
                "optimizer.lr",
                format!("must be a positive number, got {}", self.lr),
            ));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(invalid(
                "optimizer.weight_decay",
                format!("must be >= 0, got {}", self.weight_decay),
            ));
        }
        if !(0.0..1.0).contains(&self.beta1) {
            return Err(invalid(
                "optimizer.beta1",
                format!("must be in [0, 1), got {}", self.beta1),
            ));
        }
        if !(0.0..1.0).contains(&self.beta2) {
            return Err(invalid(
                "optimizer.beta2",
                format!("must be in [0, 1), got {}", self.beta2),
            ));
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return Err(invalid(
                "optimizer.epsilon",
                format!("must be > 0, got {}", self.epsilon),
            ));
        }
        Ok(())
    }
}

/// The shape of the learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScheduleKind {
    /// Linear warm-up, then cosine decay to `min_lr_ratio * lr` at the last step.
    Cosine,
    /// Linear warm-up, then constant.
    Constant,
}

/// Learning-rate schedule, per optimiser step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    /// `cosine` or `constant`.
    #[serde(default = "default_schedule_kind")]
    pub kind: ScheduleKind,
    /// Warm-up length as a fraction of all steps (linear ramp from `lr / warmup_steps` to `lr`).
    #[serde(default = "default_warmup_fraction")]
    pub warmup_fraction: f64,
    /// Final learning rate as a fraction of the peak (cosine only).
    #[serde(default = "default_min_lr_ratio")]
    pub min_lr_ratio: f64,
}

fn default_schedule_kind() -> ScheduleKind {
    ScheduleKind::Cosine
}
fn default_warmup_fraction() -> f64 {
    0.05
}
fn default_min_lr_ratio() -> f64 {
    0.02
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            kind: default_schedule_kind(),
            warmup_fraction: default_warmup_fraction(),
            min_lr_ratio: default_min_lr_ratio(),
        }
    }
}

impl ScheduleConfig {
    /// Check ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(0.0..1.0).contains(&self.warmup_fraction) {
            return Err(invalid(
                "schedule.warmup_fraction",
                format!("must be in [0, 1), got {}", self.warmup_fraction),
            ));
        }
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return Err(invalid(
                "schedule.min_lr_ratio",
                format!("must be in [0, 1], got {}", self.min_lr_ratio),
            ));
        }
        Ok(())
    }

    /// The learning rate at optimiser step `step` (0-based) of `total_steps`, for peak `lr`.
    pub fn lr_at(&self, lr: f64, step: usize, total_steps: usize) -> f64 {
        let total = total_steps.max(1);
        let warmup = ((self.warmup_fraction * total as f64).round() as usize).min(total - 1);
        if step < warmup {
            return lr * (step + 1) as f64 / (warmup + 1) as f64;
        }
        match self.kind {
            ScheduleKind::Constant => lr,
            ScheduleKind::Cosine => {
                let span = (total - warmup).max(2) - 1;
                let t = ((step - warmup) as f64 / span as f64).min(1.0);
                let min = lr * self.min_lr_ratio;
                min + (lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }
}

/// Which images of each `train` frame become monocular training samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageSelection {
    /// Left images only.
    Left,
    /// Left images, plus right images (with their own labels) as further monocular samples.
    LeftAndRight,
}

/// The source-training configuration (`configs/train-source.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceTrainConfig {
    /// The frozen encoder.
    #[serde(default)]
    pub encoder: EncoderSection,
    /// Passes over the training samples.
    #[serde(default = "default_epochs")]
    pub epochs: usize,
    /// Samples per optimiser step.
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
    /// AdamW.
    #[serde(default)]
    pub optimizer: OptimizerConfig,
    /// Learning-rate schedule.
    #[serde(default)]
    pub schedule: ScheduleConfig,
    /// Standard deviation of the Gaussian target heatmaps, in heatmap cells.
    #[serde(default = "default_sigma")]
    pub heatmap_sigma: f64,
    /// Cap on the factor by which decoding extends the line VP -> border point to the bottom
    /// row (stored in the checkpoint's codec config; see `adacrop_model::codec`).
    #[serde(default = "default_max_line_extension")]
    pub max_line_extension: f64,
    /// Horizontal-flip augmentation (each sample flipped with probability 1/2 per epoch).
    #[serde(default = "default_true")]
    pub flip: bool,
    /// Which images of a frame are samples.
    #[serde(default = "default_images")]
    pub images: ImageSelection,
    /// Seed of weight initialisation, shuffling and flips.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Validate on the `val` split every this many epochs (the last epoch always validates).
    #[serde(default = "default_val_every")]
    pub val_every: usize,
}

fn default_epochs() -> usize {
    12
}
fn default_batch_size() -> usize {
    16
}
fn default_sigma() -> f64 {
    1.5
}
fn default_max_line_extension() -> f64 {
    adacrop_model::codec::DEFAULT_MAX_LINE_EXTENSION
}
fn default_true() -> bool {
    true
}
fn default_images() -> ImageSelection {
    ImageSelection::LeftAndRight
}
fn default_seed() -> u64 {
    1
}
fn default_val_every() -> usize {
    1
}

impl Default for SourceTrainConfig {
    fn default() -> Self {
        Self {
            encoder: EncoderSection::default(),
            epochs: default_epochs(),
            batch_size: default_batch_size(),
            optimizer: OptimizerConfig::default(),
            schedule: ScheduleConfig::default(),
            heatmap_sigma: default_sigma(),
            max_line_extension: default_max_line_extension(),
            flip: true,
            images: default_images(),
            seed: default_seed(),
            val_every: default_val_every(),
        }
    }
}

impl SourceTrainConfig {
    /// Parse and validate a JSON document; `context` names it in errors.
    pub fn from_json(text: &str, context: &str) -> Result<Self, ConfigError> {
        parse_validated(text, context, Self::validate)
    }

    /// Read, parse and validate a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        load_validated(path, Self::validate)
    }

    /// Check every field's range; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.encoder.name.is_empty() {
            return Err(invalid("encoder.name", "must not be empty"));
        }
        if let Some([h, w]) = self.encoder.input_size
            && (h == 0 || w == 0 || !h.is_multiple_of(PATCH) || !w.is_multiple_of(PATCH))
        {
            return Err(invalid(
                "encoder.input_size",
                format!("must be positive multiples of {PATCH}, got [{h}, {w}]"),
            ));
        }
        if self.epochs == 0 {
            return Err(invalid("epochs", "must be at least 1"));
        }
        if self.batch_size == 0 {
            return Err(invalid("batch_size", "must be at least 1"));
        }
        self.optimizer.validate()?;
        self.schedule.validate()?;
        if !(self.heatmap_sigma.is_finite()
            && self.heatmap_sigma > 0.0
            && self.heatmap_sigma <= 16.0)
        {
            return Err(invalid(
                "heatmap_sigma",
                format!(
                    "must be in (0, 16] heatmap cells, got {}",
                    self.heatmap_sigma
                ),
            ));
        }
        if !(self.max_line_extension.is_finite() && self.max_line_extension >= 1.0) {
            return Err(invalid(
                "max_line_extension",
                format!("must be finite and >= 1, got {}", self.max_line_extension),
            ));
        }
        if self.val_every == 0 {
            return Err(invalid("val_every", "must be at least 1"));
        }
        Ok(())
    }

    /// The resolved config as pretty JSON (what a run folder stores).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|_| "{}".to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn defaults_fill_missing_fields_and_validate() -> Result<(), ConfigError> {
        let c = SourceTrainConfig::from_json("{}", "t")?;
        assert_eq!(c, SourceTrainConfig::default());
        let back = SourceTrainConfig::from_json(&c.to_json(), "t")?;
        assert_eq!(back, c);
        Ok(())
    }

    #[test]
    fn unknown_field_is_named() {
        let err = SourceTrainConfig::from_json(r#"{"epoch": 3}"#, "t")
            .map(|_| ())
            .err();
        let msg = err.map(|e| e.to_string()).unwrap_or_default();
        assert!(msg.contains("epoch"), "{msg}");
        let err = SourceTrainConfig::from_json(r#"{"optimizer": {"learning_rate": 1}}"#, "t").err();
        let msg = err.map(|e| e.to_string()).unwrap_or_default();
        assert!(msg.contains("learning_rate"), "{msg}");
    }

    #[test]
    fn out_of_range_values_name_their_field() {
        let cases = [
            (r#"{"epochs": 0}"#, "epochs"),
            (r#"{"batch_size": 0}"#, "batch_size"),
            (r#"{"optimizer": {"lr": -1.0}}"#, "optimizer.lr"),
            (r#"{"optimizer": {"beta2": 1.0}}"#, "optimizer.beta2"),
            (
                r#"{"optimizer": {"weight_decay": -0.1}}"#,
                "optimizer.weight_decay",
            ),
            (
                r#"{"schedule": {"warmup_fraction": 1.5}}"#,
                "schedule.warmup_fraction",
            ),
            (r#"{"heatmap_sigma": 0}"#, "heatmap_sigma"),
            (r#"{"max_line_extension": 0.5}"#, "max_line_extension"),
            (
                r#"{"encoder": {"input_size": [100, 154]}}"#,
                "encoder.input_size",
            ),
            (r#"{"val_every": 0}"#, "val_every"),
        ];
        for (json, field) in cases {
            match SourceTrainConfig::from_json(json, "t") {
                Err(ConfigError::Invalid { field: f, .. }) => assert_eq!(f, field, "{json}"),
                other => panic!("{json}: expected an Invalid error for {field}, got {other:?}"),
            }
        }
    }

    #[test]
    fn cosine_schedule_warms_up_peaks_and_decays() {
        let s = ScheduleConfig {
            kind: ScheduleKind::Cosine,
            warmup_fraction: 0.1,
            min_lr_ratio: 0.1,
        };
        let total = 100;
        let lrs: Vec<f64> = (0..total).map(|i| s.lr_at(1.0, i, total)).collect();
        // Warm-up rises strictly to the peak at step 10.
        assert!(lrs[..10].windows(2).all(|w| w[0] < w[1]));
        assert_relative_eq!(lrs[10], 1.0, epsilon = 1e-12);
        // Then decays monotonically to the floor at the last step.
        assert!(lrs[10..].windows(2).all(|w| w[0] >= w[1]));
        assert_relative_eq!(lrs[total - 1], 0.1, epsilon = 1e-12);
        let c = ScheduleConfig {
            kind: ScheduleKind::Constant,
            ..s
        };
        assert_relative_eq!(c.lr_at(0.5, 50, total), 0.5, epsilon = 1e-12);
        // Degenerate single-step runs still give a finite positive rate.
        assert!(s.lr_at(1.0, 0, 1) > 0.0);
    }
}
