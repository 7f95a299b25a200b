//! The demo's sizes per preset (`--quick`, default, `--full`) and the training and adaptation
//! configs they resolve to; everything a demo run does is fixed by its [`Plan`].

use adacrop_train::SourceTrainConfig;
use adacrop_train::adapt::{AdaptConfig, Method};
use adacrop_train::config::EncoderSection;
use serde::{Deserialize, Serialize};

/// Which size of demo to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// A first look (under 3 minutes on 2 cores).
    Quick,
    /// The default (under 15 minutes on 2 cores).
    Default,
    /// Paper-scale sets (300 adaptation pairs and 50 labelled val images per target).
    Full,
}

impl Preset {
    /// Stable name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Quick => "quick",
            Preset::Default => "default",
            Preset::Full => "full",
        }
    }

    /// The dataset, training and adaptation sizes of this preset.
    pub fn sizes(self) -> Sizes {
        match self {
            Preset::Default => Sizes {
                source_frames: 230,
                source_val: 30,
                target_adapt: 96,
                target_val: 48,
                supersample: 2,
                epochs: 16,
                stage1_steps: 8,
                stage1_batch_pairs: 32,
                stage2_iterations: 5,
                stage2_epochs: 4,
            },
            Preset::Quick => Sizes {
                source_frames: 60,
                source_val: 12,
                target_adapt: 16,
                target_val: 8,
                supersample: 1,
                epochs: 8,
                stage1_steps: 4,
                stage1_batch_pairs: 16,
                stage2_iterations: 3,
                stage2_epochs: 1,
            },
            Preset::Full => Sizes {
                source_frames: 1000,
                source_val: 100,
                target_adapt: 300,
                target_val: 50,
                supersample: 2,
                epochs: 30,
                stage1_steps: 30,
                stage1_batch_pairs: 64,
                stage2_iterations: 5,
                stage2_epochs: 3,
            },
        }
    }
}

/// Dataset, training and adaptation sizes of a run (a [`Preset`]'s, or `cargo xtask fields`'
/// own smallest sizes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sizes {
    /// Source frames in total (`source_val` of them are `val`, the rest `train`).
    pub source_frames: usize,
    /// Labelled source val frames.
    pub source_val: usize,
    /// Target `adapt` frames (stereo pairs; their labels are never used except by `oracle`).
    pub target_adapt: usize,
    /// Labelled target `val` frames (Table I is measured on them).
    pub target_val: usize,
    /// Renderer supersampling per axis.
    pub supersample: usize,
    /// Source training epochs.
    pub epochs: usize,
    /// Stage-1 optimiser steps.
    pub stage1_steps: usize,
    /// Stereo pairs per stage-1 step (the paper uses 64).
    pub stage1_batch_pairs: usize,
    /// Stage-2 pseudo-labelling iterations.
    pub stage2_iterations: usize,
    /// Stage-2 epochs per iteration.
    pub stage2_epochs: usize,
}

/// One target field of the demo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetPlan {
    /// Shipped domain name (also the dataset folder name under `data/`).
    pub domain: String,
    /// Rig of the target (`None`: the default rig). The orchard uses `configs/rigs/orchard.json`
    /// (higher, more tilted camera; its domain file sets the 5 m row spacing), compiled in as
    /// [`ORCHARD_RIG_JSON`].
    pub rig: Option<String>,
}

/// Everything that decides what a demo run computes. Serialised (as `demo.json` and the
/// report's `plan`) with the sizes' fields beside the others, in declaration order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// The preset the sizes come from.
    pub preset: Preset,
    /// Seed of every dataset, of training and of adaptation.
    pub seed: u64,
    /// The source domain.
    pub source_domain: String,
    /// The preset's sizes.
    #[serde(flatten)]
    pub sizes: Sizes,
    /// Adaptation methods run on every target, in order.
    pub methods: Vec<String>,
    /// The targets.
    pub targets: Vec<TargetPlan>,
    /// Val images per target in `figure.png`.
    pub figure_images: usize,
    /// The frozen encoder (default: the built-in encoder at 112x154, as
    /// `configs/train-source.json`).
    #[serde(default)]
    pub encoder: EncoderSection,
}

/// The orchard rig as shipped in `configs/rigs/orchard.json` (compiled in by adacrop-synth, so
/// the demo does not depend on the working directory).
pub use adacrop_synth::ORCHARD_RIG_JSON;

impl Plan {
    /// The sizes of `preset`, with `seed`.
    pub fn new(preset: Preset, seed: u64) -> Self {
        let target = |domain: &str, rig: Option<&str>| TargetPlan {
            domain: domain.to_string(),
            rig: rig.map(str::to_string),
        };
        Plan {
            preset,
            seed,
            source_domain: "early-corn".to_string(),
            sizes: preset.sizes(),
            methods: ["geometric", "entropy", "oracle"]
                .map(String::from)
                .to_vec(),
            targets: vec![
                target("late-green-corn", None),
                target("late-brown-corn", None),
                target("orchard", Some("configs/rigs/orchard.json")),
            ],
            figure_images: match preset {
                Preset::Quick => 2,
                Preset::Default | Preset::Full => 3,
            },
            encoder: EncoderSection::default(),
        }
    }

    /// The source training config: `configs/train-source.json`'s defaults with the plan's
    /// encoder, epochs and seed.
    pub fn train_config(&self) -> SourceTrainConfig {
        SourceTrainConfig {
            encoder: self.encoder.clone(),
            epochs: self.sizes.epochs,
            seed: self.seed,
            ..SourceTrainConfig::default()
        }
    }

    /// The adaptation config of `method`: `configs/adapt.json`'s defaults with the plan's step
    /// counts and seed.
    pub fn adapt_config(&self, method: Method) -> AdaptConfig {
        let mut c = AdaptConfig {
            method,
            seed: self.seed,
            ..AdaptConfig::default()
        };
        let s = &self.sizes;
        c.stage1.steps = s.stage1_steps;
        c.stage1.batch_pairs = s.stage1_batch_pairs;
        c.stage2.iterations = s.stage2_iterations;
        c.stage2.epochs_per_iteration = s.stage2_epochs;
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_grow_and_configs_validate() {
        let q = Plan::new(Preset::Quick, 1);
        let d = Plan::new(Preset::Default, 1);
        let f = Plan::new(Preset::Full, 1);
        let (qs, ds, fs) = (&q.sizes, &d.sizes, &f.sizes);
        assert!(qs.source_frames < ds.source_frames && ds.source_frames < fs.source_frames);
        assert!(qs.target_adapt < ds.target_adapt && ds.target_adapt < fs.target_adapt);
        assert_eq!(fs.target_adapt, 300, "paper-scale adaptation set");
        assert_eq!(fs.target_val, 50, "paper-scale labelled val set");
        for p in [&q, &d, &f] {
            assert!(p.sizes.source_val < p.sizes.source_frames);
            p.train_config()
                .validate()
                .map_err(|e| e.to_string())
                .unwrap_or_else(|e| panic!("{e}"));
            for m in &p.methods {
                let method = Method::parse(m).unwrap_or_else(|| panic!("method {m}"));
                let c = p.adapt_config(method);
                assert_eq!(c.method, method);
                assert_eq!(c.stage2.iterations, p.sizes.stage2_iterations);
                c.validate().unwrap_or_else(|e| panic!("{e}"));
            }
        }
    }

    /// `demo.json` and the report's `plan`: the sizes sit beside the other fields, in order, and
    /// read back into the same plan.
    #[test]
    fn plan_json_is_flat_and_reads_back() -> Result<(), serde_json::Error> {
        let plan = Plan::new(Preset::Quick, 7);
        let json = serde_json::to_string(&plan)?;
        assert_eq!(
            json,
            "{\"preset\":\"quick\",\"seed\":7,\"source_domain\":\"early-corn\",\
             \"source_frames\":60,\"source_val\":12,\"target_adapt\":16,\"target_val\":8,\
             \"supersample\":1,\"epochs\":8,\"stage1_steps\":4,\"stage1_batch_pairs\":16,\
             \"stage2_iterations\":3,\"stage2_epochs\":1,\
             \"methods\":[\"geometric\",\"entropy\",\"oracle\"],\
             \"targets\":[{\"domain\":\"late-green-corn\",\"rig\":null},\
             {\"domain\":\"late-brown-corn\",\"rig\":null},\
             {\"domain\":\"orchard\",\"rig\":\"configs/rigs/orchard.json\"}],\
             \"figure_images\":2,\
             \"encoder\":{\"name\":\"builtin\",\"weights\":null,\"input_size\":[112,154]}}"
        );
        assert_eq!(serde_json::from_str::<Plan>(&json)?, plan);
        // A plan written before the encoder field (an older report.json) reads with the
        // built-in encoder.
        let older = json.replace(
            ",\"encoder\":{\"name\":\"builtin\",\"weights\":null,\"input_size\":[112,154]}",
            "",
        );
        assert_ne!(older, json);
        assert_eq!(serde_json::from_str::<Plan>(&older)?, plan);
        Ok(())
    }

    #[test]
    fn orchard_rig_is_the_shipped_file() {
        let rig = adacrop_geometry::Rig::from_json_str(ORCHARD_RIG_JSON, "orchard")
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(rig.field.row_spacing_m > 1.0);
    }
}
