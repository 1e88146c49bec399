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

/// One row of an interval chart: a label and, per series, an estimate to draw as a dot
/// with its 95% whiskers.
pub type IntervalRow = (String, Vec<crate::Estimate>);

/// Dots with 95% whiskers, one row per label and one colour per series (named by
/// `series`), beside a vertical line at zero: paired differences at a glance, where a
/// whisker that does not cross the line is a lead or a loss.
pub fn intervals(
    path: &Path,
    title: &str,
    series: &[String],
    rows: &[IntervalRow],
    x_desc: &str,
) -> Result<()> {
    register_font();
    let err = plot_err(path);
    let ends = rows.iter().flat_map(|(_, e)| e).flat_map(|e| {
        let half = if e.half.is_finite() { e.half } else { 0.0 };
        [e.mean - half, e.mean + half]
    });
    let (lo, hi) = ends
        .filter(|x| x.is_finite())
        .fold((0.0f64, 0.0f64), |(lo, hi), x| (lo.min(x), hi.max(x)));
    let pad = ((hi - lo) * 0.05).max(1e-9);
    let height = 40 * rows.len() as u32 + 60 + LEGEND_ROW * series.len() as u32 + 80;
    let root = BitMapBackend::new(path, (900, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (plot, legend) = root.split_vertically(height - LEGEND_ROW * series.len() as u32 - 12);
    let n = rows.len() as f64;
    let mut chart = ChartBuilder::on(&plot)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(130)
        .build_cartesian_2d((lo - pad)..(hi + pad), -0.5..(n - 0.5))
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .light_line_style(WHITE)
        .y_labels(rows.len())
        .y_label_formatter(&|y| {
            let i = y.round();
            if (y - i).abs() > 1e-6 || i < 0.0 {
                return String::new();
            }
            rows.get(rows.len().wrapping_sub(1 + i as usize))
                .map(|r| r.0.clone())
                .unwrap_or_default()
        })
        .x_desc(x_desc)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(0.0, -0.5), (0.0, n - 0.5)],
            BLACK.stroke_width(1),
        )))
        .map_err(|e| err(e.to_string()))?;
    let k = series.len().max(1) as f64;
    for (r, (_, estimates)) in rows.iter().enumerate() {
        let y0 = n - 1.0 - r as f64;
        for (s, e) in estimates
            .iter()
            .enumerate()
            .filter(|(_, e)| e.mean.is_finite())
        {
            let y = y0 + 0.3 - 0.6 * (s as f64 + 0.5) / k;
            let c = colour(Some(s));
            if e.half.is_finite() {
                let whisker =
                    PathElement::new(vec![(e.low(), y), (e.high(), y)], c.stroke_width(2));
                chart
                    .draw_series(std::iter::once(whisker))
                    .map_err(|e| err(e.to_string()))?;
            }
            let dot = Circle::new((e.mean, y), 5, c.filled());
            chart
                .draw_series(std::iter::once(dot))
                .map_err(|e| err(e.to_string()))?;
        }
    }
    dot_legend(&legend, series).map_err(&err)?;
    root.present().map_err(|e| err(e.to_string()))
}

/// One legend row per series below a chart: a dot in the series' colour and its name.
fn dot_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    series: &[String],
) -> std::result::Result<(), String> {
    for (s, name) in series.iter().enumerate() {
        let y = 6 + s as i32 * LEGEND_ROW as i32 + LEGEND_ROW as i32 / 2;
        area.draw(&Circle::new((150, y), 5, colour(Some(s)).filled()))
            .map_err(|e| e.to_string())?;
        let text = Text::new(name.clone(), (162, y - 8), ("sans-serif", 14));
        area.draw(&text).map_err(|e| e.to_string())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Estimate;

    /// Width and height from a PNG's IHDR chunk.
    fn png_size(bytes: &[u8]) -> (u32, u32) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let be = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
        (be(16), be(20))
    }

    #[test]
    fn an_interval_chart_has_a_row_per_label_and_takes_estimates_without_intervals() {
        let dir = std::env::temp_dir().join(format!("metastep-intervals-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = |mean, half| Estimate { mean, half };
        let rows: Vec<IntervalRow> = vec![
            ("a".into(), vec![e(0.5, 0.1), e(-1.0, 0.4)]),
            ("b".into(), vec![e(0.2, f64::NAN), e(f64::NAN, f64::NAN)]),
            ("c".into(), vec![e(-0.3, 0.2), e(0.0, 0.0)]),
        ];
        let series = ["first".to_string(), "second".to_string()];
        let path = dir.join("leads.png");
        intervals(&path, "leads", &series, &rows, "lead").unwrap();
        let (w, h) = png_size(&std::fs::read(&path).unwrap());
        assert_eq!(w, 900);
        assert_eq!(h, 40 * 3 + 60 + LEGEND_ROW * 2 + 80);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
