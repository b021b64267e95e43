//! Line charts as PNG with plotters' bitmap backend and an embedded font (ab_glyph: no
//! system freetype or fontconfig, so the portable wheel draws text anywhere).

use std::ops::Range;
use std::path::Path;
use std::sync::Once;

use ab_glyph::FontRef;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

use crate::stats::Point;
use crate::ReportError;

/// Every PNG of the report is this many pixels wide and high.
pub const PLOT_WIDTH: u32 = 900;
pub const PLOT_HEIGHT: u32 = 540;

/// DejaVu Sans (Bitstream Vera license, `assets/LICENSE-DejaVuSans.txt`).
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

fn register_fonts() -> Result<(), ReportError> {
    static ONCE: Once = Once::new();
    let mut ok = true;
    ONCE.call_once(|| {
        ok = [FontStyle::Normal, FontStyle::Bold].into_iter().all(|style| register_font(FAMILY, style, FONT).is_ok());
    });
    if ok {
        Ok(())
    } else {
        Err(ReportError::Plot { path: "(embedded font)".into(), message: "DejaVuSans.ttf did not load".into() })
    }
}

/// How one series is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Style {
    /// A line through the means, with a mean +- std band when several runs are aggregated.
    Line,
    /// Markers at the means, with mean +- std error bars when several runs are aggregated.
    Points,
    /// As `Points` with crosses (visible on top of coinciding points).
    Crosses,
}

#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub style: Style,
    /// Index into the palette: a series keeps its colour when another is missing.
    pub color: usize,
    pub points: Vec<Point>,
}

/// A chart: title, axis labels, optional fixed y range and its series.
#[derive(Debug, Clone)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn padded(lo: f64, hi: f64) -> Range<f64> {
    if !(lo.is_finite() && hi.is_finite()) {
        return 0.0..1.0;
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        let pad = (lo.abs() * 0.1).max(0.5);
        return (lo - pad)..(hi + pad);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad)..(hi + pad)
}

/// Compact tick labels: 1.5M, 20k, 0.25.
pub fn fmt_tick(v: f64) -> String {
    let a = v.abs();
    if a < 1e-9 {
        return "0".into(); // not "-0" for a rounding error below zero
    }
    let trim = |s: String| if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s };
    if a >= 1e6 {
        format!("{}M", trim(format!("{:.2}", v / 1e6)))
    } else if a >= 1e4 {
        format!("{}k", trim(format!("{:.1}", v / 1e3)))
    } else if a >= 100.0 || v == v.trunc() {
        format!("{v:.0}")
    } else {
        trim(format!("{v:.3}"))
    }
}

/// Height of the legend strip under the chart, pixels.
const LEGEND_HEIGHT: u32 = 40;

/// Draw `chart` into a PLOT_WIDTH x PLOT_HEIGHT PNG at `path`.
pub fn draw(path: &Path, chart: &Chart) -> Result<(), ReportError> {
    register_fonts()?;
    let err = |e: &dyn std::fmt::Display| ReportError::Plot { path: path.to_path_buf(), message: e.to_string() };
    let font = FontRef::try_from_slice(FONT).map_err(|e| err(&e))?;
    let backend = crate::text::Backend::new(BitMapBackend::new(path, (PLOT_WIDTH, PLOT_HEIGHT)), font);
    let root = backend.into_drawing_area();
    draw_on(&root, chart).map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

fn draw_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    chart: &Chart,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let (main, legend) = root.split_vertically(PLOT_HEIGHT - LEGEND_HEIGHT);
    let points = chart.series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in points {
        x0 = x0.min(p.x);
        x1 = x1.max(p.x);
        y0 = y0.min(p.mean - p.std);
        y1 = y1.max(p.mean + p.std);
    }
    let xr = padded(x0, x1);
    let yr = match chart.y_range {
        Some((lo, hi)) => padded(lo.min(y0), hi.max(y1)),
        None => padded(y0, y1),
    };
    let mut ctx = ChartBuilder::on(&main)
        .caption(&chart.title, (FAMILY, 24))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d(xr, yr)?;
    ctx.configure_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .x_label_formatter(&|v| fmt_tick(*v))
        .y_label_formatter(&|v| fmt_tick(*v))
        .label_style((FAMILY, 15))
        .axis_desc_style((FAMILY, 17))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    for s in &chart.series {
        let color = COLORS[s.color % COLORS.len()];
        let aggregated = s.points.iter().any(|p| p.n > 1);
        match s.style {
            Style::Line => {
                if aggregated && s.points.len() > 1 {
                    let mut band: Vec<(f64, f64)> = s.points.iter().map(|p| (p.x, p.mean + p.std)).collect();
                    band.extend(s.points.iter().rev().map(|p| (p.x, p.mean - p.std)));
                    ctx.draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))?;
                }
                ctx.draw_series(LineSeries::new(s.points.iter().map(|p| (p.x, p.mean)), color.stroke_width(2)))?;
                if let [p] = s.points.as_slice() {
                    // One point: no line to draw; a marker, and its error bar.
                    if aggregated {
                        ctx.draw_series(std::iter::once(PathElement::new(
                            vec![(p.x, p.mean - p.std), (p.x, p.mean + p.std)],
                            color.stroke_width(2),
                        )))?;
                    }
                    ctx.draw_series(std::iter::once(Circle::new((p.x, p.mean), 3, color.filled())))?;
                }
            }
            Style::Points | Style::Crosses => {
                if aggregated {
                    ctx.draw_series(s.points.iter().map(|p| {
                        PathElement::new(vec![(p.x, p.mean - p.std), (p.x, p.mean + p.std)], color.stroke_width(2))
                    }))?;
                }
                if s.style == Style::Points {
                    ctx.draw_series(s.points.iter().map(|p| Circle::new((p.x, p.mean), 5, color.filled())))?;
                } else {
                    ctx.draw_series(s.points.iter().map(|p| Cross::new((p.x, p.mean), 6, color.stroke_width(2))))?;
                }
            }
        }
    }
    draw_legend(&legend, &chart.series)
}

/// One row of entries (sample, label) centred in the strip under the chart.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    series: &[Series],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let style = TextStyle::from((FAMILY, 15).into_font()).color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
    let (sample, gap, spacing) = (24, 6, 28);
    let widths: Vec<i32> = series
        .iter()
        .map(|s| area.estimate_text_size(&s.label, &style).map(|(w, _)| w as i32))
        .collect::<Result<_, _>>()?;
    let total: i32 = widths.iter().map(|w| sample + gap + w).sum::<i32>() + spacing * (series.len() as i32 - 1).max(0);
    let (width, height) = area.dim_in_pixel();
    let y = height as i32 / 2;
    let mut x = ((width as i32 - total) / 2).max(4);
    for (s, w) in series.iter().zip(&widths) {
        let color = COLORS[s.color % COLORS.len()];
        match s.style {
            Style::Line => area.draw(&PathElement::new(vec![(x, y), (x + sample, y)], color.stroke_width(3)))?,
            Style::Points => area.draw(&Circle::new((x + sample / 2, y), 5, color.filled()))?,
            Style::Crosses => area.draw(&Cross::new((x + sample / 2, y), 6, color.stroke_width(2)))?,
        }
        area.draw(&Text::new(s.label.clone(), (x + sample + gap, y), style.clone()))?;
        x += sample + gap + w + spacing;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_are_compact() {
        assert_eq!(fmt_tick(1_500_000.0), "1.5M");
        assert_eq!(fmt_tick(20_000.0), "20k");
        assert_eq!(fmt_tick(128.0), "128");
        assert_eq!(fmt_tick(0.25), "0.25");
        assert_eq!(fmt_tick(0.0), "0");
        assert_eq!(fmt_tick(-2.7e-17), "0");
        assert_eq!(fmt_tick(-0.2), "-0.2");
    }
}
