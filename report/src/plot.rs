//! PNG plots with plotters: line charts with confidence bands, and bar charts.
//!
//! The font is embedded (DejaVu Sans, see `assets/DejaVuSans-LICENSE.txt`), so that
//! plots render on a machine without any font library installed.

use super::{Error, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is ours and known to parse; a failure would show as missing text only.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// One line of a chart, with an optional band (e.g. a 95% confidence interval).
#[derive(Debug, Clone)]
pub struct Series {
    /// The legend entry; empty for none.
    pub label: String,
    /// (x, y) points in increasing x.
    pub points: Vec<(f64, f64)>,
    /// (x, low, high) of the band around the line.
    pub band: Vec<(f64, f64, f64)>,
    /// Line width in pixels.
    pub width: u32,
    /// Colour index into the palette; `None` for grey.
    pub colour: Option<usize>,
}

impl Series {
    /// A line of `points` in palette colour `colour`.
    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>, colour: usize) -> Self {
        Series {
            label: label.into(),
            points,
            band: Vec::new(),
            width: 2,
            colour: Some(colour),
        }
    }
}

impl Series {
    /// A thin unlabelled line: one context among many; `None` draws it grey.
    pub fn thin(points: Vec<(f64, f64)>, colour: Option<usize>) -> Self {
        Series {
            label: String::new(),
            points,
            band: Vec::new(),
            width: 1,
            colour,
        }
    }
}

fn colour(index: Option<usize>) -> RGBColor {
    const PALETTE: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    match index {
        Some(i) => PALETTE[i % PALETTE.len()],
        None => RGBColor(170, 170, 170),
    }
}

fn plot_err(path: &Path) -> impl Fn(String) -> Error + '_ {
    move |message| Error::Plot {
        path: path.to_path_buf(),
        message,
    }
}

/// The y range of the series and bands, padded by 5%.
fn y_range(series: &[Series]) -> (f64, f64) {
    let ys = series.iter().flat_map(|s| {
        s.points
            .iter()
            .map(|p| p.1)
            .chain(s.band.iter().flat_map(|b| [b.1, b.2]))
    });
    let (lo, hi) = ys
        .filter(|y| y.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| {
            (lo.min(y), hi.max(y))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    // A flat series (a lag of 0 throughout) gets a visible range around its value.
    let pad = ((hi - lo) * 0.05).max(1e-9).max(if hi - lo < 1e-9 {
        0.5 + hi.abs() * 0.05
    } else {
        0.0
    });
    (lo - pad, hi + pad)
}

/// Legend rows below the charts: entries per row, and the height of one row.
const LEGEND_PER_ROW: usize = 4;
const LEGEND_ROW: u32 = 22;

/// Panels side by side, each a line chart of its series over the same x axis, with its
/// legend below the chart (where it covers no curve end or band). An x axis of whole
/// numbers (meta-steps) is labelled with whole numbers.
pub fn line_panels(
    path: &Path,
    panels: &[(String, Vec<Series>)],
    x_desc: &str,
    y_desc: &str,
) -> Result<()> {
    register_font();
    let err = plot_err(path);
    let rows = |series: &[Series]| {
        series
            .iter()
            .filter(|s| !s.label.is_empty())
            .count()
            .div_ceil(LEGEND_PER_ROW) as u32
    };
    let legend_rows = panels.iter().map(|(_, s)| rows(s)).max().unwrap_or(0);
    let legend_h = if legend_rows == 0 {
        0
    } else {
        legend_rows * LEGEND_ROW + 12
    };
    let width = 640 * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, 480 + legend_h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for ((title, series), area) in panels.iter().zip(&areas) {
        let (chart_area, legend_area) = area.split_vertically(480);
        draw_panel(&chart_area, title, series, (x_desc, y_desc)).map_err(&err)?;
        draw_legend(&legend_area, series).map_err(&err)?;
    }
    root.present().map_err(|e| err(e.to_string()))
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// One chart: bands first, then the lines over them.
fn draw_panel(
    area: &Area,
    title: &str,
    series: &[Series],
    (x_desc, y_desc): (&str, &str),
) -> std::result::Result<(), String> {
    let xs = || series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let x_max = xs().fold(1.0f64, f64::max);
    // Meta-steps start at 0 or 1: from 0. Other axes (log10 tuples) from their first point.
    let x_min = xs().fold(f64::INFINITY, f64::min);
    let x_min = if (0.0..=1.0).contains(&x_min) || !x_min.is_finite() {
        0.0
    } else {
        x_min
    };
    let whole = xs().all(|x| x.fract() == 0.0);
    let (y0, y1) = y_range(series);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x_min..x_max, y0..y1)
        .map_err(|e| e.to_string())?;
    let x_label = |x: &f64| {
        if whole {
            format!("{x:.0}")
        } else {
            format!("{x}")
        }
    };
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        // At most one label per whole number on a meta-step axis.
        .x_labels(if whole {
            (x_max as usize + 1).min(11)
        } else {
            11
        })
        .x_label_formatter(&x_label)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| e.to_string())?;
    for s in series.iter().filter(|s| !s.band.is_empty()) {
        let c = colour(s.colour);
        let mut outline: Vec<(f64, f64)> = s.band.iter().map(|b| (b.0, b.2)).collect();
        outline.extend(s.band.iter().rev().map(|b| (b.0, b.1)));
        chart
            .draw_series(std::iter::once(Polygon::new(outline, c.mix(0.18).filled())))
            .map_err(|e| e.to_string())?;
    }
    for s in series {
        let c = colour(s.colour);
        chart
            .draw_series(LineSeries::new(
                s.points.iter().copied(),
                c.stroke_width(s.width),
            ))
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// The labelled series' entries, [`LEGEND_PER_ROW`] a row, under the chart.
fn draw_legend(area: &Area, series: &[Series]) -> std::result::Result<(), String> {
    let (w, _) = area.dim_in_pixel();
    let cell = (w as i32 - 80) / LEGEND_PER_ROW as i32;
    let labelled = series.iter().filter(|s| !s.label.is_empty());
    for (k, s) in labelled.enumerate() {
        let (row, col) = ((k / LEGEND_PER_ROW) as i32, (k % LEGEND_PER_ROW) as i32);
        let (x, y) = (
            72 + col * cell,
            6 + row * LEGEND_ROW as i32 + LEGEND_ROW as i32 / 2,
        );
        let c = colour(s.colour);
        area.draw(&PathElement::new(
            vec![(x, y), (x + 22, y)],
            c.stroke_width(3),
        ))
        .map_err(|e| e.to_string())?;
        let text = Text::new(s.label.clone(), (x + 28, y - 8), ("sans-serif", 14));
        area.draw(&text).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// A bar chart of `values` named by `labels`.
pub fn bars(
    path: &Path,
    title: &str,
    labels: &[String],
    values: &[f64],
    y_desc: &str,
) -> Result<()> {
    register_font();
    let err = plot_err(path);
    let width = (60 * labels.len() as u32 + 160).max(640);
    let root = BitMapBackend::new(path, (width, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let top = values.iter().copied().fold(0.0f64, f64::max).max(1e-9) * 1.08;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(60)
        .y_label_area_size(60)
        // A segmented range has a segment per value of `0..=end`: end at the last label.
        .build_cartesian_2d(
            (0..labels.len().saturating_sub(1)).into_segmented(),
            0.0..top,
        )
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(labels.len())
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(i) => labels.get(*i).cloned().unwrap_or_default(),
            _ => String::new(),
        })
        .y_desc(y_desc)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(
            Histogram::vertical(&chart)
                .style(colour(Some(0)).filled())
                .margin(6)
                .data(values.iter().enumerate().map(|(i, v)| (i, *v))),
        )
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))
}
