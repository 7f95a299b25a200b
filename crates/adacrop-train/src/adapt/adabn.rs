//! AdaBN: the decoder's batch-norm running statistics recomputed over the target's images.

use adacrop_model::decoder::{BatchNormScope, KeypointDecoder};
use burn::tensor::Device;

use crate::error::TrainError;
use crate::features::FeatureTable;
use crate::source::INFERENCE_BATCH;

/// AdaBN: `decoder` with the running statistics of its batch norms in `scope` recomputed over
/// the features of rows `0..rows` (unflipped), in inference mode (the weights are unchanged).
pub(super) fn recompute_batch_norm(
    decoder: &KeypointDecoder,
    table: &FeatureTable,
    rows: usize,
    scope: BatchNormScope,
    device: &Device,
) -> Result<KeypointDecoder, TrainError> {
    let items: Vec<(usize, bool)> = (0..rows).map(|i| (i, false)).collect();
    let batches = items
        .chunks(INFERENCE_BATCH)
        .map(|chunk| table.batch(chunk, device))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(decoder.with_adapted_batch_norms(&batches, scope))
}
