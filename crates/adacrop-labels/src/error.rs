//! The crate's typed errors: one enum for files, one for what is wrong with one image.

use adacrop_data::DataError;
use adacrop_geometry::RowLineError;
use thiserror::Error;

/// Why a label file could not be read, written or applied.
#[derive(Debug, Error)]
pub enum LabelsError {
    /// The file is not well-formed XML.
    #[error("{context}: invalid XML near byte {position}: {message}")]
    Xml {
        /// The file.
        context: String,
        /// Byte offset of the problem.
        position: u64,
        /// quick-xml's message.
        message: String,
    },
    /// The file is not valid JSON, or not shaped as a Label Studio export.
    #[error("{context}: invalid Label Studio JSON: {message}")]
    Json {
        /// The file.
        context: String,
        /// serde's message.
        message: String,
    },
    /// The file is well-formed but not the format (e.g. an `<image>` without a name).
    #[error("{context}: {message}")]
    Format {
        /// The file.
        context: String,
        /// What is wrong.
        message: String,
    },
    /// One image's rows cannot become labels.
    #[error("{context}: image {image:?}: {problem}")]
    Image {
        /// The file.
        context: String,
        /// The image's name in the file.
        image: String,
        /// What is wrong.
        problem: ImageProblem,
    },
    /// Writing a file failed (serialisation).
    #[error("cannot write {format}: {message}")]
    Write {
        /// The format.
        format: &'static str,
        /// The cause.
        message: String,
    },
    /// The dataset could not be updated.
    #[error(transparent)]
    Data(#[from] DataError),
}

/// What is wrong with one image of a label file.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ImageProblem {
    /// Only one of the two rows is drawn.
    #[error("only the `{drawn}` row is drawn, `{missing}` is missing (both rows are needed)")]
    OneRow {
        /// The label that is drawn.
        drawn: String,
        /// The label that is missing.
        missing: String,
    },
    /// A row is drawn as more than one polyline.
    #[error("`{label}` is drawn {count} times as a line (draw each row once)")]
    SeveralLines {
        /// The label.
        label: String,
        /// How many lines carry it.
        count: usize,
    },
    /// A row's points do not make a line.
    #[error("row `{label}`: {source}")]
    Row {
        /// The label.
        label: String,
        /// Why.
        source: RowLineError,
    },
    /// The two rows give no valid keypoints.
    #[error("{0}")]
    Rows(RowLineError),
    /// The file's image size is not the dataset's.
    #[error(
        "is {width}x{height} in the file but the dataset's images are {rig_width}x{rig_height}"
    )]
    Size {
        /// Width in the file.
        width: f64,
        /// Height in the file.
        height: f64,
        /// The rig's width.
        rig_width: u32,
        /// The rig's height.
        rig_height: u32,
    },
    /// The image was rotated in the tool, so its coordinates are not the image's.
    #[error("was rotated by {degrees} degrees in the tool; undo the rotation and export again")]
    Rotated {
        /// The rotation.
        degrees: f64,
    },
    /// A coordinate could not be read.
    #[error("bad coordinates {text:?}: {reason}")]
    Coordinates {
        /// The text.
        text: String,
        /// Why.
        reason: String,
    },
    /// Two images of the file match the same frame.
    #[error("matches frame {frame_id:?}, which image {other:?} of the file already labels")]
    Duplicate {
        /// The frame.
        frame_id: String,
        /// The other image's name.
        other: String,
    },
    /// The name matches several frames equally well.
    #[error("matches several frames equally well ({ids}); name the image by its dataset path")]
    Ambiguous {
        /// The frame ids, comma-separated.
        ids: String,
    },
}
