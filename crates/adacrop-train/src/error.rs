//! The training crate's error type.

use std::path::PathBuf;

use adacrop_data::{Side, Split};
use adacrop_geometry::GeometryError;
use adacrop_model::cache::CacheError;
use adacrop_model::checkpoint::CheckpointError;
use adacrop_model::codec::CodecError;
use adacrop_model::encoder::EncoderError;
use adacrop_model::preprocess::PreprocessError;
use thiserror::Error;

use crate::adapt::Step;
use crate::config::ConfigError;

/// Why training, evaluation or prediction failed.
#[derive(Debug, Error)]
pub enum TrainError {
    /// A configuration problem.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A dataset problem (loading, validation, images).
    #[error(transparent)]
    Data(#[from] adacrop_data::DataError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A JSON file (log, state, predictions) is malformed, or a value could not be written as
    /// JSON.
    #[error("{path}: invalid JSON: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// serde's error.
        #[source]
        source: serde_json::Error,
    },
    /// burn could not serialise or restore a module or optimiser record.
    #[error("model/optimiser record: {0}")]
    Record(#[from] burn::store::RecordError),
    /// A checkpoint could not be saved or loaded.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The encoder could not be built or refused a batch.
    #[error(transparent)]
    Encoder(#[from] EncoderError),
    /// The feature cache could not be opened, filled or read (boxed: the cache's error is
    /// large).
    #[error("feature cache: {0}")]
    Cache(Box<CacheError>),
    /// The heatmap codec refused a configuration, label or heatmap.
    #[error(transparent)]
    Codec(#[from] CodecError),
    /// Images could not be preprocessed for the encoder.
    #[error(transparent)]
    Preprocess(#[from] PreprocessError),
    /// A tensor's values could not be read.
    #[error("reading a tensor: {0}")]
    TensorData(#[from] burn::tensor::DataError),
    /// The target's rig gives no geometric prior.
    #[error("target rig {path}: {source}")]
    TargetRig {
        /// The target dataset folder.
        path: PathBuf,
        /// The cause.
        #[source]
        source: GeometryError,
    },
    /// Data taken with another camera than the checkpoint's training camera.
    #[error("{data}: {source}")]
    CameraMismatch {
        /// The data, as the message names it (e.g. `dataset runs/d`, `--rig`).
        data: String,
        /// Which intrinsic differs.
        #[source]
        source: CheckpointError,
    },
    /// An encoder other than the one the checkpoint was trained on.
    #[error(transparent)]
    EncoderMismatch(CheckpointError),
    /// A composed checkpoint (a decoder with a keypoint from another trunk, from
    /// `stage2.evidence.vp_transfer` or `intercept_transfer`)
    /// given as the model to train.
    #[error(
        "{path}: a composed checkpoint (keypoints from different models) is for inference and cannot be adapted further; adapt the checkpoint it was composed from, or switch `stage2.evidence.vp_transfer` and `intercept_transfer` off in the run that made it"
    )]
    ComposedSource {
        /// The checkpoint given.
        path: PathBuf,
    },
    /// An image of another size than the checkpoint's training images.
    #[error(
        "{path}: image is {width}x{height} but the checkpoint was trained on {expected_width}x{expected_height} images"
    )]
    ImageSize {
        /// The image file.
        path: PathBuf,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// The training images' width.
        expected_width: u32,
        /// The training images' height.
        expected_height: u32,
    },
    /// A training label the codec cannot turn into target heatmaps.
    #[error(
        "frame `{frame}`, {side} image{}: its label cannot be a training target: {source}",
        mirror_note(.mirrored)
    )]
    UnencodableLabel {
        /// The frame id.
        frame: String,
        /// Which image of the frame.
        side: Side,
        /// Whether the label is the mirror image's (flip augmentation).
        mirrored: bool,
        /// The codec's reason.
        #[source]
        source: CodecError,
    },
    /// The encoder returned another number of values than its id implies.
    #[error("encoder returned {got} values for {images} images of {per_image}")]
    EncoderOutput {
        /// Values returned.
        got: usize,
        /// Images encoded.
        images: usize,
        /// Values expected per image.
        per_image: usize,
    },
    /// A feature table asked for an image it does not hold.
    #[error("no features for image {image} (flipped {flipped})")]
    MissingFeatures {
        /// The image's index in the table.
        image: usize,
        /// Whether its mirror image was asked for.
        flipped: bool,
    },
    /// The feature cache recorded no content hash for an image.
    #[error("feature cache has no hash for frame {frame} ({side})")]
    UnhashedImage {
        /// The frame id.
        frame: String,
        /// Which image of the frame.
        side: Side,
    },
    /// The feature cache returned a batch of another shape than the table's.
    #[error("feature cache returned {found:?}, expected {expected:?}")]
    FeatureShape {
        /// The batch's shape.
        found: [usize; 4],
        /// The shape asked for.
        expected: [usize; 4],
    },
    /// A frame whose images were not loaded.
    #[error("frame {frame} was not loaded")]
    FrameNotLoaded {
        /// The frame index.
        frame: usize,
    },
    /// A right image asked for where the frame has none.
    #[error("frame {frame} has no right image")]
    NoRightImage {
        /// The frame index.
        frame: usize,
    },
    /// A training sample without a label.
    #[error("unlabelled sample: frame {frame}, {side} image")]
    UnlabelledSample {
        /// The frame index.
        frame: usize,
        /// Which image of the frame.
        side: Side,
    },
    /// The loss became NaN or infinite.
    #[error(
        "the loss is not finite ({value}) at optimiser step {step}; the last good state is kept"
    )]
    NonFiniteLoss {
        /// 0-based optimiser step.
        step: usize,
        /// The value.
        value: f64,
    },
    /// Stage 1 of an adaptation run stopped at a non-finite loss.
    #[error(
        "stage 1: the loss is not finite ({value}) at step {step}; aborted; the run's checkpoint/ keeps the last good (source) weights"
    )]
    Stage1NotFinite {
        /// 0-based optimiser step.
        step: usize,
        /// The value.
        value: f64,
    },
    /// A stage-2 iteration of an adaptation run stopped at a non-finite loss.
    #[error(
        "stage 2 iteration {iteration}: the loss is not finite ({value}) at step {step}; aborted, {checkpoint} holds the last good weights"
    )]
    Stage2NotFinite {
        /// 1-based iteration.
        iteration: usize,
        /// 0-based optimiser step.
        step: usize,
        /// The value.
        value: f64,
        /// The run's checkpoint folder.
        checkpoint: PathBuf,
    },
    /// The loss does not depend on any trainable parameter (everything frozen?).
    #[error("the loss does not depend on any trainable parameter")]
    NothingToTrain,
    /// A non-finite keypoint where a finite one is required.
    #[error("non-finite {what}")]
    NonFinite {
        /// Which keypoints (`predicted keypoint`, `label keypoint`).
        what: &'static str,
    },
    /// A split without the samples an operation needs.
    #[error("{data}: the `{}` split has no {lacks}", .split.as_str())]
    EmptySplit {
        /// The dataset, as the message names it (its folder, after the option that gave it).
        data: String,
        /// The split.
        split: Split,
        /// What it lacks (`image`, `labelled image`, `frame`, ...).
        lacks: &'static str,
    },
    /// Metrics asked for without any labelled image.
    #[error("no labelled image to evaluate")]
    NothingToEvaluate,
    /// A run folder that cannot be created or resumed.
    #[error("{path}: {problem}")]
    RunFolder {
        /// The run folder (or its file that shows the problem).
        path: PathBuf,
        /// What is wrong.
        #[source]
        problem: RunFolderError,
    },
    /// An adaptation report without the evidence of the step a decision needs.
    #[error("report.json has no evidence of the kept step `{step}`")]
    NoEvidence {
        /// The step.
        step: Step,
    },
}

/// What is wrong with a run folder ([`TrainError::RunFolder`]).
#[derive(Debug, Error)]
pub enum RunFolderError {
    /// `--resume` of a folder without a resume state.
    #[error("nothing to resume (no {state}; start the run without --resume)")]
    NothingToResume {
        /// The resume state file, relative to the folder.
        state: &'static str,
    },
    /// A fresh run into a folder that holds one.
    #[error("already holds a run; use --resume to continue it or choose another --out")]
    AlreadyHoldsRun,
    /// `--resume` of a source training run with another config.
    #[error(
        "the given config differs from the run's config.json; --resume continues with the run's own config \
         (omit --config, or start a new run)"
    )]
    ConfigDiffers,
    /// `--resume` of an adaptation run with another config or method.
    #[error(
        "the given config or method differs from the run's config.json; --resume continues with the run's own config"
    )]
    AdaptConfigDiffers,
    /// `--resume` on other inputs than the run started with.
    #[error(
        "the run was started on another {} (the SHA-256 recorded there differs); \
         --resume continues a run on the inputs it started with (or start a new run)",
        .roles.join(" and another ")
    )]
    InputsDiffer {
        /// The roles whose hash differs (e.g. `dataset (--data)`).
        roles: Vec<String>,
    },
}

impl From<CacheError> for TrainError {
    fn from(e: CacheError) -> Self {
        Self::Cache(Box::new(e))
    }
}

/// The note of a mirrored label in [`TrainError::UnencodableLabel`].
fn mirror_note(mirrored: &bool) -> &'static str {
    if *mirrored {
        " (mirrored for flip augmentation)"
    } else {
        ""
    }
}

impl TrainError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// A problem with the run folder (or run file) `path`.
    pub fn run_folder(path: impl Into<PathBuf>, problem: RunFolderError) -> Self {
        Self::RunFolder {
            path: path.into(),
            problem,
        }
    }
}
