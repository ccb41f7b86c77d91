//! Curves of runs against step, one panel a metric, in a grid of up to two columns, with one
//! legend for the runs above it (a run has one colour in every panel). Panels whose values are
//! all positive may take a log scale. Written as PNG.

use std::path::Path;

use crate::canvas::{Canvas, Color, GLYPH};
use crate::{RenderError, SERIES_COLORS, encode_png};

/// One run's points (step, value) of a metric; non-finite values leave a gap.
#[derive(Clone, Debug)]
pub struct Series {
    pub run: usize,
    pub points: Vec<(f64, f64)>,
}

#[derive(Clone, Debug)]
pub struct Panel {
    /// The metric's name and unit, e.g. `val/min_ade (m)`.
    pub title: String,
    /// Asked for; taken only where every value is positive.
    pub log_y: bool,
    pub series: Vec<Series>,
}

/// Where a panel's data went: its plot area in pixels and the value ranges at its edges.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub left: f64,
    pub top: f64,
    pub right: f64,
    pub bottom: f64,
    pub steps: (f64, f64),
    pub values: (f64, f64),
    pub log_y: bool,
}

impl Frame {
    /// The pixel of a (step, value) point.
    pub fn to_pixel(&self, step: f64, value: f64) -> (f64, f64) {
        let fx = (step - self.steps.0) / (self.steps.1 - self.steps.0);
        let (v, lo, hi) = if self.log_y {
            (value.log10(), self.values.0.log10(), self.values.1.log10())
        } else {
            (value, self.values.0, self.values.1)
        };
        (self.left + fx * (self.right - self.left), self.bottom - (v - lo) / (hi - lo) * (self.bottom - self.top))
    }
}

/// The picture's size and each panel's frame, in the order of the panels.
#[derive(Clone, Debug)]
pub struct Chart {
    pub width: u32,
    pub height: u32,
    pub frames: Vec<Frame>,
}

/// The colour of run `run` in the legend and every panel.
pub fn run_color(run: usize) -> Color {
    SERIES_COLORS[run % SERIES_COLORS.len()]
}

const PANEL_WIDTH: u32 = 640;
const PANEL_HEIGHT: u32 = 400;
const LEGEND_HEIGHT: u32 = 40;
/// Room inside a panel for the title, the tick labels and the step axis's label.
const MARGIN_LEFT: f64 = 96.0;
const MARGIN_RIGHT: f64 = 24.0;
const MARGIN_TOP: f64 = 36.0;
const MARGIN_BOTTOM: f64 = 56.0;
const ZOOM: i64 = 2;
/// Series of at most this many points get a marker at each.
const MARKED_POINTS: usize = 64;
const TEXT: Color = [30, 30, 30];
const GRID: Color = [225, 225, 225];
const AXIS: Color = [120, 120, 120];
const BACKGROUND: Color = [255, 255, 255];

/// Writes the runs' curves (`runs` are the legend's names) as an 8-bit RGB PNG.
pub fn write_plot_png(runs: &[String], panels: &[Panel], x_label: &str, path: &Path) -> Result<Chart, RenderError> {
    let (canvas, chart) = draw(runs, panels, x_label);
    encode_png(&canvas, path)?;
    Ok(chart)
}

fn draw(runs: &[String], panels: &[Panel], x_label: &str) -> (Canvas, Chart) {
    // One step axis for every panel, from 0, so that panels line up.
    let last = panels.iter().flat_map(|p| &p.series).flat_map(|s| &s.points).map(|p| p.0).filter(|s| s.is_finite());
    let steps = (0.0, last.fold(1.0, f64::max));
    let columns = panels.len().clamp(1, 2) as u32;
    let rows = panels.len().div_ceil(2).max(1) as u32;
    let (width, height) = (columns * PANEL_WIDTH, LEGEND_HEIGHT + rows * PANEL_HEIGHT);
    let mut canvas = Canvas::in_pixels(width, height, BACKGROUND);
    legend(&mut canvas, runs);
    let frames = panels
        .iter()
        .enumerate()
        .map(|(i, panel)| {
            let (column, row) = (i as u32 % columns, i as u32 / columns);
            let (x0, y0) = (f64::from(column * PANEL_WIDTH), f64::from(LEGEND_HEIGHT + row * PANEL_HEIGHT));
            draw_panel(&mut canvas, panel, steps, x_label, (x0, y0))
        })
        .collect();
    (canvas, Chart { width, height, frames })
}

fn legend(canvas: &mut Canvas, runs: &[String]) {
    let mut x = 16;
    for (i, name) in runs.iter().enumerate() {
        let y = i64::from(LEGEND_HEIGHT) / 2;
        canvas.fill_rect((x, y - 3), (x + 28, y + 3), run_color(i));
        canvas.text((x + 36, y - GLYPH * ZOOM / 2), name, TEXT, ZOOM);
        x += 36 + name.len() as i64 * GLYPH * ZOOM + 32;
    }
}

fn draw_panel(canvas: &mut Canvas, panel: &Panel, steps: (f64, f64), x_label: &str, (x0, y0): (f64, f64)) -> Frame {
    let finite = || panel.series.iter().flat_map(|s| &s.points).filter(|p| p.0.is_finite() && p.1.is_finite());
    let log_y = panel.log_y && finite().all(|p| p.1 > 0.0);
    let mut values = finite().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
    if !values.0.is_finite() {
        values = (0.0, 1.0);
    }
    values = if log_y { log_range(values) } else { linear_range(values) };
    let frame = Frame {
        left: x0 + MARGIN_LEFT,
        top: y0 + MARGIN_TOP,
        right: x0 + f64::from(PANEL_WIDTH) - MARGIN_RIGHT,
        bottom: y0 + f64::from(PANEL_HEIGHT) - MARGIN_BOTTOM,
        steps,
        values,
        log_y,
    };
    let px = |v: f64| v.round() as i64;
    let scale = if log_y { " (log scale)" } else { "" };
    let title = format!("{}{scale}", panel.title);
    // A title too long for the panel at the usual size is drawn at half of it.
    let room = (f64::from(PANEL_WIDTH) - 24.0) as i64;
    let zoom = if title.len() as i64 * GLYPH * ZOOM <= room { ZOOM } else { 1 };
    canvas.text((px(x0 + 12.0), px(y0 + 10.0)), &title, TEXT, zoom);

    let value_ticks = if log_y { log_ticks(values) } else { linear_ticks(values) };
    for v in value_ticks {
        let y = px(frame.to_pixel(steps.0, v).1);
        canvas.fill_rect((px(frame.left), y), (px(frame.right), y + 1), GRID);
        let label = tick_label(v);
        let at = px(frame.left) - 8 - label.len() as i64 * GLYPH * ZOOM;
        canvas.text((at, y - GLYPH * ZOOM / 2), &label, TEXT, ZOOM);
    }
    for s in linear_ticks(steps) {
        let x = px(frame.to_pixel(s, values.0).0);
        canvas.fill_rect((x, px(frame.top)), (x + 1, px(frame.bottom)), GRID);
        let label = tick_label(s);
        canvas.text((x - label.len() as i64 * GLYPH * ZOOM / 2, px(frame.bottom) + 8), &label, TEXT, ZOOM);
    }
    let x_label_at = px((frame.left + frame.right) / 2.0) - x_label.len() as i64 * GLYPH * ZOOM / 2;
    canvas.text((x_label_at, px(frame.bottom) + 30), x_label, TEXT, ZOOM);
    canvas.fill_rect((px(frame.left), px(frame.top)), (px(frame.left) + 1, px(frame.bottom) + 1), AXIS);
    canvas.fill_rect((px(frame.left), px(frame.bottom)), (px(frame.right) + 1, px(frame.bottom) + 1), AXIS);

    for series in &panel.series {
        let color = run_color(series.run);
        // Few points (validations) are marked, so that a reader sees where they are.
        let marked = series.points.len() <= MARKED_POINTS;
        for piece in series.points.split(|p| !(p.0.is_finite() && p.1.is_finite())) {
            let pixels: Vec<[f64; 2]> = thin(piece, &frame).into_iter().map(|(x, y)| [x, y]).collect();
            canvas.polyline(&pixels, 2.0, color, 1.0);
            if marked || pixels.len() == 1 {
                for p in &pixels {
                    canvas.polyline(&[*p, [p[0] + 0.1, p[1]]], 7.0, color, 1.0);
                }
            }
        }
    }
    frame
}

/// The pixels of a series' points; where many points fall in one pixel column (long runs), the
/// column's lowest and highest, so the curve keeps its spread without a line per point.
fn thin(points: &[(f64, f64)], frame: &Frame) -> Vec<(f64, f64)> {
    let pixels: Vec<(f64, f64)> = points.iter().map(|&(s, v)| frame.to_pixel(s, v)).collect();
    if pixels.len() <= 2 * (frame.right - frame.left) as usize {
        return pixels;
    }
    let mut thinned: Vec<(f64, f64)> = Vec::new();
    for column in pixels.chunk_by(|a, b| a.0.floor() == b.0.floor()) {
        let x = column[0].0.floor() + 0.5;
        let (lo, hi) = column.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
        thinned.extend([(x, lo), (x, hi)]);
    }
    thinned
}

/// A range a little wider than the values', never empty.
fn linear_range((lo, hi): (f64, f64)) -> (f64, f64) {
    let span = if hi > lo { hi - lo } else { lo.abs().max(1.0) };
    (lo - 0.05 * span, hi + 0.05 * span)
}

/// Whole decades around positive values.
fn log_range((lo, hi): (f64, f64)) -> (f64, f64) {
    let (a, b) = (lo.log10().floor(), hi.log10().ceil());
    (10f64.powf(a), 10f64.powf(if b > a { b } else { a + 1.0 }))
}

/// About five round ticks (1, 2 or 5 times a power of ten apart) inside the range.
fn linear_ticks((lo, hi): (f64, f64)) -> Vec<f64> {
    let rough = (hi - lo) / 5.0;
    let power = 10f64.powf(rough.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * power).find(|s| *s >= rough).unwrap_or(10.0 * power);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// Every decade of the range, with 2 and 5 between when it spans two decades or fewer.
fn log_ticks((lo, hi): (f64, f64)) -> Vec<f64> {
    let (a, b) = (lo.log10().round() as i32, hi.log10().round() as i32);
    let between: &[f64] = if b - a <= 2 { &[1.0, 2.0, 5.0] } else { &[1.0] };
    (a..=b)
        .flat_map(|e| between.iter().map(move |m| m * 10f64.powi(e)))
        .filter(|v| *v >= lo * 0.999 && *v <= hi * 1.001)
        .collect()
}

/// A short label: `1e-4`, `1e-3`, `0.25`, `1500`, `2e5`.
fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let magnitude = v.abs();
    if !(1e-2..1e5).contains(&magnitude) {
        let exponent = magnitude.log10().floor() as i32;
        let mantissa = v / 10f64.powi(exponent);
        let mantissa = format!("{mantissa:.1}");
        let mantissa = mantissa.trim_end_matches('0').trim_end_matches('.');
        return format!("{mantissa}e{exponent}");
    }
    let text = format!("{v:.3}");
    text.trim_end_matches('0').trim_end_matches('.').to_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixel(canvas: &Canvas, (x, y): (f64, f64)) -> Color {
        let i = ((y.floor() as u32 * canvas.width() + x.floor() as u32) * 3) as usize;
        canvas.pixels()[i..i + 3].try_into().unwrap()
    }

    #[test]
    fn each_point_is_drawn_in_its_runs_colour_where_its_frame_puts_it() {
        let a = Series { run: 0, points: (1..=50).map(|s| (f64::from(s), 100.0 / f64::from(s))).collect() };
        let b = Series { run: 1, points: (1..=50).map(|s| (f64::from(s), 200.0 / f64::from(s))).collect() };
        let panels = [
            Panel { title: "train/loss".into(), log_y: true, series: vec![a.clone(), b.clone()] },
            Panel {
                title: "val/min_ade (m)".into(),
                log_y: false,
                series: vec![Series { run: 1, points: vec![(10.0, 3.0), (20.0, 2.0), (30.0, 1.5)] }],
            },
            Panel {
                title: "train/nll_joint".into(),
                log_y: true,
                series: vec![Series { run: 0, points: vec![(1.0, 2.0), (2.0, -1.0)] }],
            },
        ];
        let (canvas, chart) = draw(&["calm".into(), "stopped".into()], &panels, "optimizer step");
        assert_eq!((chart.width, chart.height), (2 * PANEL_WIDTH, LEGEND_HEIGHT + 2 * PANEL_HEIGHT));
        let [loss, ade, nll] = &chart.frames[..] else { panic!() };
        assert!(loss.log_y && !ade.log_y);
        assert!(!nll.log_y, "a negative value keeps the scale linear");
        assert_eq!(loss.values, (1.0, 1000.0), "whole decades around 2 to 200");
        // Points where the curves do not cross: each in its run's colour.
        for s in [2.0, 10.0, 25.0, 49.0] {
            assert_eq!(pixel(&canvas, loss.to_pixel(s, 100.0 / s)), run_color(0), "run 0 at step {s}");
            assert_eq!(pixel(&canvas, loss.to_pixel(s, 200.0 / s)), run_color(1), "run 1 at step {s}");
        }
        for (s, v) in [(10.0, 3.0), (15.0, 2.5), (30.0, 1.5)] {
            assert_eq!(pixel(&canvas, ade.to_pixel(s, v)), run_color(1), "({s}, {v})");
        }
        // Above the curves, nothing but the background or a grid line.
        let above = loss.to_pixel(25.0, 500.0);
        assert!([BACKGROUND, GRID].contains(&pixel(&canvas, above)));
    }

    #[test]
    fn a_long_series_is_thinned_to_its_spread_per_pixel_column() {
        let frame = Frame {
            left: 0.0,
            top: 0.0,
            right: 100.0,
            bottom: 100.0,
            steps: (0.0, 10_000.0),
            values: (0.0, 1.0),
            log_y: false,
        };
        let points: Vec<(f64, f64)> = (0..10_000).map(|s| (f64::from(s), f64::from(s % 2))).collect();
        let thinned = thin(&points, &frame);
        assert_eq!(thinned.len(), 200);
        // Each column from the top (value 1) to the bottom (value 0).
        assert!(thinned.chunks(2).all(|c| c[0].1 == 0.0 && c[1].1 == 100.0));
    }

    #[test]
    fn ticks_are_round_and_labels_short() {
        assert_eq!(linear_ticks((0.0, 96.0)), [0.0, 20.0, 40.0, 60.0, 80.0]);
        assert_eq!(log_ticks((1.0, 100.0)), [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]);
        assert_eq!(log_ticks((1e-3, 1e3)), [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0]);
        let labels: Vec<String> = [0.0, 1e-4, 0.001, 0.25, 1500.0, 2e5, -3.5].map(tick_label).into();
        assert_eq!(labels, ["0", "1e-4", "1e-3", "0.25", "1500", "2e5", "-3.5"]);
    }
}
