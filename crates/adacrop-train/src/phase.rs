//! The training phases of AdaCropFollow and which decoder parameters each updates by default
//! (the policy; the decoder's parameter groups are `adacrop_model::decoder::TrainableParts`).

use adacrop_model::decoder::TrainableParts;
use serde::{Deserialize, Serialize};

/// A training phase of AdaCropFollow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainPhase {
    /// Supervised source-domain training: the whole decoder (701,379 parameters for D = 384).
    Source,
    /// Adaptation stage 1 (stereo vanishing-point consistency): by default the whole decoder
    /// (`stage1.parts` chooses otherwise).
    AdaptStage1,
    /// Adaptation stage 2 (pseudo-labelled intercepts): head + block 2 + block-1 batch norms
    /// (111,555 parameters; the paper's 111,360 leaves out the head's 195).
    AdaptStage2,
}

impl TrainPhase {
    /// All phases, in training order.
    pub const ALL: [TrainPhase; 3] = [
        TrainPhase::Source,
        TrainPhase::AdaptStage1,
        TrainPhase::AdaptStage2,
    ];

    /// Stable name (`source`, `adapt-stage1`, `adapt-stage2`).
    pub fn name(self) -> &'static str {
        match self {
            TrainPhase::Source => "source",
            TrainPhase::AdaptStage1 => "adapt-stage1",
            TrainPhase::AdaptStage2 => "adapt-stage2",
        }
    }

    /// The parts this phase updates by default (for a decoder:
    /// `decoder.with_trainable(phase.default_parts())`).
    pub fn default_parts(self) -> TrainableParts {
        match self {
            TrainPhase::Source | TrainPhase::AdaptStage1 => TrainableParts::ALL,
            TrainPhase::AdaptStage2 => TrainableParts {
                block1_convs: false,
                block1_norms: true,
                block2: true,
                head: true,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use adacrop_model::backend::default_device;
    use adacrop_model::decoder::KeypointDecoderConfig;

    /// The paper's decoder (D = 384): the phases train 701,379, 701,379 and 111,555 parameters.
    #[test]
    fn phases_train_the_paper_parameter_counts() {
        let decoder = KeypointDecoderConfig::new().init(&default_device());
        let counts: Vec<usize> = TrainPhase::ALL
            .iter()
            .map(|p| decoder.trainable_count(p.default_parts()))
            .collect();
        assert_eq!(counts, [701_379, 701_379, 111_555]);
        assert_eq!(decoder.param_counts().total, 701_379);
    }

    #[test]
    fn names_are_the_serde_names() -> Result<(), serde_json::Error> {
        for phase in TrainPhase::ALL {
            assert_eq!(
                serde_json::to_string(&phase)?,
                format!("\"{}\"", phase.name())
            );
        }
        Ok(())
    }
}
