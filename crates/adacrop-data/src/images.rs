//! Image I/O: header-only size checks, decoding to [`image::RgbImage`], and atomic PNG writing.
//!
//! Images are held as `image::RgbImage` (8-bit sRGB, interleaved, row-major, `(0, 0)` is the
//! top-left pixel centre). Grayscale, 16-bit or alpha inputs are converted to 8-bit RGB on load;
//! the model's preprocessing converts to float tensors itself.

use std::path::Path;

use image::codecs::png::{CompressionType, FilterType as PngFilter, PngEncoder};
use image::{ImageEncoder, ImageReader, RgbImage};

use crate::error::{DataError, FrameProblem, Side};

/// Open an image and read only its header: its `(width, height)`.
pub(crate) fn image_size(path: &Path, side: Side) -> Result<(u32, u32), FrameProblem> {
    let reader = open_reader(path, side)?;
    reader
        .into_dimensions()
        .map_err(|e| FrameProblem::CorruptImage {
            side,
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

/// Decode an image fully to 8-bit RGB.
pub(crate) fn decode_rgb(path: &Path, side: Side) -> Result<RgbImage, FrameProblem> {
    let reader = open_reader(path, side)?;
    let image = reader.decode().map_err(|e| FrameProblem::CorruptImage {
        side,
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(image.into_rgb8())
}

fn open_reader(
    path: &Path,
    side: Side,
) -> Result<ImageReader<std::io::BufReader<std::fs::File>>, FrameProblem> {
    let missing = |source| FrameProblem::MissingImage {
        side,
        path: path.to_path_buf(),
        source,
    };
    ImageReader::open(path)
        .map_err(missing)?
        .with_guessed_format()
        .map_err(missing)
}

/// Read any image file as 8-bit RGB (for tools that read images outside a dataset).
pub fn read_rgb(path: &Path) -> Result<RgbImage, DataError> {
    decode_rgb(path, Side::Left).map_err(|problem| match problem {
        FrameProblem::MissingImage { path, source, .. } => DataError::Io { path, source },
        FrameProblem::CorruptImage { path, message, .. } => DataError::Image { path, message },
        other => DataError::Image {
            path: path.to_path_buf(),
            message: other.to_string(),
        },
    })
}

/// Encode an RGB image as PNG bytes (deterministic: the same pixels give the same bytes).
/// `small` picks the slowest, best compression (for images committed to docs).
pub fn encode_png(image: &RgbImage, small: bool) -> Result<Vec<u8>, image::ImageError> {
    let mut bytes = Vec::new();
    let (compression, filter) = if small {
        (CompressionType::Best, PngFilter::Adaptive)
    } else {
        (CompressionType::Fast, PngFilter::Adaptive)
    };
    PngEncoder::new_with_quality(&mut bytes, compression, filter).write_image(
        image.as_raw(),
        image.width(),
        image.height(),
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(bytes)
}

/// Write an RGB image as a PNG file atomically (temporary file + rename).
pub fn write_png_atomic(path: &Path, image: &RgbImage) -> Result<(), DataError> {
    let bytes = encode_png(image, false).map_err(|e| DataError::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    crate::write_atomic(path, &bytes).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_is_lossless_and_deterministic() -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let image = RgbImage::from_fn(7, 5, |x, y| {
            image::Rgb([(x * 30) as u8, (y * 40) as u8, 200])
        });
        let path = dir.path().join("a.png");
        write_png_atomic(&path, &image)?;
        let back = read_rgb(&path)?;
        assert_eq!(back, image);
        assert_eq!(encode_png(&image, true)?, encode_png(&image, true)?);
        assert_eq!(image_size(&path, Side::Left)?, (7, 5));
        Ok(())
    }

    #[test]
    fn missing_and_corrupt_files_are_told_apart() -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let missing = dir.path().join("nope.png");
        assert!(matches!(
            decode_rgb(&missing, Side::Right),
            Err(FrameProblem::MissingImage {
                side: Side::Right,
                ..
            })
        ));
        let corrupt = dir.path().join("bad.png");
        std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\nthis is not a png")?;
        assert!(matches!(
            decode_rgb(&corrupt, Side::Left),
            Err(FrameProblem::CorruptImage { .. })
        ));
        Ok(())
    }
}
