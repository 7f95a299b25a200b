//! Line panels: curves against a shared x axis (epoch, step, iteration), stacked vertically,
//! each panel with a title, named axes, tick labels and a legend at its right.

use std::path::Path;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::axis::Axis;
use crate::canvas::Canvas;
use crate::font::{FAMILY, ensure_loaded};
use crate::{check_panel_count, colour, draw_error, fit_text, text_width, write_png};

/// Width of a line plot, pixels.
pub const LINE_WIDTH: u32 = 900;
/// Height of each line panel, pixels (a plot of `n` panels is `n` times as high).
pub const LINE_PANEL_HEIGHT: u32 = 340;

/// Series with at most this many points also get a marker at each point.
const MARKERS_UP_TO: usize = 60;
pub(crate) const TITLE_PX: u32 = 19;
pub(crate) const AXIS_NAME_PX: u32 = 15;
pub(crate) const TICK_PX: u32 = 13;
pub(crate) const LEGEND_PX: u32 = 14;
/// Widest legend column, pixels.
const MAX_LEGEND_WIDTH: u32 = 260;
/// Coordinates beyond this magnitude are skipped (as non-finite ones are).
const LIMIT: f64 = 1e100;

/// One curve: `(x, y)` points in order, and its name in the legend.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// The legend entry (for example `vanishing point`).
    pub name: String,
    /// The points; non-finite ones and those beyond 1e100 in magnitude (and, with
    /// [`Panel::log_y`], `y` below 1e-100) are skipped.
    pub points: Vec<(f64, f64)>,
}

/// One panel: curves sharing axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Drawn above the panel.
    pub title: String,
    /// The x axis's name, with its unit where it has one (for example `epoch`).
    pub x_label: String,
    /// The y axis's name, with its unit (for example `mean L1 (px)`).
    pub y_label: String,
    /// Curves, coloured by position in [`crate::PALETTE`].
    pub series: Vec<Series>,
    /// A logarithmic y axis (for losses spanning decades); non-positive values are skipped.
    pub log_y: bool,
}

/// Draw `panels` stacked vertically (each [`LINE_WIDTH`] x [`LINE_PANEL_HEIGHT`]) and write
/// the PNG to `path` atomically. A panel without any point to draw shows "no data".
///
/// # Errors
/// [`crate::PlotError::NoPanels`] / [`crate::PlotError::TooManyPanels`] for 0 or more than
/// [`crate::MAX_PANELS`] panels; a drawing, font or write error.
pub fn line_panels(path: &Path, panels: &[Panel]) -> Result<(), crate::PlotError> {
    let image = render_line_panels(panels)?;
    write_png(path, &image)
}

/// Draw `panels` like [`line_panels`], into memory.
///
/// # Errors
/// As [`line_panels`], less the write.
pub fn render_line_panels(panels: &[Panel]) -> Result<RgbImage, crate::PlotError> {
    check_panel_count(panels.len())?;
    ensure_loaded()?;
    let height = LINE_PANEL_HEIGHT * panels.len() as u32;
    let legend_width = legend_width(panels);
    let mut image = RgbImage::from_pixel(LINE_WIDTH, height, image::Rgb([255, 255, 255]));
    {
        let root = Canvas::new(&mut image, (LINE_WIDTH, height)).into_drawing_area();
        let areas = root.split_evenly((panels.len(), 1));
        for (area, panel) in areas.iter().zip(panels) {
            draw_panel(area, panel, legend_width)?;
        }
        root.present().map_err(draw_error)?;
    }
    Ok(image)
}

/// The legend column's width: the widest series name plus the sample line, capped.
fn legend_width(panels: &[Panel]) -> u32 {
    let widest = panels
        .iter()
        .flat_map(|p| &p.series)
        .map(|s| text_width(LEGEND_PX as f32, &s.name))
        .max()
        .unwrap_or(0);
    (widest + 60).clamp(90, MAX_LEGEND_WIDTH)
}

/// The drawable points of `series` on this panel's axes.
fn usable(series: &Series, log_y: bool) -> Vec<(f64, f64)> {
    series
        .points
        .iter()
        .copied()
        .filter(|&(x, y)| {
            x.abs() <= LIMIT && y.abs() <= LIMIT && (!log_y || (1e-100..=LIMIT).contains(&y))
        })
        .collect()
}

fn draw_panel(
    area: &DrawingArea<Canvas<'_>, Shift>,
    panel: &Panel,
    legend_width: u32,
) -> Result<(), crate::PlotError> {
    let (width, _) = area.dim_in_pixel();
    let (plot_area, legend_area) = area.split_horizontally(width.saturating_sub(legend_width));
    let series: Vec<Vec<(f64, f64)>> = panel
        .series
        .iter()
        .map(|s| usable(s, panel.log_y))
        .collect();
    let all: Vec<(f64, f64)> = series.iter().flatten().copied().collect();
    let (x_axis, y_axis) = if all.is_empty() {
        (
            Axis::linear(0.0, 1.0, 0.0, false),
            if panel.log_y {
                Axis::log(1.0, 10.0, 0.0)
            } else {
                Axis::linear(0.0, 1.0, 0.0, false)
            },
        )
    } else {
        let (x0, x1) = min_max(all.iter().map(|p| p.0));
        let (y0, y1) = min_max(all.iter().map(|p| p.1));
        // Whole-number data (epochs, steps, counts) gets whole-number ticks.
        let x_integer = all.iter().all(|p| p.0.fract() == 0.0);
        let y_integer = all.iter().all(|p| p.1.fract() == 0.0);
        let y_axis = if panel.log_y {
            Axis::log(y0, y1, 0.04)
        } else {
            Axis::linear(y0, y1, 0.05, y_integer)
        };
        (Axis::linear(x0, x1, 0.02, x_integer), y_axis)
    };
    let tick_width = y_axis
        .labels()
        .iter()
        .map(|l| text_width(TICK_PX as f32, l))
        .max()
        .unwrap_or(0);
    let title = fit_text(
        &panel.title,
        TITLE_PX as f32,
        plot_area.dim_in_pixel().0.saturating_sub(20),
    );
    let mut chart = ChartBuilder::on(&plot_area)
        .caption(title, (FAMILY, TITLE_PX).into_font().style(FontStyle::Bold))
        .margin_top(8)
        .margin_bottom(6)
        .margin_left(8)
        .margin_right(18)
        .x_label_area_size(TICK_PX + AXIS_NAME_PX + 22)
        .y_label_area_size(tick_width + AXIS_NAME_PX + 24)
        .build_cartesian_2d(x_axis, y_axis)
        .map_err(draw_error)?;
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .label_style((FAMILY, TICK_PX).into_font())
        .axis_desc_style((FAMILY, AXIS_NAME_PX).into_font())
        .bold_line_style(RGBColor(215, 215, 215))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(draw_error)?;
    for (i, points) in series.iter().enumerate() {
        let c = colour(i);
        chart
            .draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(2)))
            .map_err(draw_error)?;
        if points.len() <= MARKERS_UP_TO {
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 3, c.filled())))
                .map_err(draw_error)?;
        }
    }
    if all.is_empty() {
        let (w, h) = chart.plotting_area().dim_in_pixel();
        let style = (FAMILY, AXIS_NAME_PX)
            .into_font()
            .color(&RGBColor(110, 110, 110))
            .pos(Pos::new(HPos::Center, VPos::Center));
        let (x_range, y_range) = chart.plotting_area().get_pixel_range();
        let centre = (x_range.start + w as i32 / 2, y_range.start + h as i32 / 2);
        area.draw(&Text::new("no data", rebase(area, centre), style))
            .map_err(draw_error)?;
    }
    let top = chart.plotting_area().get_pixel_range().1.start - area.get_pixel_range().1.start;
    draw_legend(&legend_area, top, &panel.series)?;
    Ok(())
}

/// An absolute backend pixel as a pixel of `area`.
fn rebase(area: &DrawingArea<Canvas<'_>, Shift>, absolute: (i32, i32)) -> (i32, i32) {
    let (x, y) = area.get_pixel_range();
    (absolute.0 - x.start, absolute.1 - y.start)
}

/// Legend entries (a sample line with a marker, then the name), from `top` pixels down.
fn draw_legend(
    area: &DrawingArea<Canvas<'_>, Shift>,
    top: i32,
    series: &[Series],
) -> Result<(), crate::PlotError> {
    let (width, _) = area.dim_in_pixel();
    let row = LEGEND_PX as i32 + 8;
    for (i, s) in series.iter().enumerate() {
        let y = top + 6 + row * i as i32 + row / 2;
        let c = colour(i);
        area.draw(&PathElement::new(vec![(4, y), (30, y)], c.stroke_width(2)))
            .map_err(draw_error)?;
        area.draw(&Circle::new((17, y), 3, c.filled()))
            .map_err(draw_error)?;
        let name = fit_text(&s.name, LEGEND_PX as f32, width.saturating_sub(44));
        let style = (FAMILY, LEGEND_PX)
            .into_font()
            .color(&BLACK)
            .pos(Pos::new(HPos::Left, VPos::Center));
        area.draw(&Text::new(name, (38, y), style))
            .map_err(draw_error)?;
    }
    Ok(())
}

pub(crate) fn min_max(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn panel(title: &str) -> Panel {
        Panel {
            title: title.into(),
            x_label: "epoch".into(),
            y_label: "mean L1 (px)".into(),
            series: vec![
                Series {
                    name: "vanishing point".into(),
                    points: vec![(1.0, 30.0), (2.0, 12.0), (3.0, 8.0)],
                },
                Series {
                    name: "left intercept".into(),
                    points: vec![(1.0, 20.0), (2.0, 15.0), (3.0, 5.0)],
                },
            ],
            log_y: false,
        }
    }

    /// Pixels in rows `rows` that differ between `a` and `b`.
    fn differing(a: &RgbImage, b: &RgbImage, rows: std::ops::Range<u32>) -> usize {
        rows.flat_map(|y| (0..a.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| a.get_pixel(x, y) != b.get_pixel(x, y))
            .count()
    }

    #[test]
    fn the_title_is_drawn() -> Result<(), crate::PlotError> {
        let with = render_line_panels(&[panel("Validation mean L1 per keypoint")])?;
        let other = render_line_panels(&[panel("Something else entirely")])?;
        let without = render_line_panels(&[panel("")])?;
        assert_eq!(with.dimensions(), (LINE_WIDTH, LINE_PANEL_HEIGHT));
        assert!(differing(&with, &other, 0..34) > 100, "titles look alike");
        assert!(differing(&with, &without, 0..34) > 100, "no title drawn");
        let dark = (0..34)
            .flat_map(|y| (0..with.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| with.get_pixel(x, y).0[0] < 100)
            .count();
        assert!(dark > 100, "title pixels are not dark ({dark})");
        Ok(())
    }

    #[test]
    fn axis_names_and_legend_are_drawn() -> Result<(), crate::PlotError> {
        let base = render_line_panels(&[panel("t")])?;
        let mut renamed = panel("t");
        renamed.x_label = "step".into();
        let renamed_x = render_line_panels(&[renamed])?;
        // The x axis name sits in the bottom strip of the panel.
        let h = LINE_PANEL_HEIGHT;
        assert!(
            differing(&base, &renamed_x, h - 30..h) > 30,
            "x axis name not drawn"
        );
        let mut renamed = panel("t");
        renamed.series[0].name = "VP".into();
        let renamed_legend = render_line_panels(&[renamed])?;
        let right = LINE_WIDTH - legend_width(&[panel("t")]);
        let legend_diff = (0..h)
            .flat_map(|y| (right..LINE_WIDTH).map(move |x| (x, y)))
            .filter(|&(x, y)| base.get_pixel(x, y) != renamed_legend.get_pixel(x, y))
            .count();
        assert!(legend_diff > 30, "legend names not drawn");
        Ok(())
    }

    #[test]
    fn curves_use_the_palette_and_log_y_works() -> Result<(), crate::PlotError> {
        let mut loss = panel("Training loss per epoch");
        loss.log_y = true;
        loss.series = vec![Series {
            name: "train loss".into(),
            points: vec![
                (1.0, 1.0),
                (2.0, 0.1),
                (3.0, 0.01),
                (4.0, 0.0),
                (5.0, f64::NAN),
            ],
        }];
        let img = render_line_panels(&[loss, panel("b")])?;
        assert_eq!(img.dimensions(), (LINE_WIDTH, 2 * LINE_PANEL_HEIGHT));
        let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
        assert!(has(crate::PALETTE[0]) && has(crate::PALETTE[1]));
        Ok(())
    }

    #[test]
    fn bad_input_is_an_error_or_skipped() -> Result<(), crate::PlotError> {
        assert!(matches!(
            render_line_panels(&[]),
            Err(crate::PlotError::NoPanels)
        ));
        let many = vec![panel("x"); crate::MAX_PANELS + 1];
        assert!(matches!(
            render_line_panels(&many),
            Err(crate::PlotError::TooManyPanels { .. })
        ));
        let mut odd = panel("only bad points");
        odd.series[0].points = vec![(f64::NAN, 1.0), (1.0, f64::INFINITY)];
        odd.series[1].points = vec![];
        let mut constant = panel("constant");
        constant.series = vec![Series {
            name: "c".into(),
            points: vec![(2.0, 7.0), (2.0, 7.0)],
        }];
        let mut log_nothing = panel("log, nothing positive");
        log_nothing.log_y = true;
        log_nothing.series[0].points = vec![(1.0, 0.0), (2.0, -1.0)];
        let img = render_line_panels(&[odd, constant, log_nothing])?;
        assert_eq!(img.height(), 3 * LINE_PANEL_HEIGHT);
        Ok(())
    }

    #[test]
    fn writes_a_png() -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("p.png");
        line_panels(&path, &[panel("a"), panel("b")])?;
        let img = image::open(&path)?.to_rgb8();
        assert_eq!(img.dimensions(), (LINE_WIDTH, 2 * LINE_PANEL_HEIGHT));
        Ok(())
    }
}
