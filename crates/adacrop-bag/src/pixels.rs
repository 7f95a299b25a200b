//! Image messages to 8-bit RGB: raw `sensor_msgs/Image` pixel encodings (row padding and
//! byte order honoured) and `sensor_msgs/CompressedImage` JPEG and PNG.

use image::RgbImage;
use thiserror::Error;

use crate::messages::{CompressedImage, Image};

/// The raw encodings the importer reads.
pub const RAW_ENCODINGS: [&str; 8] = [
    "rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "rgb16", "bgr16",
];

/// Why an image message could not be turned into pixels.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum PixelError {
    /// A raw encoding the importer does not read.
    #[error("unknown image encoding `{encoding}` (supported: {})", RAW_ENCODINGS.join(", "))]
    UnknownEncoding {
        /// The message's `encoding`.
        encoding: String,
    },
    /// A compressed format that is neither JPEG nor PNG.
    #[error("unknown compressed image format `{format}` (supported: jpeg, png)")]
    UnknownFormat {
        /// The message's `format`.
        format: String,
    },
    /// `step` is smaller than a row of pixels.
    #[error("row step {step} bytes is less than width {width} x {bytes_per_pixel} bytes")]
    StepTooSmall {
        /// The message's `step`.
        step: u32,
        /// Columns.
        width: u32,
        /// Bytes per pixel of the encoding.
        bytes_per_pixel: u32,
    },
    /// Fewer data bytes than `step * (height - 1) + width * bytes per pixel`.
    #[error("{have} bytes of pixel data, {need} needed for {width}x{height} {encoding}")]
    ShortData {
        /// Bytes needed.
        need: usize,
        /// Bytes present.
        have: usize,
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// Encoding.
        encoding: String,
    },
    /// An empty image.
    #[error("image is {width}x{height}")]
    Empty {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
    },
    /// The compressed bytes did not decode.
    #[error("{format} image does not decode: {message}")]
    Decode {
        /// The format.
        format: String,
        /// The decoder's message.
        message: String,
    },
}

/// Channel layout of a raw encoding: bytes per channel, channels, and where R, G, B sit.
struct Layout {
    bytes: usize,
    channels: usize,
    rgb: [usize; 3],
}

fn layout(encoding: &str) -> Option<Layout> {
    let l = |bytes, channels, rgb| Layout {
        bytes,
        channels,
        rgb,
    };
    Some(match encoding {
        "rgb8" => l(1, 3, [0, 1, 2]),
        "bgr8" => l(1, 3, [2, 1, 0]),
        "rgba8" => l(1, 4, [0, 1, 2]),
        "bgra8" => l(1, 4, [2, 1, 0]),
        "mono8" => l(1, 1, [0, 0, 0]),
        "mono16" => l(2, 1, [0, 0, 0]),
        "rgb16" => l(2, 3, [0, 1, 2]),
        "bgr16" => l(2, 3, [2, 1, 0]),
        _ => return None,
    })
}

/// Raw pixels to RGB. 16-bit channels keep their high byte, read in the message's byte order
/// (`is_bigendian`); padding past each row's pixels (`step`) is skipped.
pub fn raw_to_rgb(image: &Image<'_>) -> Result<RgbImage, PixelError> {
    let Some(layout) = layout(&image.encoding) else {
        return Err(PixelError::UnknownEncoding {
            encoding: image.encoding.clone(),
        });
    };
    let (w, h) = (image.width, image.height);
    if w == 0 || h == 0 {
        return Err(PixelError::Empty {
            width: w,
            height: h,
        });
    }
    let bpp = layout.bytes * layout.channels;
    let row = w as usize * bpp;
    let step = image.step as usize;
    if step < row {
        return Err(PixelError::StepTooSmall {
            step: image.step,
            width: w,
            bytes_per_pixel: bpp as u32,
        });
    }
    let need = step * (h as usize - 1) + row;
    if image.data.len() < need {
        return Err(PixelError::ShortData {
            need,
            have: image.data.len(),
            width: w,
            height: h,
            encoding: image.encoding.clone(),
        });
    }
    // The high byte of a 16-bit channel: the first byte when big endian.
    let high = if layout.bytes == 2 && image.is_bigendian == 0 {
        1
    } else {
        0
    };
    let mut out = RgbImage::new(w, h);
    for (y, out_row) in out.chunks_exact_mut(w as usize * 3).enumerate() {
        let src = &image.data[y * step..y * step + row];
        for (px, dst) in src.chunks_exact(bpp).zip(out_row.chunks_exact_mut(3)) {
            for (d, &c) in dst.iter_mut().zip(&layout.rgb) {
                *d = px[c * layout.bytes + high];
            }
        }
    }
    Ok(out)
}

/// JPEG or PNG bytes to RGB. The format string may be `jpeg`, `png` or image_transport's
/// `"<encoding>; <format> compressed <encoding>"`; the file's own magic bytes decide.
pub fn compressed_to_rgb(image: &CompressedImage<'_>) -> Result<RgbImage, PixelError> {
    let format = image.format.to_ascii_lowercase();
    let named = if format.contains("jpeg") || format.contains("jpg") {
        image::ImageFormat::Jpeg
    } else if format.contains("png") {
        image::ImageFormat::Png
    } else {
        return Err(PixelError::UnknownFormat {
            format: image.format.clone(),
        });
    };
    let guessed = image::guess_format(image.data).unwrap_or(named);
    let decoded = image::load_from_memory_with_format(image.data, guessed).map_err(|e| {
        PixelError::Decode {
            format: image.format.clone(),
            message: e.to_string(),
        }
    })?;
    Ok(decoded.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::Header;

    fn raw<'a>(encoding: &str, w: u32, h: u32, step: u32, be: u8, data: &'a [u8]) -> Image<'a> {
        Image {
            header: Header::default(),
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: be,
            step,
            data,
        }
    }

    #[test]
    fn every_raw_encoding_with_row_padding() -> Result<(), PixelError> {
        // 2x2 image, rows padded to 16 bytes.
        let want = [[10u8, 20, 30], [40, 50, 60], [70, 80, 90], [100, 110, 120]];
        for (encoding, bpp) in [("rgb8", 3), ("bgr8", 3), ("rgba8", 4), ("bgra8", 4)] {
            let mut data = vec![0xEEu8; 32];
            for (i, p) in want.iter().enumerate() {
                let at = (i / 2) * 16 + (i % 2) * bpp;
                let px: Vec<u8> = match encoding {
                    "rgb8" => p.to_vec(),
                    "bgr8" => vec![p[2], p[1], p[0]],
                    "rgba8" => vec![p[0], p[1], p[2], 255],
                    _ => vec![p[2], p[1], p[0], 255],
                };
                data[at..at + bpp].copy_from_slice(&px);
            }
            let rgb = raw_to_rgb(&raw(encoding, 2, 2, 16, 0, &data))?;
            for (i, p) in want.iter().enumerate() {
                assert_eq!(
                    rgb.get_pixel(i as u32 % 2, i as u32 / 2).0,
                    *p,
                    "{encoding}"
                );
            }
        }
        let mono = raw_to_rgb(&raw("mono8", 3, 1, 3, 0, &[1, 2, 3]))?;
        assert_eq!(mono.get_pixel(2, 0).0, [3, 3, 3]);
        Ok(())
    }

    #[test]
    fn sixteen_bit_channels_honour_the_byte_order() -> Result<(), PixelError> {
        let little = raw_to_rgb(&raw("mono16", 1, 1, 2, 0, &[0x34, 0x12]))?;
        assert_eq!(little.get_pixel(0, 0).0, [0x12; 3]);
        let big = raw_to_rgb(&raw("mono16", 1, 1, 2, 1, &[0x12, 0x34]))?;
        assert_eq!(big.get_pixel(0, 0).0, [0x12; 3]);
        let bgr = raw_to_rgb(&raw("bgr16", 1, 1, 6, 1, &[3, 0, 2, 0, 1, 0]))?;
        assert_eq!(bgr.get_pixel(0, 0).0, [1, 2, 3]);
        Ok(())
    }

    #[test]
    fn bad_raw_images_are_errors() {
        let e = raw_to_rgb(&raw("bayer_rggb8", 1, 1, 1, 0, &[0])).err();
        assert!(
            matches!(e, Some(PixelError::UnknownEncoding { .. })),
            "{e:?}"
        );
        let e = raw_to_rgb(&raw("rgb8", 2, 1, 5, 0, &[0; 6])).err();
        assert!(matches!(e, Some(PixelError::StepTooSmall { .. })), "{e:?}");
        let e = raw_to_rgb(&raw("rgb8", 2, 2, 6, 0, &[0; 11])).err();
        assert!(matches!(e, Some(PixelError::ShortData { .. })), "{e:?}");
        let e = raw_to_rgb(&raw("rgb8", 0, 2, 6, 0, &[])).err();
        assert!(matches!(e, Some(PixelError::Empty { .. })), "{e:?}");
    }

    #[test]
    fn png_is_lossless_and_unknown_formats_are_refused() -> Result<(), Box<dyn std::error::Error>> {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 70, 9]));
        let png = adacrop_data::encode_png(&img, false)?;
        let msg = CompressedImage {
            header: Header::default(),
            format: "rgb8; png compressed bgr8".into(),
            data: &png,
        };
        assert_eq!(compressed_to_rgb(&msg)?, img);
        let h264 = CompressedImage {
            format: "h264".into(),
            ..msg.clone()
        };
        assert!(matches!(
            compressed_to_rgb(&h264),
            Err(PixelError::UnknownFormat { .. })
        ));
        let broken = CompressedImage {
            format: "jpeg".into(),
            data: &[0xFF, 0xD8, 0xFF, 0x00],
            ..msg
        };
        assert!(matches!(
            compressed_to_rgb(&broken),
            Err(PixelError::Decode { .. })
        ));
        Ok(())
    }
}
