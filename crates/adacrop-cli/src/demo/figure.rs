//! `figure.png`, the analogue of the paper's Fig. 3: for each target a few val images, each
//! shown three times side by side — the labels, the source model's prediction before
//! adaptation, and the prediction after adaptation — with keypoints and row lines drawn by
//! [`crate::draw`].

use std::path::Path;

use adacrop_train::evaluate::ImagePrediction;
use anyhow::Context;
use image::RgbImage;

use crate::draw::{BACKGROUND, Style, draw_triple, grid, pad};

/// Padding around each image, so row lines leaving the image stay visible for a few pixels.
pub const TILE_PAD: u32 = 12;
/// Gap between tiles and rows.
pub const GAP: u32 = 6;

/// One target's images for the figure: the dataset folder, and per chosen val image its
/// prediction before and after adaptation (same image, same label).
pub struct TargetPanel<'a> {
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
) -> anyhow::Result<Vec<RgbImage>> {
    anyhow::ensure!(
        before.image == after.image,
        "figure: before/after predictions of different images ({} vs {})",
        before.image,
        after.image
    );
    let path = data.join(&before.image);
    let image =
        adacrop_data::read_rgb(&path).with_context(|| format!("figure: {}", path.display()))?;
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

/// Compose the figure (rows grouped by target, in order).
pub fn compose(panels: &[TargetPanel<'_>]) -> anyhow::Result<RgbImage> {
    let mut rows = Vec::new();
    for panel in panels {
        for (before, after) in &panel.images {
            rows.push(row(panel.data, before, after)?);
        }
    }
    anyhow::ensure!(!rows.is_empty(), "figure: no image to draw");
    Ok(grid(&rows, GAP, BACKGROUND))
}

/// Compose and write the figure to `path` (atomically).
pub fn write(path: &Path, panels: &[TargetPanel<'_>]) -> anyhow::Result<(u32, u32)> {
    let figure = compose(panels)?;
    adacrop_data::write_png_atomic(path, &figure)?;
    Ok(figure.dimensions())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_covers_first_and_last() {
        assert_eq!(spread(10, 3), vec![0, 4, 9]);
        assert_eq!(spread(2, 3), vec![0, 1]);
        assert_eq!(spread(5, 1), vec![2]);
        assert!(spread(0, 3).is_empty());
    }
}
