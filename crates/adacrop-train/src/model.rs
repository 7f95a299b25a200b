//! A trained keypoint model as the training crate uses it: the decoder with its heatmap codec
//! and checkpoint meta (encoder, training camera), saved and loaded through
//! `adacrop_model::checkpoint`, with the checks that refuse another encoder or camera, and
//! batched prediction.

use std::path::Path;

use adacrop_geometry::Intrinsics;
use adacrop_model::checkpoint::{
    CheckpointMeta, load_checkpoint, resolve_checkpoint_dir, save_checkpoint,
};
use adacrop_model::codec::{DecodedKeypoints, HeatmapCodec};
use adacrop_model::decoder::KeypointDecoder;
use adacrop_model::encoder::EncoderId;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::error::TrainError;

/// A decoder with everything needed to use it.
#[derive(Debug, Clone)]
pub struct TrainedModel {
    /// The decoder.
    pub decoder: KeypointDecoder,
    /// Its codec (built from `meta.codec`).
    pub codec: HeatmapCodec,
    /// The checkpoint meta (decoder and codec configs, encoder, camera, provenance).
    pub meta: CheckpointMeta,
}

impl TrainedModel {
    /// Save as a versioned checkpoint folder `dir` (weights and meta written atomically).
    pub fn save(&self, dir: &Path) -> Result<(), TrainError> {
        Ok(save_checkpoint(dir, &self.decoder, &self.meta)?)
    }

    /// Load a checkpoint (a checkpoint folder, or a run folder holding `checkpoint/`).
    pub fn load(path: &Path, device: &Device) -> Result<Self, TrainError> {
        let dir = resolve_checkpoint_dir(path)?;
        let (decoder, meta) = load_checkpoint(&dir, device)?;
        let codec = HeatmapCodec::new(meta.codec.clone())?;
        Ok(Self {
            decoder,
            codec,
            meta,
        })
    }

    /// Refuse a camera that differs from the training camera (image size or intrinsics;
    /// mount and field may differ). `what` names the data in the message.
    pub fn check_camera(&self, camera: &Intrinsics, what: &str) -> Result<(), TrainError> {
        self.meta
            .check_camera(camera)
            .map_err(|source| TrainError::CameraMismatch {
                data: what.to_string(),
                source,
            })
    }

    /// Refuse an encoder other than the one the decoder was trained on.
    pub fn check_encoder(&self, id: &EncoderId) -> Result<(), TrainError> {
        self.meta
            .check_encoder(id)
            .map_err(TrainError::EncoderMismatch)
    }

    /// Decoded keypoints of a feature batch (inference mode).
    ///
    /// # Shapes
    /// - `features`: `[N, D, h, w]` on the decoder's device
    pub fn predict(&self, features: Tensor<4>) -> Result<Vec<DecodedKeypoints>, TrainError> {
        let heatmaps = self.decoder.valid().forward(features);
        Ok(self.codec.decode_batch(heatmaps)?)
    }
}
