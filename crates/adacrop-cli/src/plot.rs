//! PNG line plots of training and adaptation curves (loss, validation L1, pseudo-label counts),
//! drawn with plotters into memory and written atomically.
//!
//! plotters is built without a font backend (no system fonts are assumed), so the plots carry no
//! text from plotters: axis extremes are printed with a small built-in digit font, and series
//! colours follow a fixed palette documented in `docs/training.md` (series 1 blue, 2 orange,
//! 3 green, 4 red, 5 purple).

use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

/// One curve: `(x, y)` points in order.
#[derive(Debug, Clone)]
pub struct Series {
    /// What the curve is (kept for callers' documentation and debugging; not drawn).
    #[allow(dead_code)]
    pub label: String,
    /// The points.
    pub points: Vec<(f64, f64)>,
}

/// One panel: curves sharing axes.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Curves, coloured by position in [`PALETTE`].
    pub series: Vec<Series>,
    /// Plot `log10(y)` (for losses spanning decades); non-positive values are dropped.
    pub log_y: bool,
}

/// Series colours, in order.
pub const PALETTE: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

const WIDTH: u32 = 800;
const PANEL_HEIGHT: u32 = 300;

/// Draw `panels` stacked vertically into a PNG at `path` (written atomically).
pub fn write_panels(path: &Path, panels: &[Panel]) -> anyhow::Result<()> {
    let height = PANEL_HEIGHT * panels.len().max(1) as u32;
    let mut buffer = vec![255u8; (WIDTH * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (WIDTH, height)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
        let areas = root.split_evenly((panels.len().max(1), 1));
        for (area, panel) in areas.iter().zip(panels) {
            draw_panel(area, panel)?;
        }
        root.present().map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    }
    let image = image::RgbImage::from_raw(WIDTH, height, buffer).context("plot buffer size")?;
    adacrop_data::write_png_atomic(path, &image)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel,
) -> anyhow::Result<()> {
    let transformed: Vec<Vec<(f64, f64)>> = panel
        .series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite() && (!panel.log_y || *y > 0.0))
                .map(|&(x, y)| (x, if panel.log_y { y.log10() } else { y }))
                .collect()
        })
        .collect();
    let all: Vec<(f64, f64)> = transformed.iter().flatten().copied().collect();
    if all.is_empty() {
        return Ok(());
    }
    let (mut x0, mut x1) = min_max(all.iter().map(|p| p.0));
    let (mut y0, mut y1) = min_max(all.iter().map(|p| p.1));
    if x1 - x0 < 1e-12 {
        x0 -= 0.5;
        x1 += 0.5;
    }
    if y1 - y0 < 1e-12 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("plot: {e}");
    let inner = area.margin(14, 14, 70, 14);
    let mut chart = ChartBuilder::on(&inner)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    // Frame and a light grid, drawn as plain lines (no text from plotters).
    let grid = RGBColor(225, 225, 225);
    for i in 0..=4 {
        let y = y0 + (y1 - y0) * f64::from(i) / 4.0;
        chart
            .draw_series(LineSeries::new([(x0, y), (x1, y)], grid))
            .map_err(err)?;
        let x = x0 + (x1 - x0) * f64::from(i) / 4.0;
        chart
            .draw_series(LineSeries::new([(x, y0), (x, y1)], grid))
            .map_err(err)?;
    }
    for (i, points) in transformed.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        chart
            .draw_series(LineSeries::new(
                points.iter().copied(),
                colour.stroke_width(2),
            ))
            .map_err(err)?;
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 3, colour.filled())))
            .map_err(err)?;
    }
    // Axis extremes in the digit font, left of the plotting area (top = max, bottom = min).
    let shown = |v: f64| if panel.log_y { 10f64.powf(v) } else { v };
    let (_, h) = area.dim_in_pixel();
    draw_number(area, 2, 14, shown(y1))?;
    draw_number(area, 2, h as i32 - 14 - 10, shown(y0))?;
    Ok(())
}

fn min_max(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    })
}

/// 3x5 glyphs for `0-9 . - e`, one row per `u8` (3 low bits, MSB = left column).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => return None,
    })
}

/// Draw a number with the digit font at pixel `(x, y)` of `area`, 2x scale.
fn draw_number<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    x: i32,
    y: i32,
    value: f64,
) -> anyhow::Result<()> {
    let text = if value != 0.0 && (value.abs() >= 1e4 || value.abs() < 1e-2) {
        format!("{value:.1e}")
    } else {
        format!("{value:.3}")
    };
    let scale = 2;
    let mut cx = x;
    for c in text.chars() {
        if let Some(rows) = glyph(c) {
            for (r, bits) in rows.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        let px = cx + col * scale;
                        let py = y + r as i32 * scale;
                        area.draw(&Rectangle::new(
                            [(px, py), (px + scale - 1, py + scale - 1)],
                            BLACK.filled(),
                        ))
                        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
                    }
                }
            }
        }
        cx += 4 * scale;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_with_coloured_curves() -> anyhow::Result<()> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("p.png");
        let panels = [
            Panel {
                series: vec![Series {
                    label: "loss".into(),
                    points: vec![(1.0, 1.0), (2.0, 0.1), (3.0, 0.01)],
                }],
                log_y: true,
            },
            Panel {
                series: vec![
                    Series {
                        label: "a".into(),
                        points: vec![(1.0, 30.0), (2.0, 10.0)],
                    },
                    Series {
                        label: "b".into(),
                        points: vec![(1.0, 3.0), (2.0, 5.0)],
                    },
                ],
                log_y: false,
            },
        ];
        write_panels(&path, &panels)?;
        let img = image::open(&path)?.to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, 2 * PANEL_HEIGHT));
        let has = |c: RGBColor| img.pixels().any(|p| p.0 == [c.0, c.1, c.2]);
        assert!(has(PALETTE[0]) && has(PALETTE[1]));
        assert!(img.pixels().any(|p| p.0 == [0, 0, 0]), "no digits drawn");
        Ok(())
    }
}
