//! Before/after scatter panels: one point per case (for example a field's mean L1 before
//! adaptation against after), log-log axes, the y = x line and a dashed y = 1.1 x line, panels
//! side by side under one title with one legend.

use std::path::Path;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::axis::Axis;
use crate::canvas::Canvas;
use crate::font::{FAMILY, ensure_loaded};
use crate::lines::{AXIS_NAME_PX, LEGEND_PX, TICK_PX, TITLE_PX, min_max};
use crate::{check_panel_count, colour, draw_error, fit_text, text_width, write_png};

/// Width and height of each scatter panel, pixels (the figure adds a title strip above and a
/// legend column at the right).
pub const SCATTER_PANEL_SIZE: u32 = 420;

/// Height of the figure's title strip, pixels.
const TITLE_STRIP: u32 = 40;
/// Widest legend column, pixels.
const MAX_LEGEND_WIDTH: u32 = 280;
/// Marker radius, pixels.
const MARKER: i32 = 5;
/// Legend entry of the y = x line.
const SAME_LABEL: &str = "y = x (no change)";
/// Legend entry of the dashed line.
const WORSE_LABEL: &str = "y = 1.1 x (10 % worse)";
const LINE_GREY: RGBColor = RGBColor(90, 90, 90);

/// One named set of points (for example one field), drawn in one colour and marker in every
/// panel it appears in.
#[derive(Debug, Clone, PartialEq)]
pub struct ScatterSeries {
    /// The legend entry.
    pub name: String,
    /// `(before, after)` points; non-finite, non-positive ones and those beyond 1e100 or below
    /// 1e-100 are skipped (log axes).
    pub points: Vec<(f64, f64)>,
}

/// One panel (for example one keypoint).
#[derive(Debug, Clone, PartialEq)]
pub struct ScatterPanel {
    /// Drawn above the panel.
    pub caption: String,
    /// The x axis's name, with its unit (for example `mean L1 before adaptation (px)`).
    pub x_label: String,
    /// The y axis's name, with its unit (for example `after (px)`).
    pub y_label: String,
    /// The point sets.
    pub series: Vec<ScatterSeries>,
}

/// Draw `panels` side by side under `title` and write the PNG to `path` atomically: log-log
/// axes (one range for x and y per panel, so the diagonal is the diagonal), the y = x line,
/// a dashed y = 1.1 x line ("10 % worse"), and one colour and marker per series name, the same
/// in every panel, listed in a legend at the right. The image is
/// `panels.len() * SCATTER_PANEL_SIZE` plus the legend's width wide and
/// `SCATTER_PANEL_SIZE + 40` high. A panel without a drawable point shows "no data".
///
/// # Errors
/// [`crate::PlotError::NoPanels`] / [`crate::PlotError::TooManyPanels`] for 0 or more than
/// [`crate::MAX_PANELS`] panels; a drawing, font or write error.
pub fn before_after_panels(
    path: &Path,
    title: &str,
    panels: &[ScatterPanel],
) -> Result<(), crate::PlotError> {
    let image = render_before_after(title, panels)?;
    write_png(path, &image)
}

/// Draw `panels` like [`before_after_panels`], into memory.
///
/// # Errors
/// As [`before_after_panels`], less the write.
pub fn render_before_after(
    title: &str,
    panels: &[ScatterPanel],
) -> Result<RgbImage, crate::PlotError> {
    check_panel_count(panels.len())?;
    ensure_loaded()?;
    let names = series_names(panels);
    let legend_width = names
        .iter()
        .map(String::as_str)
        .chain([SAME_LABEL, WORSE_LABEL])
        .map(|n| text_width(LEGEND_PX as f32, n))
        .max()
        .unwrap_or(0)
        .saturating_add(56)
        .min(MAX_LEGEND_WIDTH);
    let plots_width = SCATTER_PANEL_SIZE * panels.len() as u32;
    let width = plots_width + legend_width;
    let height = SCATTER_PANEL_SIZE + TITLE_STRIP;
    let mut image = RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    {
        let root = Canvas::new(&mut image, (width, height)).into_drawing_area();
        let title = fit_text(title, TITLE_PX as f32 + 2.0, width.saturating_sub(20));
        let style = (FAMILY, TITLE_PX + 2)
            .into_font()
            .style(FontStyle::Bold)
            .color(&BLACK)
            .pos(Pos::new(HPos::Center, VPos::Center));
        root.draw(&Text::new(
            title,
            (width as i32 / 2, TITLE_STRIP as i32 / 2),
            style,
        ))
        .map_err(draw_error)?;
        let (_, body) = root.split_vertically(TITLE_STRIP);
        let (plots, legend) = body.split_horizontally(plots_width);
        let areas = plots.split_evenly((1, panels.len()));
        let mut plot_top = 0;
        for (area, panel) in areas.iter().zip(panels) {
            plot_top = draw_panel(area, panel, &names)?;
        }
        draw_legend(&legend, plot_top, &names)?;
        root.present().map_err(draw_error)?;
    }
    Ok(image)
}

/// Series names over all panels, in order of first appearance (a name's index picks its
/// colour and marker).
fn series_names(panels: &[ScatterPanel]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for s in panels.iter().flat_map(|p| &p.series) {
        if !names.contains(&s.name) {
            names.push(s.name.clone());
        }
    }
    names
}

/// Positive and within `[1e-100, 1e100]` (a log axis can show it).
fn usable_value(v: f64) -> bool {
    (1e-100..=1e100).contains(&v)
}

/// Draw one panel; returns the top of its plotting area relative to `area`.
fn draw_panel(
    area: &DrawingArea<Canvas<'_>, Shift>,
    panel: &ScatterPanel,
    names: &[String],
) -> Result<i32, crate::PlotError> {
    let usable: Vec<Vec<(f64, f64)>> = panel
        .series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .copied()
                .filter(|&(x, y)| usable_value(x) && usable_value(y))
                .collect()
        })
        .collect();
    let values = usable.iter().flatten().flat_map(|&(x, y)| [x, y]);
    let (lo, hi) = min_max(values);
    let empty = !(lo.is_finite() && hi.is_finite());
    let axis = if empty {
        Axis::log(1.0, 10.0, 0.0)
    } else {
        Axis::log(lo, hi, 0.08)
    };
    let (lo, hi) = axis.bounds();
    let tick_width = axis
        .labels()
        .iter()
        .map(|l| text_width(TICK_PX as f32, l))
        .max()
        .unwrap_or(0);
    let caption = fit_text(
        &panel.caption,
        TITLE_PX as f32,
        area.dim_in_pixel().0.saturating_sub(20),
    );
    let mut chart = ChartBuilder::on(area)
        .caption(
            caption,
            (FAMILY, TITLE_PX).into_font().style(FontStyle::Bold),
        )
        .margin_top(4)
        .margin_bottom(6)
        .margin_left(8)
        .margin_right(16)
        .x_label_area_size(TICK_PX + AXIS_NAME_PX + 22)
        .y_label_area_size(tick_width + AXIS_NAME_PX + 24)
        .build_cartesian_2d(axis.clone(), axis)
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
    chart
        .draw_series(LineSeries::new(
            [(lo, lo), (hi, hi)],
            LINE_GREY.stroke_width(1),
        ))
        .map_err(draw_error)?;
    chart
        .draw_series(DashedLineSeries::new(
            [(lo, 1.1 * lo), (hi / 1.1, hi)],
            6,
            4,
            LINE_GREY.stroke_width(1),
        ))
        .map_err(draw_error)?;
    for (series, points) in panel.series.iter().zip(&usable) {
        let index = names.iter().position(|n| *n == series.name).unwrap_or(0);
        for &p in points {
            let element = EmptyElement::at(p) + marker(index);
            chart.plotting_area().draw(&element).map_err(draw_error)?;
        }
    }
    let (x_range, y_range) = chart.plotting_area().get_pixel_range();
    let (area_x, area_y) = area.get_pixel_range();
    if empty {
        let style = (FAMILY, AXIS_NAME_PX)
            .into_font()
            .color(&RGBColor(110, 110, 110))
            .pos(Pos::new(HPos::Center, VPos::Center));
        let centre = (
            (x_range.start + x_range.end) / 2 - area_x.start,
            (y_range.start + y_range.end) / 2 - area_y.start,
        );
        area.draw(&Text::new("no data", centre, style))
            .map_err(draw_error)?;
    }
    Ok(y_range.start - area_y.start)
}

/// The marker of series `index` (shape by `index % 5`, colour by `index`), centred on (0, 0).
fn marker<DB: DrawingBackend>(index: usize) -> DynElement<'static, DB, (i32, i32)> {
    let c = colour(index);
    let fill = c.filled();
    let r = MARKER;
    match index % 5 {
        0 => Circle::new((0, 0), r, fill).into_dyn(),
        1 => Rectangle::new([(-r + 1, -r + 1), (r - 1, r - 1)], fill).into_dyn(),
        2 => Polygon::new(vec![(0, -r - 1), (r, r - 1), (-r, r - 1)], fill).into_dyn(),
        3 => Polygon::new(vec![(0, -r - 1), (r + 1, 0), (0, r + 1), (-r - 1, 0)], fill).into_dyn(),
        _ => Cross::new((0, 0), r, c.stroke_width(2)).into_dyn(),
    }
}

/// Legend: one marker and name per series, then the two reference lines.
fn draw_legend(
    area: &DrawingArea<Canvas<'_>, Shift>,
    top: i32,
    names: &[String],
) -> Result<(), crate::PlotError> {
    let (width, _) = area.dim_in_pixel();
    let row = LEGEND_PX as i32 + 10;
    let text_style = (FAMILY, LEGEND_PX)
        .into_font()
        .color(&BLACK)
        .pos(Pos::new(HPos::Left, VPos::Center));
    let mut y = top + 8 + row / 2;
    for (i, name) in names.iter().enumerate() {
        area.draw(&(EmptyElement::at((18, y)) + marker(i)))
            .map_err(draw_error)?;
        let name = fit_text(name, LEGEND_PX as f32, width.saturating_sub(46));
        area.draw(&Text::new(name, (36, y), text_style.clone()))
            .map_err(draw_error)?;
        y += row;
    }
    y += row / 2;
    area.draw(&PathElement::new(
        vec![(4, y), (32, y)],
        LINE_GREY.stroke_width(1),
    ))
    .map_err(draw_error)?;
    area.draw(&Text::new(SAME_LABEL, (36, y), text_style.clone()))
        .map_err(draw_error)?;
    y += row;
    area.draw(&DashedPathElement::new(
        vec![(4, y), (32, y)],
        6,
        4,
        LINE_GREY.stroke_width(1),
    ))
    .map_err(draw_error)?;
    area.draw(&Text::new(WORSE_LABEL, (36, y), text_style))
        .map_err(draw_error)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn panels() -> Vec<ScatterPanel> {
        ["vanishing point", "left intercept", "right intercept"]
            .iter()
            .enumerate()
            .map(|(k, keypoint)| ScatterPanel {
                caption: (*keypoint).to_string(),
                x_label: "mean L1 before adaptation (px)".into(),
                y_label: "after (px)".into(),
                series: ["late-green corn", "late-brown corn", "orchard"]
                    .iter()
                    .enumerate()
                    .map(|(f, field)| ScatterSeries {
                        name: (*field).to_string(),
                        points: vec![(
                            10.0 + 7.0 * f as f64 + k as f64,
                            5.0 + 3.0 * f as f64 + 2.0 * k as f64,
                        )],
                    })
                    .collect(),
            })
            .collect()
    }

    #[test]
    fn writes_a_png_of_the_expected_size() -> Result<(), Box<dyn std::error::Error>> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("before_after.png");
        before_after_panels(&path, "Mean L1 before and after adaptation", &panels())?;
        let img = image::open(&path)?.to_rgb8();
        assert_eq!(img.height(), SCATTER_PANEL_SIZE + TITLE_STRIP);
        assert!(img.width() > 3 * SCATTER_PANEL_SIZE);
        assert!(img.width() <= 3 * SCATTER_PANEL_SIZE + MAX_LEGEND_WIDTH);
        for i in 0..3 {
            assert!(
                img.pixels().any(|p| p.0 == crate::PALETTE[i]),
                "series {i} not drawn"
            );
        }
        Ok(())
    }

    #[test]
    fn the_title_and_captions_are_drawn() -> Result<(), crate::PlotError> {
        let a = render_before_after("Mean L1 before and after adaptation", &panels())?;
        let b = render_before_after("", &panels())?;
        let strip = (0..TITLE_STRIP)
            .flat_map(|y| (0..a.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| a.get_pixel(x, y) != b.get_pixel(x, y))
            .count();
        assert!(strip > 100, "title not drawn");
        let mut renamed = panels();
        renamed[0].caption = "VP".into();
        let c = render_before_after("", &renamed)?;
        let caption = (TITLE_STRIP..TITLE_STRIP + 30)
            .flat_map(|y| (0..SCATTER_PANEL_SIZE).map(move |x| (x, y)))
            .filter(|&(x, y)| b.get_pixel(x, y) != c.get_pixel(x, y))
            .count();
        assert!(caption > 50, "caption not drawn");
        Ok(())
    }

    #[test]
    fn bad_input_is_an_error_or_skipped() -> Result<(), crate::PlotError> {
        assert!(matches!(
            render_before_after("t", &[]),
            Err(crate::PlotError::NoPanels)
        ));
        let mut odd = panels();
        odd[0].series[0].points = vec![
            (f64::NAN, 1.0),
            (0.0, 3.0),
            (-1.0, 2.0),
            (4.0, f64::INFINITY),
        ];
        odd[1].series.clear();
        odd[2].series[1].points = vec![(5.0, 5.0), (5.0, 5.0)];
        let img = render_before_after("odd", &odd)?;
        assert_eq!(img.height(), SCATTER_PANEL_SIZE + TITLE_STRIP);
        let single = vec![ScatterPanel {
            caption: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            series: vec![ScatterSeries {
                name: String::new(),
                points: vec![(1e-300, 1e300)],
            }],
        }];
        render_before_after("", &single)?;
        Ok(())
    }

    #[test]
    fn one_name_keeps_one_colour_across_panels() {
        let mut p = panels();
        p[1].series.reverse();
        let names = series_names(&p);
        assert_eq!(names, ["late-green corn", "late-brown corn", "orchard"]);
    }
}
