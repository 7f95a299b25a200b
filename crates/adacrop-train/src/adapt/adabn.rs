//! AdaBN: the decoder's batch-norm running statistics recomputed over the target's images.

use adacrop_model::decoder::KeypointDecoder;
use burn::module::Module;
use burn::tensor::Device;

use super::config::AdabnScope;
use crate::error::TrainError;
use crate::features::FeatureTable;
use crate::source::INFERENCE_BATCH;

/// AdaBN: `decoder` with its batch norms' running statistics (those of `scope`) recomputed over
/// the features of rows `0..rows` (unflipped), in inference mode (the weights are unchanged).
pub(super) fn recompute_batch_norm(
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
