//! The versioned decoder checkpoint (format `adacrop-checkpoint/1`): a folder holding the
//! decoder weights as safetensors and a JSON meta file (decoder and codec configs, encoder id
//! and spec, training camera, provenance), both written atomically.
//!
//! Layout of a checkpoint folder:
//! - `decoder.safetensors`: every decoder tensor by its dotted module path
//!   (`block1.conv1.weight`, `block1.bn1.running_mean`, ..., `head.bias`), f32;
//! - `checkpoint.json`: [`CheckpointMeta`], including the SHA-256 of the weight file, so a
//!   weight file that does not belong to the meta (e.g. a save interrupted between the two
//!   renames) is detected on load.
//!
//! The weights are written first, the meta last: a checkpoint is complete when its meta exists
//! and the hash matches.

use std::path::{Path, PathBuf};

use adacrop_geometry::Intrinsics;
use burn::module::Module;
use burn::store::{ApplyError, ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::codec::HeatmapCodecConfig;
use crate::decoder::{KeypointDecoder, KeypointDecoderConfig};
use crate::encoder::{EncoderId, EncoderSpec, PATCH};

/// Format tag of this checkpoint version.
pub const CHECKPOINT_FORMAT: &str = "adacrop-checkpoint/1";
/// File name of the meta file inside a checkpoint folder.
pub const META_FILE: &str = "checkpoint.json";
/// File name of the weight file inside a checkpoint folder.
pub const WEIGHTS_FILE: &str = "decoder.safetensors";

/// Why a checkpoint could not be saved, loaded or used.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// A checkpoint file does not exist.
    #[error("{path}: checkpoint file missing (is this a checkpoint folder?)")]
    MissingFile {
        /// The missing file.
        path: PathBuf,
    },
    /// Reading or writing failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The meta file is not valid JSON for this format.
    #[error("{path}: invalid checkpoint meta: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// serde's message.
        message: String,
    },
    /// The meta file has another format tag.
    #[error(
        "{path}: checkpoint format `{found}` is not supported (expected `{CHECKPOINT_FORMAT}`)"
    )]
    WrongFormat {
        /// The file.
        path: PathBuf,
        /// The tag found (empty when absent).
        found: String,
    },
    /// The weight file's hash differs from the one recorded in the meta.
    #[error("{path}: weight file does not match the meta (sha256 {found}, meta says {expected})")]
    WeightsHashMismatch {
        /// The weight file.
        path: PathBuf,
        /// Hash recorded in the meta.
        expected: String,
        /// Hash of the file.
        found: String,
    },
    /// A tensor in the weight file has another shape than the decoder config implies.
    #[error(
        "tensor `{tensor}` has shape {found:?} in the weight file, the decoder config needs {expected:?}"
    )]
    ShapeMismatch {
        /// Tensor path.
        tensor: String,
        /// Shape from the config.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// Tensors the decoder needs are absent from the weight file.
    #[error("weight file lacks tensors: {0:?}")]
    MissingTensors(Vec<String>),
    /// The weight file holds tensors the decoder does not have.
    #[error("weight file has unexpected tensors: {0:?}")]
    UnexpectedTensors(Vec<String>),
    /// The weight file could not be decoded.
    #[error("weight file: {0}")]
    Weights(String),
    /// The meta contradicts itself (e.g. heatmap size vs encoder input size).
    #[error("inconsistent checkpoint meta: {0}")]
    Inconsistent(String),
    /// The checkpoint was trained with another encoder.
    #[error(
        "checkpoint was trained on encoder `{}`, but features come from `{}`: use the same encoder, weights and input size",
        checkpoint.slug(), given.slug()
    )]
    EncoderMismatch {
        /// The checkpoint's encoder.
        checkpoint: Box<EncoderId>,
        /// The encoder in use.
        given: Box<EncoderId>,
    },
    /// The dataset's camera differs from the training camera.
    #[error(
        "camera mismatch: `{field}` is {given} here but {checkpoint} in the checkpoint's training camera \
         (the network was trained for one image size and intrinsics)"
    )]
    CameraMismatch {
        /// The differing field (`width`, `fx`, ...).
        field: &'static str,
        /// The checkpoint's value.
        checkpoint: f64,
        /// The value given.
        given: f64,
    },
}

/// Everything about a checkpoint except the weights (`checkpoint.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// Always [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// Decoder architecture.
    pub decoder: KeypointDecoderConfig,
    /// Heatmap codec (image size, heatmap size, sigma).
    pub codec: HeatmapCodecConfig,
    /// The frozen encoder the decoder was trained on.
    pub encoder_id: EncoderId,
    /// How to rebuild that encoder (`--encoder`, `--weights`, `--input-size`).
    pub encoder_spec: EncoderSpec,
    /// The training camera (image size and intrinsics).
    pub camera: Intrinsics,
    /// Free-form provenance (command, dataset, epoch, metrics, ...).
    #[serde(default)]
    pub provenance: serde_json::Value,
    /// Hex SHA-256 of `decoder.safetensors` (filled in by [`save_checkpoint`]).
    #[serde(default)]
    pub weights_sha256: String,
}

impl CheckpointMeta {
    /// Meta for a decoder trained on `encoder_id` features of images from `camera`; provenance
    /// empty (set [`CheckpointMeta::provenance`] as needed).
    pub fn new(
        decoder: KeypointDecoderConfig,
        codec: HeatmapCodecConfig,
        encoder_id: EncoderId,
        encoder_spec: EncoderSpec,
        camera: Intrinsics,
    ) -> Self {
        Self {
            format: CHECKPOINT_FORMAT.to_string(),
            decoder,
            codec,
            encoder_id,
            encoder_spec,
            camera,
            provenance: serde_json::Value::Null,
            weights_sha256: String::new(),
        }
    }

    /// Check that the parts of the meta agree: codec image size = camera size, heatmap size =
    /// 4x the encoder's token grid.
    pub fn validate(&self) -> Result<(), CheckpointError> {
        let c = &self.codec;
        if c.image_width != self.camera.width || c.image_height != self.camera.height {
            return Err(CheckpointError::Inconsistent(format!(
                "codec image size {}x{} differs from the camera's {}x{}",
                c.image_width, c.image_height, self.camera.width, self.camera.height
            )));
        }
        let grid = (
            self.encoder_id.input_height / PATCH,
            self.encoder_id.input_width / PATCH,
        );
        let (hh, wh) = self.decoder.heatmap_size(grid);
        if (c.heatmap_height, c.heatmap_width) != (hh, wh) {
            return Err(CheckpointError::Inconsistent(format!(
                "codec heatmaps {}x{} but encoder input {}x{} gives {hh}x{wh}",
                c.heatmap_height,
                c.heatmap_width,
                self.encoder_id.input_height,
                self.encoder_id.input_width
            )));
        }
        Ok(())
    }

    /// Refuse features from another encoder (name, weights or input size).
    pub fn check_encoder(&self, encoder: &EncoderId) -> Result<(), CheckpointError> {
        if &self.encoder_id != encoder {
            return Err(CheckpointError::EncoderMismatch {
                checkpoint: Box::new(self.encoder_id.clone()),
                given: Box::new(encoder.clone()),
            });
        }
        Ok(())
    }

    /// Refuse a camera whose image size or intrinsics differ from the training camera
    /// (intrinsics compared to 1e-6 relative).
    pub fn check_camera(&self, camera: &Intrinsics) -> Result<(), CheckpointError> {
        let a = &self.camera;
        let fields: [(&'static str, f64, f64); 6] = [
            ("width", f64::from(a.width), f64::from(camera.width)),
            ("height", f64::from(a.height), f64::from(camera.height)),
            ("fx", a.fx, camera.fx),
            ("fy", a.fy, camera.fy),
            ("cx", a.cx, camera.cx),
            ("cy", a.cy, camera.cy),
        ];
        for (field, checkpoint, given) in fields {
            let tolerance = 1e-6 * checkpoint.abs().max(given.abs()).max(1.0);
            if (checkpoint - given).abs() > tolerance || !given.is_finite() {
                return Err(CheckpointError::CameraMismatch {
                    field,
                    checkpoint,
                    given,
                });
            }
        }
        Ok(())
    }

    /// [`check_encoder`](Self::check_encoder) and [`check_camera`](Self::check_camera).
    pub fn check_compatible(
        &self,
        encoder: &EncoderId,
        camera: &Intrinsics,
    ) -> Result<(), CheckpointError> {
        self.check_encoder(encoder)?;
        self.check_camera(camera)
    }
}

fn io_error(path: &Path, source: std::io::Error) -> CheckpointError {
    if source.kind() == std::io::ErrorKind::NotFound {
        CheckpointError::MissingFile {
            path: path.to_path_buf(),
        }
    } else {
        CheckpointError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

fn sha256_hex(bytes: &[u8]) -> String {
    crate::hash::sha256_hex(bytes)
}

/// Save `decoder` with `meta` into folder `dir` (created if needed). The decoder is saved in
/// inference form (`valid()`, which also syncs batch-norm running statistics); `meta.format`
/// and `meta.weights_sha256` are filled in. Both files are written atomically.
pub fn save_checkpoint(
    dir: &Path,
    decoder: &KeypointDecoder,
    meta: &CheckpointMeta,
) -> Result<(), CheckpointError> {
    let mut meta = meta.clone();
    meta.format = CHECKPOINT_FORMAT.to_string();
    // The meta describes the decoder saved: a composed one carries its other trunks.
    meta.decoder.vp_trunk = decoder.vp.is_some();
    meta.decoder.left_trunk = decoder.left.is_some();
    meta.decoder.right_trunk = decoder.right.is_some();
    meta.validate()?;
    if decoder.in_channels() != meta.decoder.in_channels {
        return Err(CheckpointError::Inconsistent(format!(
            "decoder takes D = {} but the meta's decoder config says {}",
            decoder.in_channels(),
            meta.decoder.in_channels
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
    // One metadata key only: burn keeps metadata in a HashMap, so several keys would be
    // serialised in a random order and the bytes (and hash) would vary between saves.
    let mut store = SafetensorsStore::from_bytes(None)
        .clear_metadata()
        .metadata("format", CHECKPOINT_FORMAT);
    decoder
        .valid()
        .save_into(&mut store)
        .map_err(|e| CheckpointError::Weights(e.to_string()))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| CheckpointError::Weights(e.to_string()))?;
    meta.weights_sha256 = sha256_hex(&bytes);
    let weights_path = dir.join(WEIGHTS_FILE);
    adacrop_data::write_atomic(&weights_path, &bytes).map_err(|e| io_error(&weights_path, e))?;
    let meta_path = dir.join(META_FILE);
    let json = serde_json::to_string_pretty(&meta).map_err(|e| CheckpointError::Json {
        path: meta_path.clone(),
        message: e.to_string(),
    })?;
    adacrop_data::write_atomic(&meta_path, json.as_bytes()).map_err(|e| io_error(&meta_path, e))
}

/// Sub-folder of a run folder that holds its checkpoint.
pub const RUN_CHECKPOINT_DIR: &str = "checkpoint";

/// What the user pointed at, as a checkpoint folder: `path` itself when it holds
/// [`META_FILE`], else `path/checkpoint` when that does.
pub fn resolve_checkpoint_dir(path: &Path) -> Result<PathBuf, CheckpointError> {
    if path.join(META_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    let inner = path.join(RUN_CHECKPOINT_DIR);
    if inner.join(META_FILE).is_file() {
        return Ok(inner);
    }
    Err(CheckpointError::MissingFile {
        path: path.join(META_FILE),
    })
}

/// The decoder config's flags of a composed decoder's trunks, `false` when a meta omits them.
const DECODER_TRUNK_FLAGS: [&str; 3] = ["vp_trunk", "left_trunk", "right_trunk"];

/// Read and validate only the meta of the checkpoint in `dir` (a decoder config without the
/// trunk flags of a composed decoder reads them as `false`).
pub fn load_meta(dir: &Path) -> Result<CheckpointMeta, CheckpointError> {
    let path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| io_error(&path, e))?;
    let json_error = |e: serde_json::Error| CheckpointError::Json {
        path: path.clone(),
        message: e.to_string(),
    };
    let mut value: serde_json::Value = serde_json::from_str(&text).map_err(json_error)?;
    // The trunk flags of a composed decoder came after the format: a meta without them is a
    // plain decoder's.
    if let Some(decoder) = value.get_mut("decoder").and_then(|d| d.as_object_mut()) {
        for flag in DECODER_TRUNK_FLAGS {
            decoder
                .entry(flag)
                .or_insert(serde_json::Value::Bool(false));
        }
    }
    let found = value
        .get("format")
        .and_then(|f| f.as_str())
        .unwrap_or_default();
    if found != CHECKPOINT_FORMAT {
        return Err(CheckpointError::WrongFormat {
            path: path.clone(),
            found: found.to_string(),
        });
    }
    let meta: CheckpointMeta = serde_json::from_value(value).map_err(json_error)?;
    meta.validate()?;
    Ok(meta)
}

/// Load the checkpoint in `dir` onto `device`. Strict: a missing file, another format tag, a
/// weight file not matching the meta, and missing, unexpected or mis-shaped tensors are errors.
pub fn load_checkpoint(
    dir: &Path,
    device: &Device,
) -> Result<(KeypointDecoder, CheckpointMeta), CheckpointError> {
    let meta = load_meta(dir)?;
    let weights_path = dir.join(WEIGHTS_FILE);
    let bytes = std::fs::read(&weights_path).map_err(|e| io_error(&weights_path, e))?;
    let found = sha256_hex(&bytes);
    if !meta.weights_sha256.is_empty() && found != meta.weights_sha256 {
        return Err(CheckpointError::WeightsHashMismatch {
            path: weights_path,
            expected: meta.weights_sha256.clone(),
            found,
        });
    }
    let decoder = load_weights(&meta.decoder, bytes, device)?;
    Ok((decoder, meta))
}

/// Build a decoder from `config` and load safetensors `bytes` into it, strictly.
pub fn load_weights(
    config: &KeypointDecoderConfig,
    bytes: Vec<u8>,
    device: &Device,
) -> Result<KeypointDecoder, CheckpointError> {
    let mut decoder = config.init(device);
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .validate(false)
        .allow_partial(true);
    let result = decoder
        .load_from(&mut store)
        .map_err(|e| CheckpointError::Weights(e.to_string()))?;
    if let Some(error) = result.errors.first() {
        return Err(match error {
            ApplyError::ShapeMismatch {
                path,
                expected,
                found,
            } => CheckpointError::ShapeMismatch {
                tensor: path.clone(),
                expected: expected.to_vec(),
                found: found.to_vec(),
            },
            other => CheckpointError::Weights(other.to_string()),
        });
    }
    if !result.missing.is_empty() {
        return Err(CheckpointError::MissingTensors(
            result
                .missing
                .iter()
                .map(|(path, _)| path.clone())
                .collect(),
        ));
    }
    if !result.unused.is_empty() {
        return Err(CheckpointError::UnexpectedTensors(result.unused.clone()));
    }
    Ok(decoder)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::{default_autodiff_device, default_device};
    use crate::decoder::TrainableParts;
    use burn::optim::{AdamWConfig, GradientsParams};
    use burn::tensor::{Distribution, Tensor};

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    fn camera() -> Intrinsics {
        Intrinsics {
            width: 32,
            height: 24,
            fx: 17.7,
            fy: 17.7,
            cx: 16.0,
            cy: 12.0,
        }
    }

    fn meta(d: usize) -> CheckpointMeta {
        let encoder_id = EncoderId {
            name: "builtin".into(),
            weights_hash: "none".into(),
            input_height: 28,
            input_width: 42,
        };
        let mut meta = CheckpointMeta::new(
            KeypointDecoderConfig::new()
                .with_in_channels(d)
                .with_block1_channels(8)
                .with_block2_channels(4),
            HeatmapCodecConfig::new((32, 24), (8, 12)),
            encoder_id,
            EncoderSpec::default(),
            camera(),
        );
        meta.provenance = serde_json::json!({"test": true});
        meta
    }

    /// A decoder with non-trivial weights and batch-norm statistics (one training step).
    fn trained(meta: &CheckpointMeta) -> KeypointDecoder {
        let device = default_autodiff_device();
        let decoder = meta
            .decoder
            .init(&device)
            .with_trainable(TrainableParts::ALL);
        let x = Tensor::<4>::random(
            [2, meta.decoder.in_channels, 2, 3],
            Distribution::Normal(0.5, 2.0),
            &device,
        );
        let loss = decoder.forward(x).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &decoder);
        AdamWConfig::new().init().step(1e-2, decoder, grads).valid()
    }

    #[test]
    fn round_trip_is_bit_identical() -> TestResult {
        let dir = tempfile::tempdir()?;
        let meta = meta(6);
        let decoder = trained(&meta);
        save_checkpoint(dir.path(), &decoder, &meta)?;
        let device = default_device();
        let (loaded, loaded_meta) = load_checkpoint(dir.path(), &device)?;
        assert_eq!(loaded_meta.decoder, meta.decoder);
        assert_eq!(loaded_meta.codec, meta.codec);
        assert_eq!(loaded_meta.encoder_id, meta.encoder_id);
        assert_eq!(loaded_meta.provenance, meta.provenance);
        assert_eq!(loaded_meta.weights_sha256.len(), 64);
        let x = Tensor::<4>::random([2, 6, 2, 3], Distribution::Normal(0.0, 1.0), &device);
        let a = decoder
            .forward(x.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        let b = loaded
            .forward(x)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        assert_eq!(a.len(), 2 * 3 * 8 * 12);
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        // Running statistics were saved (a fresh decoder would give other outputs).
        let fresh = meta.decoder.init(&device);
        let c = fresh
            .forward(Tensor::<4>::ones([1, 6, 2, 3], &device))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        let d = loaded
            .forward(Tensor::<4>::ones([1, 6, 2, 3], &device))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        assert_ne!(c, d);
        Ok(())
    }

    /// A composed decoder (the VP and the right intercept from other decoders' weights) saves
    /// with `vp_trunk` and `right_trunk` in its meta, loads back bit for bit, and its weights
    /// refuse a meta without the trunks.
    #[test]
    fn a_composed_decoder_round_trips_and_needs_its_meta() -> TestResult {
        let dir = tempfile::tempdir()?;
        let meta = meta(6);
        let main = trained(&meta);
        let donor = meta.decoder.init(&default_device());
        let right_donor = meta.decoder.init(&default_device());
        let composed = main
            .with_vp_of(&donor)
            .and_then(|d| d.with_keypoint_of(2, &right_donor))
            .ok_or("the same architecture composes")?;
        // The caller's meta says nothing of the trunk: the saved one does.
        assert!(!meta.decoder.vp_trunk);
        save_checkpoint(dir.path(), &composed, &meta)?;
        let device = default_device();
        let (loaded, loaded_meta) = load_checkpoint(dir.path(), &device)?;
        assert!(loaded_meta.decoder.vp_trunk && loaded_meta.decoder.right_trunk);
        assert!(!loaded_meta.decoder.left_trunk);
        assert!(loaded.vp.is_some() && loaded.right.is_some() && loaded.left.is_none());
        let x = Tensor::<4>::random([2, 6, 2, 3], Distribution::Normal(0.0, 1.0), &device);
        let bits = |t: Tensor<4>| -> Vec<u32> {
            t.into_data()
                .try_to_vec::<f32>()
                .unwrap_or_default()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        let a = bits(composed.forward(x.clone()));
        assert_eq!(a.len(), 2 * 5 * 8 * 12);
        assert_eq!(a, bits(loaded.forward(x)));
        // The same weights read with a plain decoder's meta: its `vp.` tensors are unexpected.
        let plain = CheckpointMeta {
            decoder: KeypointDecoderConfig {
                vp_trunk: false,
                right_trunk: false,
                ..loaded_meta.decoder.clone()
            },
            ..loaded_meta
        };
        let bytes = std::fs::read(dir.path().join(WEIGHTS_FILE))?;
        assert!(matches!(
            load_weights(&plain.decoder, bytes, &device),
            Err(CheckpointError::UnexpectedTensors(t)) if t.iter().all(|n| n.starts_with("vp.") || n.starts_with("right."))
                && t.iter().any(|n| n.starts_with("right."))
        ));
        Ok(())
    }

    /// A meta written before the trunk flags existed (none of them in its decoder config) loads
    /// as a plain decoder's, with the same weights.
    #[test]
    fn a_meta_without_trunk_flags_is_a_plain_decoders() -> TestResult {
        let dir = tempfile::tempdir()?;
        let meta = meta(6);
        let decoder = trained(&meta);
        save_checkpoint(dir.path(), &decoder, &meta)?;
        let path = dir.path().join(META_FILE);
        let mut value: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
        let config = value
            .get_mut("decoder")
            .and_then(|d| d.as_object_mut())
            .ok_or("a decoder config")?;
        for flag in DECODER_TRUNK_FLAGS {
            assert!(config.remove(flag).is_some(), "{flag} saved");
        }
        std::fs::write(&path, serde_json::to_string_pretty(&value)?)?;
        let (loaded, loaded_meta) = load_checkpoint(dir.path(), &default_device())?;
        let d = &loaded_meta.decoder;
        assert!(!d.vp_trunk && !d.left_trunk && !d.right_trunk);
        assert!(!loaded.is_composed());
        assert_eq!(loaded_meta.decoder, meta.decoder);
        Ok(())
    }

    #[test]
    fn saved_bytes_depend_only_on_the_weights() -> TestResult {
        let meta = meta(6);
        let decoder = trained(&meta);
        let (a, b) = (tempfile::tempdir()?, tempfile::tempdir()?);
        save_checkpoint(a.path(), &decoder, &meta)?;
        // A copy with fresh parameter ids (a reload) saves to the same bytes.
        let (reloaded, _) = load_checkpoint(a.path(), &default_device())?;
        save_checkpoint(&b.path().join(RUN_CHECKPOINT_DIR), &reloaded, &meta)?;
        let bytes_a = std::fs::read(a.path().join(WEIGHTS_FILE))?;
        let bytes_b = std::fs::read(b.path().join(RUN_CHECKPOINT_DIR).join(WEIGHTS_FILE))?;
        let (ta, tb) = (
            safetensors::SafeTensors::deserialize(&bytes_a)?,
            safetensors::SafeTensors::deserialize(&bytes_b)?,
        );
        let mut names = ta.names();
        names.sort();
        for name in names {
            assert_eq!(ta.tensor(name)?.data(), tb.tensor(name)?.data(), "{name}");
        }
        assert!(
            sha256_hex(&bytes_a) == sha256_hex(&bytes_b),
            "same tensors, different bytes"
        );
        assert_eq!(
            resolve_checkpoint_dir(b.path())?,
            b.path().join(RUN_CHECKPOINT_DIR)
        );
        assert_eq!(resolve_checkpoint_dir(a.path())?, a.path().to_path_buf());
        let empty = tempfile::tempdir()?;
        assert!(matches!(
            resolve_checkpoint_dir(empty.path()),
            Err(CheckpointError::MissingFile { .. })
        ));
        Ok(())
    }

    #[test]
    fn typed_errors() -> TestResult {
        let device = default_device();
        let dir = tempfile::tempdir()?;
        assert!(matches!(
            load_checkpoint(dir.path(), &device),
            Err(CheckpointError::MissingFile { .. })
        ));
        let meta6 = meta(6);
        save_checkpoint(dir.path(), &trained(&meta6), &meta6)?;
        // Wrong format tag.
        let meta_path = dir.path().join(META_FILE);
        let text = std::fs::read_to_string(&meta_path)?;
        std::fs::write(
            &meta_path,
            text.replace(CHECKPOINT_FORMAT, "adacrop-checkpoint/0"),
        )?;
        assert!(matches!(
            load_checkpoint(dir.path(), &device),
            Err(CheckpointError::WrongFormat { found, .. }) if found == "adacrop-checkpoint/0"
        ));
        std::fs::write(&meta_path, &text)?;
        // Weights of another architecture (D = 5) under this meta: hash mismatch, and with the
        // hash check bypassed, a shape mismatch naming the tensor.
        let other = tempfile::tempdir()?;
        let meta5 = meta(5);
        save_checkpoint(other.path(), &trained(&meta5), &meta5)?;
        std::fs::copy(
            other.path().join(WEIGHTS_FILE),
            dir.path().join(WEIGHTS_FILE),
        )?;
        assert!(matches!(
            load_checkpoint(dir.path(), &device),
            Err(CheckpointError::WeightsHashMismatch { .. })
        ));
        let bytes = std::fs::read(dir.path().join(WEIGHTS_FILE))?;
        match load_weights(&meta6.decoder, bytes, &device) {
            Err(CheckpointError::ShapeMismatch {
                tensor,
                expected,
                found,
            }) => {
                assert_eq!(tensor, "block1.conv1.weight");
                assert_eq!(expected, vec![8, 6, 3, 3]);
                assert_eq!(found, vec![8, 5, 3, 3]);
            }
            other => panic!("expected a shape mismatch, got {other:?}"),
        }
        std::fs::remove_file(dir.path().join(WEIGHTS_FILE))?;
        assert!(matches!(
            load_checkpoint(dir.path(), &device),
            Err(CheckpointError::MissingFile { path }) if path.ends_with(WEIGHTS_FILE)
        ));
        Ok(())
    }

    #[test]
    fn compatibility_checks() {
        let meta = meta(6);
        assert!(meta.check_compatible(&meta.encoder_id, &camera()).is_ok());
        let mut other = meta.encoder_id.clone();
        other.input_width = 56;
        assert!(matches!(
            meta.check_encoder(&other),
            Err(CheckpointError::EncoderMismatch { .. })
        ));
        let mut cam = camera();
        cam.fx = 18.0;
        assert!(matches!(
            meta.check_camera(&cam),
            Err(CheckpointError::CameraMismatch { field: "fx", .. })
        ));
        let mut cam = camera();
        cam.width = 64;
        assert!(matches!(
            meta.check_camera(&cam),
            Err(CheckpointError::CameraMismatch { field: "width", .. })
        ));
        let mut bad = meta.clone();
        bad.codec.heatmap_width = 13;
        assert!(matches!(
            bad.validate(),
            Err(CheckpointError::Inconsistent(_))
        ));
    }
}
