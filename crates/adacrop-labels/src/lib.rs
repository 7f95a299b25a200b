//! Crop-row labels from annotation tools: a person draws the two crop rows beside the robot
//! (the intercepts usually lie outside the image, so nobody can click them), and the keypoints
//! follow from the rows ([`adacrop_geometry::row_lines`]).
//!
//! Formats, one module each: [`cvat`] ("CVAT for images 1.1" XML: `<polyline>` or `<points>`
//! shapes) and [`label_studio`] (Label Studio's JSON export: `vectorlabels` results, or two or
//! more `keypointlabels` points per row). Both read into [`DrawnRows`] (dataset pixels) and write
//! [`ExportImage`]s; [`dataset`] matches file images to a dataset's frames and applies the
//! labels ([`dataset::import_rows`]), or lists a dataset's labels for export
//! ([`dataset::export_labels`]).
//!
//! Coordinates: both tools put the image's top-left *corner* at `(0, 0)` (the image spans
//! `[0, W] x [0, H]`; Label Studio in percent of `W` and `H`), while adacrop puts the top-left
//! pixel's *centre* at `(0, 0)`: `u = x - 0.5`, `v = y - 0.5`. The conversion is made here, at
//! the edge ([`rows::dataset_from_tool`]).

pub mod cvat;
pub mod dataset;
pub mod error;
pub mod label_studio;
pub mod rows;

pub use dataset::{ImageNaming, ImportReport, export_labels, import_rows};
pub use error::{ImageProblem, LabelsError};
pub use rows::{DrawnRows, ExportImage, ImageSize, RowLabels, row_polylines};

/// The annotation formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// "CVAT for images 1.1" XML.
    Cvat,
    /// Label Studio JSON (tasks with annotations or predictions).
    LabelStudio,
}

impl Format {
    /// Parse a file's text into the rows drawn per image, in dataset pixels of `size`.
    /// `context` names the file in errors.
    pub fn parse(
        self,
        text: &str,
        labels: &RowLabels,
        size: ImageSize,
        context: &str,
    ) -> Result<Vec<DrawnRows>, LabelsError> {
        match self {
            Format::Cvat => cvat::parse(text, labels, size, context),
            Format::LabelStudio => label_studio::parse(text, labels, size, context),
        }
    }

    /// Write images with their keypoints as the tool imports them: each row a polyline from
    /// its intercept towards the vanishing point ([`row_polylines`]). `predictions` names the
    /// model when the keypoints are a model's pre-annotations rather than labels.
    pub fn write(
        self,
        images: &[ExportImage],
        labels: &RowLabels,
        size: ImageSize,
        predictions: Option<&str>,
    ) -> Result<String, LabelsError> {
        match self {
            Format::Cvat => cvat::write(images, labels, size, predictions.is_some()),
            Format::LabelStudio => label_studio::write(images, labels, size, predictions),
        }
    }

    /// The format's name on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Cvat => "cvat",
            Format::LabelStudio => "label-studio",
        }
    }
}
