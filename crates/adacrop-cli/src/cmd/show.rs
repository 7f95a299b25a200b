//! `adacrop show`: draw the labelled keypoints and row lines of dataset frames, one PNG per frame
//! (left | right) plus a contact sheet with one row per dataset.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use adacrop_data::{Dataset, LoadedFrame, Resize};
use adacrop_plot::draw::{self, BACKGROUND, Style};
use anyhow::{Context, bail};
use image::RgbImage;
use rayon::prelude::*;

use crate::progress::Bar;

/// Gap between pictures, pixels.
const GAP: u32 = 4;

/// Arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset folder (holding dataset.json); repeat for several datasets, one contact-sheet
    /// row each, in the order given.
    #[arg(long = "data", required = true, value_name = "DIR")]
    pub data: Vec<PathBuf>,
    /// Frames to draw, by position in the file: `A..B` (half-open), `A..`, `..B` or `N`. The
    /// range is cut to the frames a dataset has.
    #[arg(long, default_value = "0..16", value_name = "RANGE")]
    pub frames: String,
    /// Output folder: `<out>/<dataset folder name>/<frame id>.png` and `<out>/contact_sheet.png`.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Grey border around each image, pixels, so that intercepts just outside it are visible
    /// (at most 4096).
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(0..=4096))]
    pub pad: u32,
    /// Frames per contact-sheet row (the first ones of the range).
    #[arg(long, default_value_t = 4)]
    pub sheet_columns: usize,
    /// Width of a contact-sheet tile, pixels (the left image is resized to it, aspect kept;
    /// 8 to 4096).
    #[arg(long, default_value_t = 160, value_parser = clap::value_parser!(u32).range(8..=4096))]
    pub tile_width: u32,
    /// Compress the PNGs harder (slower; for pictures committed to docs).
    #[arg(long)]
    pub small_png: bool,
}

/// A half-open range of frame positions; `end: None` means to the last frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameRange {
    /// First frame position.
    pub start: usize,
    /// One past the last frame position, if bounded.
    pub end: Option<usize>,
}

impl FrameRange {
    /// Parse `A..B`, `A..`, `..B`, `..` or `N`.
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let num = |s: &str| -> anyhow::Result<usize> {
            s.trim()
                .parse()
                .with_context(|| format!("--frames {text:?}: {s:?} is not a frame number"))
        };
        let range = match text.split_once("..") {
            Some((a, b)) => FrameRange {
                start: if a.trim().is_empty() { 0 } else { num(a)? },
                end: if b.trim().is_empty() {
                    None
                } else {
                    Some(num(b)?)
                },
            },
            None => {
                let n = num(text)?;
                FrameRange {
                    start: n,
                    end: Some(n + 1),
                }
            }
        };
        if let Some(end) = range.end
            && end <= range.start
        {
            bail!("--frames {text:?} is empty (use A..B with A < B)");
        }
        Ok(range)
    }

    /// The positions of this range that exist in a dataset of `len` frames.
    pub fn indices(&self, len: usize) -> Vec<usize> {
        (self.start..self.end.unwrap_or(len).min(len)).collect()
    }
}

/// Run the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let range = FrameRange::parse(&args.frames)?;
    if args.sheet_columns == 0 || args.tile_width < 8 {
        bail!("--sheet-columns must be at least 1 and --tile-width at least 8");
    }
    // Validate every dataset before drawing anything.
    let mut datasets = Vec::new();
    for dir in &args.data {
        let dataset = Dataset::load(dir).with_context(|| format!("--data {}", dir.display()))?;
        let indices = range.indices(dataset.frames.len());
        if indices.is_empty() {
            bail!(
                "--frames {} selects no frame of {} ({} frames)",
                args.frames,
                dir.display(),
                dataset.frames.len()
            );
        }
        datasets.push((dir, dataset, indices));
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut used_names = HashSet::new();
    let mut sheet_rows = Vec::new();
    for (dir, dataset, indices) in &datasets {
        let folder = args.out.join(unique_name(dir, dataset, &mut used_names));
        std::fs::create_dir_all(&folder)
            .with_context(|| format!("cannot create {}", folder.display()))?;
        let frames = dataset.load_frames(dir, indices, &Bar::new())?;
        frames
            .par_iter()
            .map(|f| {
                let path = folder.join(format!("{}.png", f.frame.id));
                write_png(&path, &frame_picture(f, args.pad), args.small_png)
            })
            .collect::<Vec<_>>()
            .into_iter()
            .collect::<anyhow::Result<()>>()?;
        println!(
            "{}: drew {} frames into {}",
            dir.display(),
            frames.len(),
            folder.display()
        );
        let tiles = frames
            .iter()
            .take(args.sheet_columns)
            .map(|f| sheet_tile(f, args.tile_width, args.pad))
            .collect::<anyhow::Result<Vec<_>>>()?;
        sheet_rows.push(tiles);
    }
    let sheet_path = args.out.join("contact_sheet.png");
    write_png(
        &sheet_path,
        &draw::grid(&sheet_rows, GAP, BACKGROUND),
        args.small_png,
    )?;
    println!(
        "contact sheet: {} ({} rows, one per --data)",
        sheet_path.display(),
        sheet_rows.len()
    );
    Ok(())
}

/// A frame's picture: the padded left image with its labels, and beside it the padded right
/// image with the right camera's labels (left only for a monocular frame).
pub fn frame_picture(frame: &LoadedFrame, pad: u32) -> RgbImage {
    let style = Style::label();
    let origin = (pad as i32, pad as i32);
    let keypoints = frame.frame.keypoints;
    let mut left = draw::pad(&frame.left, pad, BACKGROUND);
    if let Some(k) = &keypoints {
        draw::draw_triple(&mut left, &k.left, origin, &style);
    }
    let Some(right_image) = &frame.right else {
        return left;
    };
    let mut right = draw::pad(right_image, pad, BACKGROUND);
    if let Some(r) = keypoints.and_then(|k| k.right) {
        draw::draw_triple(&mut right, &r, origin, &style);
    }
    draw::hstack(&[&left, &right], GAP, BACKGROUND)
}

/// A contact-sheet tile: the left image resized to `tile_width` (labels mapped with the same
/// resize), with a border scaled like the image.
fn sheet_tile(frame: &LoadedFrame, tile_width: u32, pad: u32) -> anyhow::Result<RgbImage> {
    let (w, h) = frame.left.dimensions();
    let tile_height = ((f64::from(h) * f64::from(tile_width) / f64::from(w)).round() as u32).max(1);
    let resize = Resize::new((w, h), (tile_width, tile_height))?;
    let small = resize.resize_image(&frame.left)?;
    let tile_pad = (f64::from(pad) * f64::from(tile_width) / f64::from(w)).round() as u32;
    let mut tile = draw::pad(&small, tile_pad, BACKGROUND);
    if let Some(k) = &frame.frame.keypoints {
        let style = Style::label().with_radius(2);
        let origin = (tile_pad as i32, tile_pad as i32);
        draw::draw_triple(
            &mut tile,
            &resize.model_from_dataset_triple(&k.left),
            origin,
            &style,
        );
    }
    Ok(tile)
}

fn write_png(path: &Path, image: &RgbImage, small: bool) -> anyhow::Result<()> {
    let bytes = adacrop_data::encode_png(image, small)
        .with_context(|| format!("cannot encode {}", path.display()))?;
    adacrop_data::write_atomic(path, &bytes)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The output folder name of a dataset: its folder's name (or its `name`), made file-safe and
/// unique among the `--data` given.
fn unique_name(dir: &Path, dataset: &Dataset, used: &mut HashSet<String>) -> String {
    let raw = std::fs::canonicalize(dir)
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| dataset.name.clone());
    let mut base: String = raw
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect();
    if base.is_empty() || base.starts_with('.') {
        base = format!("dataset{base}");
    }
    let mut name = base.clone();
    let mut k = 2;
    while !used.insert(name.clone()) {
        name = format!("{base}-{k}");
        k += 1;
    }
    name
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ranges() -> anyhow::Result<()> {
        assert_eq!(FrameRange::parse("0..16")?.indices(5), vec![0, 1, 2, 3, 4]);
        assert_eq!(FrameRange::parse("2..4")?.indices(10), vec![2, 3]);
        assert_eq!(FrameRange::parse("3")?.indices(10), vec![3]);
        assert_eq!(FrameRange::parse("8..")?.indices(10), vec![8, 9]);
        assert_eq!(FrameRange::parse("..2")?.indices(10), vec![0, 1]);
        assert!(FrameRange::parse("4..4").is_err());
        assert!(FrameRange::parse("a..4").is_err());
        assert!(FrameRange::parse("12..20")?.indices(10).is_empty());
        Ok(())
    }
}
