//! A trained keypoint model as the training crate uses it: the decoder, its heatmap codec, the
//! encoder it was trained on and the training camera — saved to and loaded from a checkpoint
//! folder, with the checks that refuse a different encoder or camera, and batched prediction.

use std::path::{Path, PathBuf};

use adacrop_geometry::{Intrinsics, KeypointTriple};
use adacrop_model::codec::{DecodedKeypoints, HeatmapCodec, HeatmapCodecConfig};
use adacrop_model::decoder::{KeypointDecoder, KeypointDecoderConfig};
use adacrop_model::encoder::{EncoderId, EncoderSpec};
use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::TrainError;
use crate::runlog::{read_json, write_bytes, write_json};

/// Format tag of a checkpoint's `meta.json`.
pub const CHECKPOINT_FORMAT: &str = "adacrop-checkpoint/1";

/// What a checkpoint records beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// Always [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// The encoder the decoder was trained on.
    pub encoder_id: EncoderId,
    /// How to rebuild that encoder.
    pub encoder_spec: EncoderSpec,
    /// The training camera (image size and intrinsics); datasets must match it.
    pub camera: Intrinsics,
    /// Decoder architecture.
    pub decoder: KeypointDecoderConfig,
    /// Heatmap codec.
    pub codec: HeatmapCodecConfig,
    /// Which training produced it (`source`, `adapt-...`) and at which epoch.
    pub trained_by: String,
}

/// A decoder with everything needed to use it.
#[derive(Debug, Clone)]
pub struct TrainedModel {
    /// The decoder.
    pub decoder: KeypointDecoder,
    /// Its codec.
    pub codec: HeatmapCodec,
    /// Metadata.
    pub meta: CheckpointMeta,
}

/// The weights file inside a checkpoint folder.
pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join("decoder.bpk")
}

/// The metadata file inside a checkpoint folder.
pub fn meta_path(dir: &Path) -> PathBuf {
    dir.join("meta.json")
}

/// Resolve what the user pointed at: a run folder (its `checkpoint/`) or a checkpoint folder.
pub fn resolve_checkpoint_dir(path: &Path) -> Result<PathBuf, TrainError> {
    if meta_path(path).is_file() {
        return Ok(path.to_path_buf());
    }
    let inner = path.join("checkpoint");
    if meta_path(&inner).is_file() {
        return Ok(inner);
    }
    Err(TrainError::RunFolder(format!(
        "{}: neither a checkpoint folder (meta.json + decoder.bpk) nor a run folder with checkpoint/",
        path.display()
    )))
}

impl TrainedModel {
    /// Save into `dir` (created): weights first, then `meta.json`, each atomically.
    pub fn save(&self, dir: &Path) -> Result<(), TrainError> {
        std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        let bytes = canonical_ids(self.decoder.valid())
            .into_record()
            .into_bytes()
            .map_err(|e| TrainError::Record(e.to_string()))?;
        write_bytes(&weights_path(dir), &bytes)?;
        write_json(&meta_path(dir), &self.meta)
    }

    /// Load a checkpoint (a checkpoint folder or a run folder) onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self, TrainError> {
        let dir = resolve_checkpoint_dir(path)?;
        let meta: CheckpointMeta = read_json(&meta_path(&dir))?;
        if meta.format != CHECKPOINT_FORMAT {
            return Err(TrainError::RunFolder(format!(
                "{}: checkpoint format `{}`, this build reads `{CHECKPOINT_FORMAT}`",
                dir.display(),
                meta.format
            )));
        }
        let wpath = weights_path(&dir);
        let bytes = std::fs::read(&wpath).map_err(|e| TrainError::io(&wpath, e))?;
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes))
            .map_err(|e| TrainError::Record(e.to_string()))?;
        let decoder = meta
            .decoder
            .init(device)
            .try_load_record(record)
            .map_err(|e| TrainError::Record(format!("{}: {e}", wpath.display())))?;
        let codec =
            HeatmapCodec::new(meta.codec.clone()).map_err(|e| TrainError::Model(e.to_string()))?;
        Ok(Self {
            decoder,
            codec,
            meta,
        })
    }

    /// Refuse a dataset camera that differs from the training camera (image size or
    /// intrinsics; mount and field may differ).
    pub fn check_camera(&self, camera: &Intrinsics, what: &str) -> Result<(), TrainError> {
        check_camera(&self.meta.camera, camera, what)
    }

    /// Refuse an encoder other than the one the decoder was trained on.
    pub fn check_encoder(&self, id: &EncoderId) -> Result<(), TrainError> {
        if *id != self.meta.encoder_id {
            return Err(TrainError::Mismatch(format!(
                "the checkpoint was trained on encoder `{}` but the features come from `{}`; \
                 features of another encoder (or weights, or input size) are meaningless to this decoder",
                self.meta.encoder_id.slug(),
                id.slug()
            )));
        }
        Ok(())
    }

    /// Heatmaps and decoded keypoints of a feature batch (inference mode).
    ///
    /// # Shapes
    /// - `features`: `[N, D, h, w]` on the decoder's device
    pub fn predict(&self, features: Tensor<4>) -> Result<Vec<DecodedKeypoints>, TrainError> {
        let heatmaps = self.decoder.valid().forward(features);
        self.codec
            .decode_batch(heatmaps)
            .map_err(|e| TrainError::Model(e.to_string()))
    }
}

/// Compare two cameras: equal image size, intrinsics within 1e-6 px.
pub fn check_camera(
    trained: &Intrinsics,
    found: &Intrinsics,
    what: &str,
) -> Result<(), TrainError> {
    if (trained.width, trained.height) != (found.width, found.height) {
        return Err(TrainError::Mismatch(format!(
            "{what}: images are {}x{} but the checkpoint was trained on {}x{}; \
             retrain or resample the dataset to the training camera",
            found.width, found.height, trained.width, trained.height
        )));
    }
    let pairs = [
        ("fx", trained.fx, found.fx),
        ("fy", trained.fy, found.fy),
        ("cx", trained.cx, found.cx),
        ("cy", trained.cy, found.cy),
    ];
    for (name, a, b) in pairs {
        if (a - b).abs() > 1e-6 {
            return Err(TrainError::Mismatch(format!(
                "{what}: camera intrinsic {name} = {b} differs from the training camera's {a}; \
                 the decoder's keypoints would be wrong for this camera"
            )));
        }
    }
    Ok(())
}

/// Keypoint triple and confidences of a decoded prediction, as plain arrays.
pub fn decoded_parts(d: &DecodedKeypoints) -> (KeypointTriple, [f64; 3]) {
    (d.keypoints, d.confidence.map(f64::from))
}

/// Renumber parameter ids `0, 1, 2, ...` in traversal order, so a saved checkpoint's bytes depend
/// only on its weights (burn draws parameter ids at random; optimiser state is not saved here).
pub fn canonical_ids<M: Module>(module: M) -> M {
    struct Renumber(u64);
    impl ModuleMapper for Renumber {
        fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.id = ParamId::from(self.0);
            self.0 += 1;
            param
        }
    }
    module.map(&mut Renumber(0))
}
