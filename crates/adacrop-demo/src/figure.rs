//! `figure.png`, the analogue of the paper's Fig. 3: for each target a few val images, each
//! shown three times side by side — the labels, the source model's prediction before
//! adaptation, and the prediction after adaptation — with keypoints and row lines drawn by
//! [`adacrop_plot::draw`], the column captions above (`labels`, `source model`, `adapted`) and the
//! target's name left of each row (text by [`adacrop_plot::draw_text`]).

use std::path::{Path, PathBuf};

use adacrop_data::DataError;
use adacrop_plot::draw::{BACKGROUND, Style, draw_triple, grid, pad};
use adacrop_plot::{draw_text, text_width};
use adacrop_train::evaluate::ImagePrediction;
use image::RgbImage;
use thiserror::Error;

/// Padding around each image, so row lines leaving the image stay visible for a few pixels.
pub const TILE_PAD: u32 = 12;
/// Gap between tiles and rows.
pub const GAP: u32 = 6;
/// Column captions, left to right.
pub const COLUMNS: [&str; 3] = ["labels", "source model", "adapted"];
/// Height of the column captions, pixels.
const CAPTION_PX: f32 = 18.0;
/// Height of the target names, pixels.
const NAME_PX: f32 = 16.0;
/// Colour of the captions and names (on [`BACKGROUND`]).
const TEXT: [u8; 3] = [235, 235, 235];

/// Why the figure could not be composed or written.
#[derive(Debug, Error)]
pub enum FigureError {
    /// A row's before and after predictions are of different images.
    #[error("figure: before/after predictions of different images ({before} vs {after})")]
    DifferentImages {
        /// The image of the prediction before adaptation.
        before: String,
        /// The image of the prediction after adaptation.
        after: String,
    },
    /// A val image could not be read.
    #[error("figure: {}", path.display())]
    Read {
        /// The image file.
        path: PathBuf,
        /// The cause (boxed: with the path beside it, a data error would make every figure
        /// result large).
        #[source]
        source: Box<DataError>,
    },
    /// No panel holds an image.
    #[error("figure: no image to draw")]
    Empty,
    /// The PNG could not be written.
    #[error(transparent)]
    Write(DataError),
}

/// One target's images for the figure: the dataset folder, and per chosen val image its
/// prediction before and after adaptation (same image, same label).
pub struct TargetPanel<'a> {
    /// The target's name, written left of each of its rows (for example `orchard`).
    pub name: &'a str,
    /// Dataset folder (image paths in predictions are relative to it).
    pub data: &'a Path,
    /// `(before, after)` per image.
    pub images: Vec<(&'a ImagePrediction, &'a ImagePrediction)>,
}

/// `count` indices spread evenly over `0..len` (first, ..., last), in order.
pub fn spread(len: usize, count: usize) -> Vec<usize> {
    if len == 0 || count == 0 {
        return Vec::new();
    }
    let count = count.min(len);
    if count == 1 {
        return vec![len / 2];
    }
    (0..count).map(|i| i * (len - 1) / (count - 1)).collect()
}

/// One row: labels | before | after.
fn row(
    data: &Path,
    before: &ImagePrediction,
    after: &ImagePrediction,
) -> Result<Vec<RgbImage>, FigureError> {
    if before.image != after.image {
        return Err(FigureError::DifferentImages {
            before: before.image.clone(),
            after: after.image.clone(),
        });
    }
    let path = data.join(&before.image);
    let image = adacrop_data::read_rgb(&path).map_err(|source| FigureError::Read {
        path: path.clone(),
        source: Box::new(source),
    })?;
    let origin = (TILE_PAD as i32, TILE_PAD as i32);
    let mut labelled = pad(&image, TILE_PAD, BACKGROUND);
    if let Some(label) = &before.label {
        draw_triple(&mut labelled, label, origin, &Style::label());
    }
    let mut tiles = vec![labelled];
    for p in [before, after] {
        let mut tile = pad(&image, TILE_PAD, BACKGROUND);
        draw_triple(&mut tile, &p.keypoints, origin, &Style::prediction());
        tiles.push(tile);
    }
    Ok(tiles)
}

/// Compose the figure (rows grouped by target, in order), with the column captions above the
/// first row and each row's target name at its left.
pub fn compose(panels: &[TargetPanel<'_>]) -> Result<RgbImage, FigureError> {
    let mut rows = Vec::new();
    let mut names = Vec::new();
    for panel in panels {
        for (before, after) in &panel.images {
            rows.push(row(panel.data, before, after)?);
            names.push(panel.name);
        }
    }
    if rows.is_empty() {
        return Err(FigureError::Empty);
    }
    let body = grid(&rows, GAP, BACKGROUND);
    let name_width = names
        .iter()
        .map(|n| text_width(NAME_PX, n))
        .max()
        .unwrap_or(0)
        + GAP;
    let header = CAPTION_PX.ceil() as u32 + GAP;
    let mut figure = RgbImage::from_pixel(
        name_width + body.width(),
        header + body.height(),
        BACKGROUND,
    );
    image::imageops::replace(&mut figure, &body, i64::from(name_width), i64::from(header));
    let mut x = name_width + GAP;
    for (tile, caption) in rows[0].iter().zip(COLUMNS) {
        let left = x as i32 + (tile.width() as i32 - text_width(CAPTION_PX, caption) as i32) / 2;
        draw_text(&mut figure, left, GAP as i32, CAPTION_PX, caption, TEXT);
        x += tile.width() + GAP;
    }
    let mut y = header + GAP;
    for (tiles, name) in rows.iter().zip(&names) {
        let height = tiles.iter().map(|t| t.height()).max().unwrap_or(0);
        let top = y as i32 + (height as i32 - NAME_PX as i32) / 2;
        draw_text(&mut figure, GAP as i32, top, NAME_PX, name, TEXT);
        y += height + GAP;
    }
    Ok(figure)
}

/// Compose and write the figure to `path` (atomically).
pub fn write(path: &Path, panels: &[TargetPanel<'_>]) -> Result<(u32, u32), FigureError> {
    let figure = compose(panels)?;
    adacrop_data::write_png_atomic(path, &figure).map_err(FigureError::Write)?;
    Ok(figure.dimensions())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prediction(image: &str) -> ImagePrediction {
        let triple = adacrop_geometry::KeypointTriple {
            vanishing_point: [20.0, 5.0],
            left_intercept: [2.0, 29.0],
            right_intercept: [38.0, 29.0],
        };
        ImagePrediction {
            frame_id: "000000".into(),
            side: "left".into(),
            image: image.into(),
            keypoints: triple,
            confidence: [1.0; 3],
            label: Some(triple),
            l1_px: None,
            heading_deg: None,
            lateral_offset_m: None,
        }
    }

    /// Pixels brighter than any drawn on [`BACKGROUND`] except text, in the given box.
    fn bright(img: &RgbImage, xs: std::ops::Range<u32>, ys: std::ops::Range<u32>) -> usize {
        ys.flat_map(|y| xs.clone().map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c > 150))
            .count()
    }

    #[test]
    fn captions_and_target_names_are_drawn() -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let image = RgbImage::from_pixel(40, 30, image::Rgb([0, 90, 0]));
        adacrop_data::write_png_atomic(&dir.path().join("a.png"), &image)?;
        let p = prediction("a.png");
        let figure = |name| {
            compose(&[TargetPanel {
                name,
                data: dir.path(),
                images: vec![(&p, &p)],
            }])
        };
        let orchard = figure("orchard")?;
        let other = figure("late-brown-corn")?;
        let name_width = text_width(NAME_PX, "orchard") + GAP;
        let header = CAPTION_PX.ceil() as u32 + GAP;
        let tile = 40 + 2 * TILE_PAD;
        assert_eq!(
            orchard.dimensions(),
            (
                name_width + 3 * tile + 4 * GAP,
                header + 30 + 2 * TILE_PAD + 2 * GAP
            )
        );
        for column in 0..3 {
            let x0 = name_width + GAP + column * (tile + GAP);
            assert!(
                bright(&orchard, x0..x0 + tile, 0..header) > 20,
                "no caption over column {column}"
            );
        }
        assert!(bright(&orchard, 0..name_width, header..orchard.height()) > 20);
        assert_ne!(
            orchard.dimensions(),
            other.dimensions(),
            "names differ in width"
        );
        Ok(())
    }

    #[test]
    fn spread_covers_first_and_last() {
        assert_eq!(spread(10, 3), vec![0, 4, 9]);
        assert_eq!(spread(2, 3), vec![0, 1]);
        assert_eq!(spread(5, 1), vec![2]);
        assert!(spread(0, 3).is_empty());
    }
}
