//! The adaptation configuration (`configs/adapt.json`): method, stage-1 gate and VP loss,
//! stage-2 pseudo-labelling and fine-tuning, the entropy baseline's threshold. Unknown fields are
//! rejected by name; every field is documented with its default in `docs/adaptation.md`.

use std::path::Path;

use super::evidence::EvidenceRule;
use adacrop_geometry::{PseudoLabelTolerances, SelectionRule};
use adacrop_model::decoder::{BatchNormScope, TrainableParts};
use serde::{Deserialize, Serialize};

use crate::config::{
    ConfigError, OptimizerConfig, ScheduleConfig, ScheduleKind, load_validated, parse_validated,
};
use crate::phase::TrainPhase;

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

/// How pseudo-labels are chosen (`--method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The paper: stereo VP stage, then geometric-prior pseudo-labels.
    Geometric,
    /// Self-training baseline: the same stage 1, then pseudo-labels chosen by heatmap
    /// confidence alone (FixMatch / TENT-style threshold), same parameters and iterations.
    Entropy,
    /// No adaptation: the source model, evaluated (for the table).
    None,
    /// Upper bound: the stage-2 parameters fine-tuned on the target's true labels.
    Oracle,
}

impl Method {
    /// Stable name.
    pub fn name(self) -> &'static str {
        match self {
            Method::Geometric => "geometric",
            Method::Entropy => "entropy",
            Method::None => "none",
            Method::Oracle => "oracle",
        }
    }

    /// Parse a name (`geometric`, `entropy`, `none`, `oracle`).
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "geometric" => Some(Method::Geometric),
            "entropy" => Some(Method::Entropy),
            "none" => Some(Method::None),
            "oracle" => Some(Method::Oracle),
            _ => None,
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Which decoder parts a stage trains (the rest is frozen). Mirrors
/// [`TrainableParts`] with unknown fields rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartsConfig {
    /// The two convolutions of up-sampling block 1.
    pub block1_convs: bool,
    /// The two batch norms of block 1.
    pub block1_norms: bool,
    /// All of block 2.
    pub block2: bool,
    /// The 1x1 head.
    pub head: bool,
}

impl From<TrainableParts> for PartsConfig {
    fn from(p: TrainableParts) -> Self {
        Self {
            block1_convs: p.block1_convs,
            block1_norms: p.block1_norms,
            block2: p.block2,
            head: p.head,
        }
    }
}

impl From<PartsConfig> for TrainableParts {
    fn from(p: PartsConfig) -> Self {
        TrainableParts {
            block1_convs: p.block1_convs,
            block1_norms: p.block1_norms,
            block2: p.block2,
            head: p.head,
        }
    }
}

impl PartsConfig {
    fn any(&self) -> bool {
        self.block1_convs || self.block1_norms || self.block2 || self.head
    }
}

/// The stage-1 gate: adapt the VP only if the source model's left/right VP disparity is large
/// on enough pairs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateConfig {
    /// A pair counts as inconsistent when its predicted VPs are more than this far apart
    /// (Euclidean, px). Paper: 10.
    pub vp_disparity_px: f64,
    /// Stage 1 runs when more than this fraction of pairs is inconsistent. Paper: 0.5.
    pub min_fraction: f64,
    /// *Not in the paper*; `None` (the default) = off. Stage 1 also runs when more than this
    /// fraction of the images' predicted VP rows lie outside the horizon band that the rig's
    /// tilt and `stage1.max_pitch_deg` allow: VPs that agree between the two views but are all
    /// wrong by the same amount pass the disparity test.
    pub horizon_fraction: Option<f64>,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            vp_disparity_px: 10.0,
            min_fraction: 0.5,
            horizon_fraction: None,
        }
    }
}

/// Stage 1: the stereo vanishing-point disparity loss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage1Config {
    /// Optimiser steps (each on one batch of pairs).
    pub steps: usize,
    /// Pairs per step. Paper: 64.
    pub batch_pairs: usize,
    /// AdamW (paper: weight decay 0.01).
    pub optimizer: OptimizerConfig,
    /// Learning-rate schedule.
    pub schedule: ScheduleConfig,
    /// The decoder parts stage 1 updates (default: the whole decoder, `TrainPhase::AdaptStage1`).
    pub parts: PartsConfig,
    /// Weight of the tether: mean L1 distance (px) of each image's soft-argmax VP from the source
    /// model's VP for that image. Guards against the trivial minimum (both images agreeing on a
    /// wrong point): with weight < 2 the two VPs may meet anywhere between the two source
    /// predictions at no extra cost but pay for moving elsewhere. 0 disables it.
    pub tether_weight: f64,
    /// Weight of the VP sharpness guard: the rise of the VP heatmap's softmax entropy (nats)
    /// above the source model's on the same image. Without it the network can lower the
    /// disparity by flattening the VP heatmap (both soft-argmax points drift to the map
    /// centre). 0 disables it.
    pub sharpness_weight: f64,
    /// Weight of the border-point tether: the L1 distance (px) of the two border-point
    /// soft-argmaxes from the source model's. Stage 1's loss says nothing about the intercepts,
    /// so without it updating the whole decoder can move them. 0 disables it.
    pub border_tether_weight: f64,
    /// Weight of the intercept tether: the L1 distance (px) of the two intercepts implied by
    /// the soft VP and border points (the line through them continued to the bottom row, as the
    /// codec decodes) from the source model's. The border tether alone lets the intercepts
    /// pivot when the VP moves. 0 disables it.
    pub intercept_tether_weight: f64,
    /// Weight of the horizon guard: how far (px) each VP row lies outside the band that the
    /// target rig's camera tilt allows for a robot pitch within `max_pitch_deg`. The stereo
    /// disparity cannot see a VP that is wrong by the same amount in both images. 0 disables it.
    pub horizon_weight: f64,
    /// Largest robot pitch (degrees) the horizon guard allows.
    pub max_pitch_deg: f64,
    /// Whether the trained batch norms use batch statistics (burn/PyTorch training behaviour)
    /// or, `false`, their running statistics, kept fixed (as after AdaBN). With batch
    /// statistics the training forward differs from the inference forward the tethers'
    /// references were computed with: on a 48-pair target the first step's tether was 34 px
    /// and the border tether 74 px before any weight had changed.
    pub batch_statistics: bool,
    /// Which model's soft border points the border and intercept tethers hold: `adapted` the
    /// model stage 1 starts from (after AdaBN), `source` the source checkpoint's (before
    /// AdaBN), or `best_fit` (default) both, keeping the stage-1 result that fits the prior
    /// better. Not in the paper; see `docs/adaptation.md` ("Choosing the border reference by
    /// the prior fit").
    pub border_reference: BorderReference,
}

/// The reference of stage 1's border and intercept tethers (`stage1.border_reference`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BorderReference {
    /// The model stage 1 starts from (after AdaBN, where AdaBN runs).
    Adapted,
    /// The source checkpoint, before AdaBN.
    Source,
    /// Both: stage 1 runs once with each reference (from the same weights, same batches), and
    /// the run continues with the result whose predictions on the adapt pairs fit the target's
    /// geometric prior better (lower median misfit, [`adacrop_geometry::PseudoLabeler::misfit`];
    /// `adapted` on a tie). Label-free; twice stage 1's time.
    BestFit,
}

impl BorderReference {
    /// The config name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Adapted => "adapted",
            Self::Source => "source",
            Self::BestFit => "best_fit",
        }
    }
}

impl Default for Stage1Config {
    fn default() -> Self {
        Self {
            steps: 20,
            batch_pairs: 64,
            optimizer: OptimizerConfig {
                lr: 2e-4,
                weight_decay: 0.01,
                ..OptimizerConfig::default()
            },
            schedule: ScheduleConfig {
                kind: ScheduleKind::Constant,
                warmup_fraction: 0.0,
                min_lr_ratio: 1.0,
            },
            parts: TrainPhase::AdaptStage1.default_parts().into(),
            tether_weight: 0.5,
            sharpness_weight: 10.0,
            border_tether_weight: 0.5,
            intercept_tether_weight: 0.5,
            horizon_weight: 1.0,
            max_pitch_deg: 5.0,
            batch_statistics: false,
            border_reference: BorderReference::BestFit,
        }
    }
}

/// Which batch norms AdaBN re-estimates on the target (`adabn`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdabnScope {
    /// None: the paper's procedure.
    Off,
    /// The two batch norms of up block 1, the layers that meet the encoder's (shifted)
    /// features; block 2 keeps the source statistics, which the intercept heatmaps were
    /// calibrated with.
    Block1,
    /// All four batch norms.
    All,
}

impl AdabnScope {
    /// The decoder's batch norms this scope re-estimates (`None` for `off`).
    pub fn batch_norms(self) -> Option<BatchNormScope> {
        match self {
            Self::Off => None,
            Self::Block1 => Some(BatchNormScope::Block1),
            Self::All => Some(BatchNormScope::All),
        }
    }
}

/// Which weights an adaptation run keeps at the end (`stage2.keep`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeepRule {
    /// The last completed step's weights.
    Last,
    /// Label-free model selection: the weights (after AdaBN / stage 1 / an iteration) whose
    /// predictions the method's pseudo-label selection accepts most often, the earlier on a tie.
    /// For `oracle` (true labels, always all accepted) it is the last step.
    MostAccepted,
    /// Label-free, per keypoint, step by step: the source model is the first candidate, and
    /// each step (AdaBN, stage 1, each stage-2 iteration) replaces its predecessor only when its
    /// evidence ([`super::evidence`]: VP stereo disparity, intercept disparity against the
    /// prior's, flip consistency) is better on at least one keypoint and worse on none
    /// (`stage2.evidence` sets by how much); a rejected step is undone, and a rejected stage-2
    /// iteration ends stage 2. For `oracle` every step is kept.
    Evidence,
}

/// Stage 2: pseudo-label the intercepts and fine-tune.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage2Config {
    /// Pseudo-labelling iterations (predict, select, fine-tune). Paper: 5.
    pub iterations: usize,
    /// Passes over the iteration's pseudo-labelled images.
    pub epochs_per_iteration: usize,
    /// Images per optimiser step.
    pub batch_size: usize,
    /// AdamW.
    pub optimizer: OptimizerConfig,
    /// The decoder parts stage 2 updates (default: head + block 2 + block-1 batch norms,
    /// `TrainPhase::AdaptStage2`).
    pub parts: PartsConfig,
    /// Horizontal-flip augmentation (each sample flipped with probability 1/2 per epoch).
    pub flip: bool,
    /// Whether the trained batch norms normalise with the statistics of each fine-tuning batch
    /// (burn's and PyTorch's training behaviour, which also moves the running statistics
    /// towards the pseudo-labelled images) or, `false`, with their running statistics, which
    /// stay as they are (the scale and shift still learn). The pseudo-labelled images are a
    /// small, selected subset of the target (the ones the prior accepts), so their batch
    /// statistics are biased and noisy.
    pub batch_statistics: bool,
    /// Which weights the run keeps (see [`KeepRule`]). The paper keeps the last; a fine-tuning
    /// round on few or wrong pseudo-labels can make the predictions less consistent with the
    /// prior, which this rule notices without labels.
    pub keep: KeepRule,
    /// The thresholds of `keep = evidence`.
    pub evidence: EvidenceRule,
    /// How the geometric prior's checks become pseudo-labels (`geometric` only): `intercept`
    /// (default) labels each intercept whose two stereo predictions agree with the prior, in
    /// both images; `image` labels an image whose own prediction passes the range and base-width
    /// checks and transfers it to the mate (the paper's per-image reading); `intercept_width`
    /// also completes an intercept the prior rejects from the accepted one through the base
    /// width (not in the paper); `fit` labels every pair that passed the pair-level checks with
    /// the prior's triangle fitted to its four intercept predictions (not in the paper). See
    /// `docs/adaptation.md` for the measured label errors of each.
    pub selection: SelectionRule,
    /// The geometric-prior test (`geometric` only).
    pub tolerances: PseudoLabelTolerances,
    /// Whether each iteration predicts its pseudo-labels with the current weights composed with
    /// each keypoint's held weights and donor (the weights the end-of-run `transfer` would give,
    /// where the donor is still better by that keypoint's evidence) instead of the current
    /// weights alone: a VP that an undone stage 1 improved then gives the pairs their attitude
    /// and VP label. The current weights are the ones fine-tuned (a composed decoder is for
    /// inference only). `keep = evidence` only; not in the paper; `false` = off.
    pub label_with_donors: bool,
}

impl Default for Stage2Config {
    fn default() -> Self {
        Self {
            iterations: 5,
            epochs_per_iteration: 4,
            batch_size: 16,
            optimizer: OptimizerConfig {
                lr: 1e-4,
                weight_decay: 0.01,
                ..OptimizerConfig::default()
            },
            parts: TrainPhase::AdaptStage2.default_parts().into(),
            flip: true,
            batch_statistics: false,
            keep: KeepRule::Evidence,
            evidence: EvidenceRule::default(),
            selection: SelectionRule::Fit,
            tolerances: PseudoLabelTolerances::default(),
            label_with_donors: true,
        }
    }
}

/// The `entropy` baseline's selection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EntropyConfig {
    /// A keypoint's prediction becomes its pseudo-label when its heatmap peak is at least this
    /// (targets peak at 1); an image is used when at least one intercept is.
    pub min_confidence: f64,
}

impl Default for EntropyConfig {
    fn default() -> Self {
        Self {
            min_confidence: 0.5,
        }
    }
}

/// The whole adaptation configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptConfig {
    /// Default method (`--method` overrides it).
    pub method: Method,
    /// Seed of batch order and flips.
    pub seed: u64,
    /// AdaBN before the gate: batch-norm running statistics recomputed over all of the target's
    /// `adapt` images (label-free; Li et al. 2016). A source model whose batch norms carry the
    /// source field's statistics otherwise meets target activations far outside them. `off`
    /// gives the paper's procedure exactly.
    pub adabn: AdabnScope,
    /// The stage-1 gate.
    pub gate: GateConfig,
    /// Stage 1.
    pub stage1: Stage1Config,
    /// Stage 2.
    pub stage2: Stage2Config,
    /// The `entropy` baseline.
    pub entropy: EntropyConfig,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        Self {
            method: Method::Geometric,
            seed: 1,
            adabn: AdabnScope::Block1,
            gate: GateConfig::default(),
            stage1: Stage1Config::default(),
            stage2: Stage2Config::default(),
            entropy: EntropyConfig::default(),
        }
    }
}

impl AdaptConfig {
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
        let g = &self.gate;
        if !(g.vp_disparity_px.is_finite() && g.vp_disparity_px >= 0.0) {
            return Err(invalid(
                "gate.vp_disparity_px",
                format!("must be >= 0, got {}", g.vp_disparity_px),
            ));
        }
        if !(0.0..=1.0).contains(&g.min_fraction) {
            return Err(invalid(
                "gate.min_fraction",
                format!("must be in [0, 1], got {}", g.min_fraction),
            ));
        }
        if let Some(f) = g.horizon_fraction
            && !(0.0..=1.0).contains(&f)
        {
            return Err(invalid(
                "gate.horizon_fraction",
                format!("must be in [0, 1] or null, got {f}"),
            ));
        }
        let s1 = &self.stage1;
        if s1.batch_pairs == 0 {
            return Err(invalid("stage1.batch_pairs", "must be at least 1"));
        }
        s1.optimizer.validate()?;
        s1.schedule.validate()?;
        if !s1.parts.any() {
            return Err(invalid("stage1.parts", "must train at least one part"));
        }
        for (field, w) in [
            ("stage1.tether_weight", s1.tether_weight),
            ("stage1.sharpness_weight", s1.sharpness_weight),
            ("stage1.border_tether_weight", s1.border_tether_weight),
            ("stage1.intercept_tether_weight", s1.intercept_tether_weight),
            ("stage1.horizon_weight", s1.horizon_weight),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(invalid(field, format!("must be >= 0, got {w}")));
            }
        }
        if !(s1.max_pitch_deg.is_finite() && (0.0..45.0).contains(&s1.max_pitch_deg)) {
            return Err(invalid(
                "stage1.max_pitch_deg",
                format!("must be in [0, 45), got {}", s1.max_pitch_deg),
            ));
        }
        let s2 = &self.stage2;
        if s2.epochs_per_iteration == 0 {
            return Err(invalid("stage2.epochs_per_iteration", "must be at least 1"));
        }
        if s2.batch_size == 0 {
            return Err(invalid("stage2.batch_size", "must be at least 1"));
        }
        s2.optimizer.validate()?;
        if !s2.parts.any() {
            return Err(invalid("stage2.parts", "must train at least one part"));
        }
        let e = &s2.evidence;
        for (field, v) in [
            ("stage2.evidence.max_worse", e.max_worse),
            ("stage2.evidence.min_better", e.min_better),
            ("stage2.evidence.slack_px", e.slack_px),
            (
                "stage2.evidence.vp_donor_max_flip_rise",
                e.vp_donor_max_flip_rise,
            ),
            (
                "stage2.evidence.intercept_donor_max_flip_rise",
                e.intercept_donor_max_flip_rise,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, format!("must be >= 0, got {v}")));
            }
        }
        s2.tolerances.validate().map_err(ConfigError::Tolerances)?;
        let c = self.entropy.min_confidence;
        if !c.is_finite() {
            return Err(invalid(
                "entropy.min_confidence",
                format!("must be finite, got {c}"),
            ));
        }
        Ok(())
    }

    /// The resolved config as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|_| "{}".to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_match_the_paper() -> Result<(), ConfigError> {
        let c = AdaptConfig::from_json("{}", "t")?;
        assert_eq!(c, AdaptConfig::default());
        assert_eq!(AdaptConfig::from_json(&c.to_json(), "t")?, c);
        assert_eq!(c.gate.vp_disparity_px, 10.0);
        assert_eq!(c.gate.min_fraction, 0.5);
        assert_eq!(c.stage1.batch_pairs, 64);
        assert_eq!(c.stage1.optimizer.weight_decay, 0.01);
        assert_eq!(c.stage2.iterations, 5);
        assert_eq!(
            TrainableParts::from(c.stage2.parts),
            TrainPhase::AdaptStage2.default_parts()
        );
        Ok(())
    }

    #[test]
    fn shipped_config_is_the_default() -> Result<(), ConfigError> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/adapt.json");
        assert_eq!(AdaptConfig::load(&path)?, AdaptConfig::default());
        Ok(())
    }

    #[test]
    fn paper_config_is_the_paper_with_no_addition() -> Result<(), ConfigError> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/adapt-paper.json");
        let c = AdaptConfig::load(&path)?;
        // The paper's parameter sets and values.
        assert_eq!(c.method, Method::Geometric);
        assert_eq!(c.gate.vp_disparity_px, 10.0);
        assert_eq!(c.gate.min_fraction, 0.5);
        assert_eq!(c.stage1.batch_pairs, 64);
        assert_eq!(c.stage1.optimizer.weight_decay, 0.01);
        assert_eq!(
            TrainableParts::from(c.stage1.parts),
            TrainPhase::AdaptStage1.default_parts()
        );
        assert_eq!(
            TrainableParts::from(c.stage2.parts),
            TrainPhase::AdaptStage2.default_parts()
        );
        assert_eq!(c.stage2.iterations, 5);
        assert!(c.stage2.flip);
        assert_eq!(c.stage2.optimizer.weight_decay, 0.01);
        // No addition beyond the paper is active.
        assert_eq!(c.adabn, AdabnScope::Off);
        assert_eq!(c.gate.horizon_fraction, None);
        let s1 = &c.stage1;
        for (name, w) in [
            ("tether", s1.tether_weight),
            ("sharpness", s1.sharpness_weight),
            ("border tether", s1.border_tether_weight),
            ("intercept tether", s1.intercept_tether_weight),
            ("horizon", s1.horizon_weight),
        ] {
            assert_eq!(w, 0.0, "stage 1 {name} term active");
        }
        assert_eq!(s1.border_reference, BorderReference::Adapted);
        assert!(!s1.batch_statistics && !c.stage2.batch_statistics);
        assert_eq!(c.stage2.keep, KeepRule::Last);
        assert_eq!(c.stage2.selection, SelectionRule::Image);
        assert!(!c.stage2.evidence.flip_veto && !c.stage2.evidence.vp_transfer);
        assert!(!c.stage2.evidence.intercept_transfer && !c.stage2.evidence.hold_unimproved);
        assert!(!c.stage2.label_with_donors);
        // Everything else is the shipped config's.
        let shipped = AdaptConfig::default();
        assert_eq!(c.stage2.tolerances, shipped.stage2.tolerances);
        assert_eq!(c.stage1.steps, shipped.stage1.steps);
        Ok(())
    }

    #[test]
    fn unknown_fields_are_named() {
        for (json, name) in [
            (r#"{"stage3": {}}"#, "stage3"),
            (r#"{"stage1": {"stepz": 3}}"#, "stepz"),
            (r#"{"stage1": {"parts": {"block3": true}}}"#, "block3"),
            (r#"{"stage2": {"tolerances": {"slack": 1}}}"#, "slack"),
        ] {
            let msg = AdaptConfig::from_json(json, "t")
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(msg.contains(name), "{json}: {msg}");
        }
    }

    /// `stage1.border_reference` reads every value and names the valid ones for a typo.
    #[test]
    fn border_reference_parses() -> Result<(), ConfigError> {
        for r in [
            BorderReference::Adapted,
            BorderReference::Source,
            BorderReference::BestFit,
        ] {
            let json = format!(r#"{{"stage1": {{"border_reference": "{}"}}}}"#, r.name());
            assert_eq!(
                AdaptConfig::from_json(&json, "t")?.stage1.border_reference,
                r
            );
        }
        assert_eq!(
            AdaptConfig::default().stage1.border_reference,
            BorderReference::BestFit
        );
        let msg = AdaptConfig::from_json(r#"{"stage1": {"border_reference": "sorce"}}"#, "t")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            msg.contains("sorce")
                && msg.contains("adapted")
                && msg.contains("source")
                && msg.contains("best_fit"),
            "{msg}"
        );
        Ok(())
    }

    #[test]
    fn out_of_range_values_name_their_field() {
        for (json, field) in [
            (r#"{"gate": {"min_fraction": 1.5}}"#, "gate.min_fraction"),
            (
                r#"{"gate": {"horizon_fraction": -0.1}}"#,
                "gate.horizon_fraction",
            ),
            (r#"{"stage1": {"batch_pairs": 0}}"#, "stage1.batch_pairs"),
            (
                r#"{"stage1": {"tether_weight": -1}}"#,
                "stage1.tether_weight",
            ),
            (
                r#"{"stage1": {"sharpness_weight": -1}}"#,
                "stage1.sharpness_weight",
            ),
            (
                r#"{"stage1": {"border_tether_weight": -0.5}}"#,
                "stage1.border_tether_weight",
            ),
            (
                r#"{"stage1": {"max_pitch_deg": 90}}"#,
                "stage1.max_pitch_deg",
            ),
            (
                r#"{"stage2": {"parts": {"block1_convs": false, "block1_norms": false, "block2": false, "head": false}}}"#,
                "stage2.parts",
            ),
            (r#"{"stage2": {"batch_size": 0}}"#, "stage2.batch_size"),
        ] {
            match AdaptConfig::from_json(json, "t") {
                Err(ConfigError::Invalid { field: f, .. }) => assert_eq!(f, field, "{json}"),
                other => panic!("{json}: expected Invalid({field}), got {other:?}"),
            }
        }
    }
}
