//! Plots a person can read on their own: PNG line panels (training and adaptation curves) and
//! before/after scatter panels, each with a title, named axes, tick labels and a legend, and
//! text drawn onto images (figure captions); [`draw`] draws keypoints and row lines on images and
//! composes pictures (padding, side-by-side pairs, grids).
//!
//! All text is set in DejaVu Sans, embedded in the binary (from the `dejavu` crate; the font's
//! licence is the Bitstream Vera licence, with the DejaVu changes in the public domain) and
//! rasterised with `ab_glyph`, so no system font is needed: shapes are drawn by plotters'
//! bitmap backend, text by a backend wrapper that sets it in the embedded font (plotters' own
//! `ab_glyph` text path drops each glyph's side bearing, which spaces letters unevenly).
//! Series colours follow [`PALETTE`] in order. PNGs are written atomically
//! ([`adacrop_data::write_png_atomic`]).
//!
//! ```no_run
//! use adacrop_plot::{Panel, Series, line_panels};
//! let panel = Panel {
//!     title: "Training loss per epoch".into(),
//!     x_label: "epoch".into(),
//!     y_label: "loss".into(),
//!     series: vec![Series { name: "train".into(), points: vec![(1.0, 0.5), (2.0, 0.2)] }],
//!     log_y: true,
//! };
//! line_panels(std::path::Path::new("loss.png"), &[panel])?;
//! # Ok::<(), adacrop_plot::PlotError>(())
//! ```

mod axis;
mod canvas;
pub mod draw;
mod font;
mod lines;
mod scatter;

use std::path::PathBuf;

use plotters::drawing::DrawingAreaErrorKind;
use thiserror::Error;

pub use font::{draw_text, text_width};
pub use lines::{LINE_PANEL_HEIGHT, LINE_WIDTH, Panel, Series, line_panels, render_line_panels};
pub use scatter::{
    SCATTER_PANEL_SIZE, ScatterPanel, ScatterSeries, before_after_panels, render_before_after,
};

/// Series colours, in order (series `i` gets `PALETTE[i % PALETTE.len()]`): blue, orange,
/// green, red, purple, brown, pink, grey, olive, cyan.
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// The most panels one plot draws (keeps the bitmap's size bounded).
pub const MAX_PANELS: usize = 12;

/// Why a plot could not be drawn or written.
#[derive(Debug, Error)]
pub enum PlotError {
    /// No panel was given.
    #[error("nothing to plot: no panels")]
    NoPanels,
    /// More panels than [`MAX_PANELS`].
    #[error("{count} panels in one plot; at most {max}")]
    TooManyPanels {
        /// Panels given.
        count: usize,
        /// [`MAX_PANELS`].
        max: usize,
    },
    /// The embedded font could not be parsed or registered with plotters.
    #[error("the embedded font could not be loaded")]
    Font,
    /// plotters failed while drawing into the in-memory bitmap.
    #[error("drawing the plot: {0}")]
    Draw(String),
    /// The PNG could not be encoded or written.
    #[error("writing the plot {}: {source}", path.display())]
    Write {
        /// The PNG's path.
        path: PathBuf,
        /// What went wrong (boxed: a data error is large, and every plot call returns this
        /// type).
        #[source]
        source: Box<adacrop_data::DataError>,
    },
}

/// A plotters drawing error as a [`PlotError::Draw`].
fn draw_error<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// Check the panel count against `1..=MAX_PANELS`.
fn check_panel_count(count: usize) -> Result<(), PlotError> {
    match count {
        0 => Err(PlotError::NoPanels),
        n if n > MAX_PANELS => Err(PlotError::TooManyPanels {
            count: n,
            max: MAX_PANELS,
        }),
        _ => Ok(()),
    }
}

/// Write `image` to `path` as a PNG, atomically.
fn write_png(path: &std::path::Path, image: &image::RgbImage) -> Result<(), PlotError> {
    adacrop_data::write_png_atomic(path, image).map_err(|source| PlotError::Write {
        path: path.to_path_buf(),
        source: Box::new(source),
    })
}

/// `PALETTE[i]` as a plotters colour.
fn colour(i: usize) -> plotters::style::RGBColor {
    let [r, g, b] = PALETTE[i % PALETTE.len()];
    plotters::style::RGBColor(r, g, b)
}

/// `name` shortened with an ellipsis so that it is at most `max_px` wide at `size_px`.
fn fit_text(name: &str, size_px: f32, max_px: u32) -> String {
    if text_width(size_px, name) <= max_px {
        return name.to_string();
    }
    let mut chars: Vec<char> = name.chars().collect();
    while !chars.is_empty() {
        chars.pop();
        let candidate: String = chars.iter().collect::<String>() + "…";
        if text_width(size_px, &candidate) <= max_px {
            return candidate;
        }
    }
    "…".to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panel_count_is_checked() {
        assert!(matches!(check_panel_count(0), Err(PlotError::NoPanels)));
        assert!(check_panel_count(1).is_ok());
        assert!(matches!(
            check_panel_count(MAX_PANELS + 1),
            Err(PlotError::TooManyPanels { .. })
        ));
    }

    #[test]
    fn long_names_are_shortened_to_fit() {
        let long = "a very long series name that does not fit in the legend at all";
        let fitted = fit_text(long, 14.0, 120);
        assert!(fitted.ends_with('…'));
        assert!(text_width(14.0, &fitted) <= 120);
        assert_eq!(fit_text("VP", 14.0, 120), "VP");
    }
}
