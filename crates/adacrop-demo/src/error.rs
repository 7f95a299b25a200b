//! The demo crate's error type.

use std::path::PathBuf;

use thiserror::Error;

use crate::figure::FigureError;

/// Why a demo run failed.
#[derive(Debug, Error)]
pub enum DemoError {
    /// Training, evaluation or adaptation failed.
    #[error(transparent)]
    Train(#[from] adacrop_train::TrainError),
    /// The plan's encoder could not be loaded.
    #[error("the demo's encoder")]
    Encoder(#[from] adacrop_model::encoder::EncoderError),
    /// A dataset problem.
    #[error(transparent)]
    Data(#[from] adacrop_data::DataError),
    /// A domain, split plan or renderer could not be set up.
    #[error(transparent)]
    Synth(#[from] adacrop_synth::SynthError),
    /// A target's rig could not be loaded.
    #[error(transparent)]
    Rig(#[from] adacrop_geometry::RigError),
    /// A dataset could not be rendered.
    #[error("rendering {domain} into {}", path.display())]
    Render {
        /// The domain.
        domain: String,
        /// The dataset folder.
        path: PathBuf,
        /// The cause.
        #[source]
        source: adacrop_synth::SynthError,
    },
    /// A trained checkpoint could not be loaded.
    #[error("loading {}", path.display())]
    Load {
        /// The checkpoint folder.
        path: PathBuf,
        /// The cause (boxed: with the path beside it, a training error would make every demo
        /// result large).
        #[source]
        source: Box<adacrop_train::TrainError>,
    },
    /// A run's plots could not be drawn.
    #[error("drawing {what}")]
    Plot {
        /// Which plots (`the source loss plot`, `the adaptation plots`).
        what: &'static str,
        /// The cause.
        #[source]
        source: adacrop_plot::PlotError,
    },
    /// `figure.png` could not be composed or written.
    #[error(transparent)]
    Figure(#[from] FigureError),
    /// An output file (`demo.json`, `report.json`, `report.md`) could not be written.
    #[error("writing {}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The plan or the report could not be serialised.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// The plan names an adaptation method that does not exist.
    #[error("unknown adaptation method `{0}`")]
    UnknownMethod(String),
    /// An evaluation without exactly one metric per keypoint.
    #[error("expected 3 keypoint metrics, got {0}")]
    KeypointCount(usize),
}

/// Why a folder cannot hold a demo run. The messages do not name the folder: the caller
/// passed it, and names it (the CLI as `--out DIR`).
#[derive(Debug, Error)]
pub enum FolderError {
    /// The path exists and is not a folder.
    #[error("not a folder")]
    NotAFolder,
    /// The folder could not be listed.
    #[error("cannot list the folder")]
    List(#[source] std::io::Error),
    /// The folder holds files but no [`crate::MARKER`]: it is not an earlier demo's.
    #[error(
        "the folder holds files but no {} (not a demo folder); choose another folder",
        crate::MARKER
    )]
    NotADemoFolder,
    /// An earlier demo's output could not be removed.
    #[error("clearing the earlier demo's {entry}")]
    Clear {
        /// The entry ([`crate::OUTPUTS`]).
        entry: &'static str,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The folder could not be created.
    #[error("cannot create")]
    Create(#[source] std::io::Error),
}
