//! Image preprocessing for the encoders: 8-bit RGB images become ImageNet-normalised float
//! batches `[N, 3, H, W]` at the encoder input size, optionally mirrored horizontally.
//!
//! # Resize
//! Separable resampling with a triangle (tent) kernel, i.e. bilinear interpolation:
//! - **Pixel-centre correct**: output pixel `x_out` samples the source at
//!   `x_src = (x_out + 0.5) * (W_src / W_out) - 0.5` (pixel centres at integer coordinates,
//!   PyTorch's `align_corners = false`). Keypoints map the same way:
//!   `u_in = (u_src + 0.5) * W_in / W_src - 0.5`.
//! - **Antialiased when shrinking**: for a scale factor `s = W_src / W_out > 1` the tent is
//!   widened to a half-width of `s` source pixels (as PIL's bilinear filter does), so every source
//!   pixel contributes and no aliasing appears; when enlarging (or at equal size) the half-width
//!   is 1 pixel, which is plain bilinear interpolation (and the identity at equal size).
//! - Taps that fall outside the source are dropped and the remaining weights renormalised.
//!
//! Pixel values are taken as stored (sRGB, no linearisation), scaled to `[0, 1]` and then
//! normalised with [`IMAGENET_MEAN`] / [`IMAGENET_STD`], as DINOv2 expects.
//!
//! # Flip
//! The flipped variant mirrors the resized image (column `x` ↔ `W - 1 - x`). Because the resize
//! kernel is symmetric, this equals resizing the mirrored source up to float rounding.
//!
//! Everything here is deterministic (no threads share an accumulator).

use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use rayon::prelude::*;
use thiserror::Error;

use crate::encoder::{IMAGENET_MEAN, IMAGENET_STD};

/// Why an image could not be preprocessed.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum PreprocessError {
    /// A source image or a target size with zero pixels.
    #[error("cannot resize a {src_width}x{src_height} image to {width}x{height} (empty)")]
    Empty {
        /// Source width.
        src_width: usize,
        /// Source height.
        src_height: usize,
        /// Target width.
        width: usize,
        /// Target height.
        height: usize,
    },
    /// An empty batch.
    #[error("an empty batch of images")]
    EmptyBatch,
}

/// Resampling taps of one output index: first source index and its weights.
struct Taps {
    start: usize,
    weights: Vec<f32>,
}

/// Tent-kernel taps for resampling `src` samples to `dst` samples (see the module docs).
fn taps(src: usize, dst: usize) -> Vec<Taps> {
    let scale = src as f64 / dst as f64;
    let support = scale.max(1.0);
    (0..dst)
        .map(|o| {
            let centre = (o as f64 + 0.5) * scale - 0.5;
            let lo = (centre - support).floor().max(0.0) as usize;
            let hi = ((centre + support).ceil() as usize).min(src - 1);
            let mut weights: Vec<f64> = (lo..=hi)
                .map(|i| (1.0 - (i as f64 - centre).abs() / support).max(0.0))
                .collect();
            let sum: f64 = weights.iter().sum();
            if sum > 0.0 {
                weights.iter_mut().for_each(|w| *w /= sum);
            } else {
                // Cannot happen for valid sizes; fall back to the nearest pixel.
                weights.iter_mut().for_each(|w| *w = 0.0);
                let nearest = (centre.round().max(0.0) as usize).min(src - 1) - lo;
                weights[nearest] = 1.0;
            }
            Taps {
                start: lo,
                weights: weights.into_iter().map(|w| w as f32).collect(),
            }
        })
        .collect()
}

/// Resize an RGB image to `width` x `height` (see the module docs) and return planar RGB in
/// `[0, 1]`, layout `[3, height, width]`.
pub fn resize_planar(
    image: &RgbImage,
    width: usize,
    height: usize,
) -> Result<Vec<f32>, PreprocessError> {
    let (sw, sh) = (image.width() as usize, image.height() as usize);
    if sw == 0 || sh == 0 || width == 0 || height == 0 {
        return Err(PreprocessError::Empty {
            src_width: sw,
            src_height: sh,
            width,
            height,
        });
    }
    let raw = image.as_raw();
    // Horizontal pass: [sh, width, 3] interleaved.
    let xt = taps(sw, width);
    let mut horiz = vec![0.0f32; sh * width * 3];
    for y in 0..sh {
        let row = &raw[y * sw * 3..(y + 1) * sw * 3];
        let out = &mut horiz[y * width * 3..(y + 1) * width * 3];
        for (x, t) in xt.iter().enumerate() {
            let mut acc = [0.0f32; 3];
            for (k, w) in t.weights.iter().enumerate() {
                let p = (t.start + k) * 3;
                acc[0] += w * row[p] as f32;
                acc[1] += w * row[p + 1] as f32;
                acc[2] += w * row[p + 2] as f32;
            }
            out[x * 3..x * 3 + 3].copy_from_slice(&acc);
        }
    }
    // Vertical pass into planar output.
    let yt = taps(sh, height);
    let plane = width * height;
    let mut out = vec![0.0f32; 3 * plane];
    for (y, t) in yt.iter().enumerate() {
        for x in 0..width {
            let mut acc = [0.0f32; 3];
            for (k, w) in t.weights.iter().enumerate() {
                let p = ((t.start + k) * width + x) * 3;
                acc[0] += w * horiz[p];
                acc[1] += w * horiz[p + 1];
                acc[2] += w * horiz[p + 2];
            }
            for (c, a) in acc.iter().enumerate() {
                out[c * plane + y * width + x] = a / 255.0;
            }
        }
    }
    Ok(out)
}

/// Mirror a planar `[channels, height, width]` buffer horizontally in place.
pub fn flip_planar(data: &mut [f32], width: usize) {
    if width == 0 {
        return;
    }
    for row in data.chunks_mut(width) {
        row.reverse();
    }
}

/// Normalise planar RGB in `[0, 1]` (`[3, H, W]`) with the ImageNet mean and std, in place.
pub fn normalize_planar(data: &mut [f32]) {
    let plane = data.len() / 3;
    for c in 0..3 {
        let (mean, std) = (IMAGENET_MEAN[c], IMAGENET_STD[c]);
        for v in &mut data[c * plane..(c + 1) * plane] {
            *v = (*v - mean) / std;
        }
    }
}

/// One image as the encoder input: resized to `input_size = (height, width)`, normalised, and
/// mirrored when `flipped`. Layout `[3, height, width]`.
pub fn image_to_input(
    image: &RgbImage,
    input_size: (usize, usize),
    flipped: bool,
) -> Result<Vec<f32>, PreprocessError> {
    let (height, width) = input_size;
    let mut data = resize_planar(image, width, height)?;
    normalize_planar(&mut data);
    if flipped {
        flip_planar(&mut data, width);
    }
    Ok(data)
}

/// A batch of images, each with its own flip flag, as an encoder input tensor.
///
/// # Shapes
/// - returns: `[N, 3, H, W]` with `(H, W) = input_size`, ImageNet-normalised
pub fn preprocess_items(
    items: &[(&RgbImage, bool)],
    input_size: (usize, usize),
    device: &Device,
) -> Result<Tensor<4>, PreprocessError> {
    if items.is_empty() {
        return Err(PreprocessError::EmptyBatch);
    }
    let (height, width) = input_size;
    let planes: Vec<Vec<f32>> = items
        .par_iter()
        .map(|(image, flipped)| image_to_input(image, input_size, *flipped))
        .collect::<Result<_, _>>()?;
    let data: Vec<f32> = planes.concat();
    Ok(Tensor::from_data(
        TensorData::new(data, [items.len(), 3, height, width]),
        device,
    ))
}

/// A batch of images (all flipped or none) as an encoder input tensor.
///
/// # Shapes
/// - returns: `[N, 3, H, W]` with `(H, W) = input_size`, ImageNet-normalised
pub fn preprocess_batch(
    images: &[&RgbImage],
    input_size: (usize, usize),
    flipped: bool,
    device: &Device,
) -> Result<Tensor<4>, PreprocessError> {
    let items: Vec<(&RgbImage, bool)> = images.iter().map(|i| (*i, flipped)).collect();
    preprocess_items(&items, input_size, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient_image(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                (x * 7 % 256) as u8,
                (y * 11 % 256) as u8,
                ((x + y) % 256) as u8,
            ])
        })
    }

    #[test]
    fn equal_size_is_identity() -> Result<(), PreprocessError> {
        let img = gradient_image(9, 5);
        let out = resize_planar(&img, 9, 5)?;
        for y in 0..5u32 {
            for x in 0..9u32 {
                let p = img.get_pixel(x, y);
                for c in 0..3 {
                    let v = out[c * 45 + (y * 9 + x) as usize];
                    assert!((v - p[c] as f32 / 255.0).abs() < 1e-6);
                }
            }
        }
        Ok(())
    }

    #[test]
    fn downscale_by_two_averages_neighbourhoods_centre_correctly() -> Result<(), PreprocessError> {
        // A horizontal ramp: value = x. Halving must sample at centres 0.5, 2.5, ... .
        let img = RgbImage::from_fn(8, 2, |x, _| image::Rgb([(x * 10) as u8, 0, 0]));
        let out = resize_planar(&img, 4, 2)?;
        // Interior outputs: the tent of half-width 2 centred at 2x+0.5 averages to the centre.
        for (x, &got) in out.iter().enumerate().take(3).skip(1) {
            let expected = (2.0 * x as f32 + 0.5) * 10.0 / 255.0;
            assert!((got - expected).abs() < 1e-5, "x={x}: {got} vs {expected}");
        }
        Ok(())
    }

    #[test]
    fn antialiasing_removes_a_checkerboard_when_shrinking() -> Result<(), PreprocessError> {
        let img = RgbImage::from_fn(64, 64, |x, y| {
            let v = if (x + y) % 2 == 0 { 255 } else { 0 };
            image::Rgb([v, v, v])
        });
        let out = resize_planar(&img, 16, 16)?;
        // Without antialiasing, point-sampling bilinear would return 0 or 1; a 4x tent averages.
        for v in &out {
            assert!((v - 0.5).abs() < 0.05, "aliased value {v}");
        }
        Ok(())
    }

    #[test]
    fn flipped_input_mirrors_columns_and_normalises() -> Result<(), PreprocessError> {
        let img = gradient_image(20, 12);
        let a = image_to_input(&img, (14, 28), false)?;
        let b = image_to_input(&img, (14, 28), true)?;
        for c in 0..3 {
            for y in 0..14 {
                for x in 0..28 {
                    let i = c * 14 * 28 + y * 28 + x;
                    let j = c * 14 * 28 + y * 28 + (27 - x);
                    assert_eq!(a[i], b[j]);
                }
            }
        }
        // Normalisation: a mid-grey image maps to (0.5 - mean) / std.
        let grey = RgbImage::from_pixel(4, 4, image::Rgb([128, 128, 128]));
        let g = image_to_input(&grey, (14, 14), false)?;
        let expected = (128.0 / 255.0 - IMAGENET_MEAN[1]) / IMAGENET_STD[1];
        assert!((g[196 + 7] - expected).abs() < 1e-5);
        Ok(())
    }

    #[test]
    fn empty_inputs_are_errors() {
        let img = RgbImage::new(0, 4);
        assert!(matches!(
            resize_planar(&img, 4, 4),
            Err(PreprocessError::Empty { .. })
        ));
        let device = crate::backend::default_device();
        assert_eq!(
            preprocess_items(&[], (14, 14), &device).err(),
            Some(PreprocessError::EmptyBatch)
        );
    }
}
