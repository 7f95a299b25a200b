//! The embedded font: DejaVu Sans (regular and bold) from the `dejavu` crate, parsed once and
//! rasterised with `ab_glyph` (kerning and side bearings applied), for the plots' text (through
//! [`crate::canvas::Canvas`]) and for captions drawn onto `RgbImage`s.

use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use image::RgbImage;

use crate::PlotError;

/// The font family named in the plots' text styles (every family is set in DejaVu Sans).
pub(crate) const FAMILY: &str = "sans-serif";

/// The largest text size drawn, pixels (larger requests are clamped).
const MAX_SIZE_PX: f32 = 512.0;

/// DejaVu Sans, or DejaVu Sans Bold, parsed once (`None` only if the embedded bytes were not a
/// font).
fn font(bold: bool) -> Option<&'static FontRef<'static>> {
    static REGULAR: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    static BOLD: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    if bold {
        BOLD.get_or_init(|| FontRef::try_from_slice(dejavu::sans::bold()).ok())
            .as_ref()
    } else {
        REGULAR
            .get_or_init(|| FontRef::try_from_slice(dejavu::sans::regular()).ok())
            .as_ref()
    }
}

/// Check that both embedded fonts parse.
pub(crate) fn ensure_loaded() -> Result<(), PlotError> {
    if font(false).is_some() && font(true).is_some() {
        Ok(())
    } else {
        Err(PlotError::Font)
    }
}

/// A usable text size, or `None` for a non-finite or non-positive one.
fn clamp_size(size_px: f32) -> Option<f32> {
    (size_px.is_finite() && size_px > 0.0).then(|| size_px.min(MAX_SIZE_PX))
}

/// Width and height in pixels of the line box of `text` at `size_px`; `(0, 0)` for an unusable
/// size.
pub(crate) fn text_box(size_px: f32, text: &str, bold: bool) -> (u32, u32) {
    let (Some(font), Some(size)) = (font(bold), clamp_size(size_px)) else {
        return (0, 0);
    };
    let scaled = font.as_scaled(PxScale::from(size));
    let mut width = 0f32;
    let mut previous = None;
    for c in text.chars().filter(|c| !c.is_control()) {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            width += scaled.kern(p, id);
        }
        width += scaled.h_advance(id);
        previous = Some(id);
    }
    (width.max(0.0).ceil() as u32, size.ceil() as u32)
}

/// Rasterise `text` at `size_px`: `put(x, y, coverage)` for every covered pixel, `x` and `y`
/// relative to the top-left corner of the line box (baseline at the font's ascent).
pub(crate) fn rasterize(size_px: f32, text: &str, bold: bool, mut put: impl FnMut(i32, i32, f32)) {
    let (Some(font), Some(size)) = (font(bold), clamp_size(size_px)) else {
        return;
    };
    let scale = PxScale::from(size);
    let scaled = font.as_scaled(scale);
    let baseline = scaled.ascent();
    let mut caret = 0f32;
    let mut previous = None;
    for c in text.chars().filter(|c| !c.is_control()) {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            caret += scaled.kern(p, id);
        }
        let glyph = id.with_scale_and_position(scale, point(caret, baseline));
        caret += scaled.h_advance(id);
        previous = Some(id);
        let Some(outline) = font.outline_glyph(glyph) else {
            continue;
        };
        let bounds = outline.px_bounds();
        let (left, top) = (bounds.min.x as i32, bounds.min.y as i32);
        outline.draw(|gx, gy, coverage| {
            if coverage > 0.0 {
                put(left + gx as i32, top + gy as i32, coverage.min(1.0));
            }
        });
    }
}

/// Width in pixels of `text` set in the embedded font at `size_px` (the font's line height,
/// ascent to descent, in pixels); 0 for an empty text or an unusable size.
pub fn text_width(size_px: f32, text: &str) -> u32 {
    text_box(size_px, text, false).0
}

/// Draw `text` onto `img` in the embedded font (DejaVu Sans), anti-aliased, with the top-left
/// corner of its line box at pixel `(x, y)`: `size_px` is the line height (ascent to descent)
/// in pixels, so the text occupies rows `y .. y + size_px` and [`text_width`] columns from `x`.
/// Parts outside the image are clipped; control characters are skipped; a non-finite or
/// non-positive size draws nothing.
pub fn draw_text(img: &mut RgbImage, x: i32, y: i32, size_px: f32, text: &str, color: [u8; 3]) {
    let (width, height) = (i64::from(img.width()), i64::from(img.height()));
    rasterize(size_px, text, false, |gx, gy, coverage| {
        let (px, py) = (i64::from(x) + i64::from(gx), i64::from(y) + i64::from(gy));
        if px < 0 || py < 0 || px >= width || py >= height {
            return;
        }
        let pixel = img.get_pixel_mut(px as u32, py as u32);
        for (channel, target) in pixel.0.iter_mut().zip(color) {
            let blended = f32::from(*channel) * (1.0 - coverage) + f32::from(target) * coverage;
            *channel = blended.round().clamp(0.0, 255.0) as u8;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_fonts_load() {
        assert!(ensure_loaded().is_ok());
        let (regular, bold) = (
            text_box(20.0, "Title", false),
            text_box(20.0, "Title", true),
        );
        assert!(bold.0 > regular.0, "bold is wider: {bold:?} vs {regular:?}");
        assert_eq!(regular.1, 20);
    }

    #[test]
    fn text_is_drawn_inside_its_box() {
        let mut img = RgbImage::from_pixel(200, 40, image::Rgb([255, 255, 255]));
        draw_text(&mut img, 10, 5, 20.0, "labels", [0, 0, 0]);
        let dark: Vec<(u32, u32)> = img
            .enumerate_pixels()
            .filter(|(_, _, p)| p.0[0] < 128)
            .map(|(x, y, _)| (x, y))
            .collect();
        assert!(dark.len() > 50, "only {} dark pixels", dark.len());
        let w = text_width(20.0, "labels");
        assert!(w > 30 && w < 100, "width {w}");
        for (x, y) in dark {
            assert!((9..=10 + w + 1).contains(&x), "x {x} outside the text");
            assert!((5..=25).contains(&y), "y {y} outside the line box");
        }
    }

    #[test]
    fn different_texts_give_different_pixels_and_bad_input_draws_nothing() {
        let blank = RgbImage::from_pixel(120, 30, image::Rgb([40, 40, 40]));
        let mut a = blank.clone();
        let mut b = blank.clone();
        draw_text(&mut a, 2, 2, 18.0, "adapted", [230, 230, 230]);
        draw_text(&mut b, 2, 2, 18.0, "source", [230, 230, 230]);
        assert_ne!(a, b);
        let mut c = blank.clone();
        draw_text(&mut c, 2, 2, f32::NAN, "x", [0, 0, 0]);
        draw_text(&mut c, 2, 2, -3.0, "x", [0, 0, 0]);
        draw_text(&mut c, -500, 900, 18.0, "far outside", [0, 0, 0]);
        draw_text(&mut c, 2, 2, 18.0, "", [0, 0, 0]);
        assert_eq!(c, blank);
        assert_eq!(text_width(f32::INFINITY, "x"), 0);
        assert_eq!(text_width(12.0, ""), 0);
    }
}
