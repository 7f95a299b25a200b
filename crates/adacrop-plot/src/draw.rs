//! Drawing keypoints and row lines on images (with imageproc), and composing pictures: padding,
//! side-by-side pairs and grids. Used by `adacrop show`, the predict overlays and the demo's
//! figure.
//!
//! Coordinates follow `docs/geometry.md`: a keypoint `[u, v]` is in image pixels with pixel
//! centres at integers. Every drawing call takes `origin`, the canvas position of the image's
//! pixel `(0, 0)`, so the same labels can be drawn on a padded or tiled canvas; anything outside
//! the canvas is clipped.

use adacrop_geometry::{Keypoint, KeypointTriple};
use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_line_segment_mut};

/// Ground-truth labels: yellow with a black outline.
pub const LABEL_COLOUR: Rgb<u8> = Rgb([255, 214, 0]);
/// Predictions: magenta.
pub const PREDICTION_COLOUR: Rgb<u8> = Rgb([255, 0, 200]);
/// Background of padding and gaps: dark grey.
pub const BACKGROUND: Rgb<u8> = Rgb([48, 48, 48]);

/// How a keypoint triple is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Style {
    /// Colour of the markers and the row lines.
    pub colour: Rgb<u8>,
    /// Radius of each keypoint's filled disc, pixels.
    pub radius: i32,
    /// Width of the row lines, pixels (1 or more).
    pub line_width: u32,
    /// A ring one pixel wider than the disc, for contrast (`None`: no ring).
    pub outline: Option<Rgb<u8>>,
}

impl Style {
    /// The style of ground-truth labels at full resolution.
    pub fn label() -> Self {
        Self {
            colour: LABEL_COLOUR,
            radius: 3,
            line_width: 1,
            outline: Some(Rgb([0, 0, 0])),
        }
    }

    /// The style of predictions at full resolution.
    pub fn prediction() -> Self {
        Self {
            colour: PREDICTION_COLOUR,
            ..Self::label()
        }
    }

    /// The same style with another disc radius (e.g. for small thumbnails).
    pub fn with_radius(self, radius: i32) -> Self {
        Self { radius, ..self }
    }
}

/// Draw a keypoint triple: the two row lines (vanishing point to each intercept, drawn across
/// the canvas even where the intercept lies outside the image), then a disc on each keypoint
/// that falls on the canvas.
pub fn draw_triple(
    canvas: &mut RgbImage,
    triple: &KeypointTriple,
    origin: (i32, i32),
    style: &Style,
) {
    draw_row_lines(canvas, triple, origin, style);
    draw_markers(canvas, triple, origin, style);
}

/// Draw the two row lines of a triple: segments from the vanishing point to each intercept,
/// clipped to the canvas.
pub fn draw_row_lines(
    canvas: &mut RgbImage,
    triple: &KeypointTriple,
    origin: (i32, i32),
    style: &Style,
) {
    for intercept in [triple.left_intercept, triple.right_intercept] {
        draw_segment(
            canvas,
            triple.vanishing_point,
            intercept,
            origin,
            style.colour,
            style.line_width,
        );
    }
}

/// Draw a disc (with its outline ring) on each of the three keypoints.
pub fn draw_markers(
    canvas: &mut RgbImage,
    triple: &KeypointTriple,
    origin: (i32, i32),
    style: &Style,
) {
    for p in triple.to_array() {
        draw_marker(canvas, p, origin, style);
    }
}

/// Draw one keypoint's disc (and outline ring); nothing if it is off the canvas.
pub fn draw_marker(canvas: &mut RgbImage, p: Keypoint, origin: (i32, i32), style: &Style) {
    let Some(centre) = canvas_pixel(canvas, p, origin, style.radius + 1) else {
        return;
    };
    if let Some(outline) = style.outline {
        draw_filled_circle_mut(canvas, centre, style.radius + 1, outline);
    }
    draw_filled_circle_mut(canvas, centre, style.radius, style.colour);
}

/// Draw the segment from `a` to `b` (image pixels), clipped to the canvas, `width` pixels wide.
pub fn draw_segment(
    canvas: &mut RgbImage,
    a: Keypoint,
    b: Keypoint,
    origin: (i32, i32),
    colour: Rgb<u8>,
    width: u32,
) {
    let to_canvas = |p: Keypoint| [p[0] + f64::from(origin.0), p[1] + f64::from(origin.1)];
    let (w, h) = canvas.dimensions();
    let Some((start, end)) = clip_segment(to_canvas(a), to_canvas(b), w, h) else {
        return;
    };
    // Thicken across the line's minor axis.
    let steep = (end[1] - start[1]).abs() > (end[0] - start[0]).abs();
    for k in 0..width.max(1) {
        let offset = f64::from(k) - f64::from(width.max(1) - 1) / 2.0;
        let (dx, dy) = if steep { (offset, 0.0) } else { (0.0, offset) };
        // imageproc truncates to integers: add 0.5 so pixels are rounded to the nearest.
        let s = ((start[0] + dx + 0.5) as f32, (start[1] + dy + 0.5) as f32);
        let e = ((end[0] + dx + 0.5) as f32, (end[1] + dy + 0.5) as f32);
        draw_line_segment_mut(canvas, s, e, colour);
    }
}

/// The canvas pixel of image point `p`, if a disc of `radius` around it touches the canvas.
fn canvas_pixel(
    canvas: &RgbImage,
    p: Keypoint,
    origin: (i32, i32),
    radius: i32,
) -> Option<(i32, i32)> {
    if !p[0].is_finite() || !p[1].is_finite() {
        return None;
    }
    let x = p[0].round() + f64::from(origin.0);
    let y = p[1].round() + f64::from(origin.1);
    let r = f64::from(radius);
    let inside = x >= -r
        && y >= -r
        && x <= f64::from(canvas.width()) - 1.0 + r
        && y <= f64::from(canvas.height()) - 1.0 + r;
    inside.then_some((x as i32, y as i32))
}

/// Clip the segment `a`-`b` to the pixel-centre rectangle `[0, w-1] x [0, h-1]`
/// (Liang-Barsky); `None` when no part of it is inside or an end is not finite.
pub fn clip_segment(a: [f64; 2], b: [f64; 2], w: u32, h: u32) -> Option<([f64; 2], [f64; 2])> {
    if !(a.iter().chain(&b).all(|x| x.is_finite())) || w == 0 || h == 0 {
        return None;
    }
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let (xmax, ymax) = (f64::from(w) - 1.0, f64::from(h) - 1.0);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a[0]),
        (dx, xmax - a[0]),
        (-dy, a[1]),
        (dy, ymax - a[1]),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    (t0 <= t1).then(|| {
        (
            [a[0] + t0 * dx, a[1] + t0 * dy],
            [a[0] + t1 * dx, a[1] + t1 * dy],
        )
    })
}

/// The image with a border of `pad` pixels of `background` on every side.
pub fn pad(image: &RgbImage, pad: u32, background: Rgb<u8>) -> RgbImage {
    let mut out = RgbImage::from_pixel(
        image.width() + 2 * pad,
        image.height() + 2 * pad,
        background,
    );
    image::imageops::replace(&mut out, image, i64::from(pad), i64::from(pad));
    out
}

/// Images side by side, top-aligned, `gap` pixels apart, on `background`.
pub fn hstack(images: &[&RgbImage], gap: u32, background: Rgb<u8>) -> RgbImage {
    let gaps = gap * (images.len().max(1) as u32 - 1);
    let width = images.iter().map(|i| i.width()).sum::<u32>() + gaps;
    let height = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = RgbImage::from_pixel(width.max(1), height.max(1), background);
    let mut x = 0i64;
    for image in images {
        image::imageops::replace(&mut out, *image, x, 0);
        x += i64::from(image.width() + gap);
    }
    out
}

/// Rows of images (each row side by side), stacked top to bottom, `gap` pixels apart and
/// around, on `background`.
pub fn grid(rows: &[Vec<RgbImage>], gap: u32, background: Rgb<u8>) -> RgbImage {
    let strips: Vec<RgbImage> = rows
        .iter()
        .map(|row| hstack(&row.iter().collect::<Vec<_>>(), gap, background))
        .collect();
    let width = strips.iter().map(|s| s.width()).max().unwrap_or(0) + 2 * gap;
    let height = strips.iter().map(|s| s.height() + gap).sum::<u32>() + gap;
    let mut out = RgbImage::from_pixel(width.max(1), height.max(1), background);
    let mut y = i64::from(gap);
    for strip in &strips {
        image::imageops::replace(&mut out, strip, i64::from(gap), y);
        y += i64::from(strip.height() + gap);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn triple() -> KeypointTriple {
        KeypointTriple {
            vanishing_point: [30.0, 8.0],
            left_intercept: [-25.0, 39.0],
            right_intercept: [50.0, 39.0],
        }
    }

    #[test]
    fn clipping_keeps_the_inside_part_of_the_line() -> Result<(), &'static str> {
        let (s, e) = clip_segment([30.0, 8.0], [-25.0, 39.0], 64, 40).ok_or("no segment")?;
        assert_eq!(s, [30.0, 8.0]);
        assert!(
            e[0].abs() < 1e-9,
            "clipped end should be on the left border, got {e:?}"
        );
        let v_at_border = 8.0 + 31.0 * 30.0 / 55.0;
        assert!((e[1] - v_at_border).abs() < 1e-9);
        assert!(clip_segment([-5.0, -5.0], [-1.0, -9.0], 64, 40).is_none());
        assert!(clip_segment([f64::NAN, 0.0], [1.0, 1.0], 64, 40).is_none());
        Ok(())
    }

    #[test]
    fn markers_and_lines_land_on_the_keypoints() {
        let bg = Rgb([10, 20, 30]);
        let mut canvas = RgbImage::from_pixel(64 + 2 * 8, 40 + 2 * 8, bg);
        draw_triple(&mut canvas, &triple(), (8, 8), &Style::label());
        assert_eq!(*canvas.get_pixel(38, 16), LABEL_COLOUR, "vanishing point");
        assert_eq!(*canvas.get_pixel(58, 47), LABEL_COLOUR, "right intercept");
        // The left intercept is off the canvas; its row line still reaches the left border.
        let hit = (0..canvas.height()).any(|y| *canvas.get_pixel(0, y) == LABEL_COLOUR);
        assert!(
            hit,
            "the left row line should leave through the left border"
        );
        assert_eq!(*canvas.get_pixel(70, 5), bg, "far from every mark");
    }

    #[test]
    fn composition_sizes() {
        let a = RgbImage::new(10, 6);
        let b = RgbImage::new(7, 9);
        assert_eq!(pad(&a, 3, BACKGROUND).dimensions(), (16, 12));
        assert_eq!(hstack(&[&a, &b], 2, BACKGROUND).dimensions(), (19, 9));
        let g = grid(&[vec![a.clone(), b.clone()], vec![a]], 2, BACKGROUND);
        assert_eq!(g.dimensions(), (19 + 4, 9 + 6 + 6));
    }
}
