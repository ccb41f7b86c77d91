//! Pictures of a scene and its forecasts, like the paper's figures: lanes and road lines,
//! agents as boxes, their history, the modes of each focal agent shaded by score, the ground
//! truth, and the waypoints that cluster between agents highlighted; and (`plot`) runs' curves
//! side by side. Written as PNG.
//!
//! Invariant: a pure function of its inputs (no system fonts or libraries: text is an 8x8
//! bitmap font compiled in); a scene's canvas is square and its view fits the focal agents'
//! history, forecasts and ground truth.

mod canvas;
pub mod plot;

use std::path::Path;

use scenemotion_formats::{MapFeatureKind, ObjectType, RoadLineType, Scenario};

use canvas::{Canvas, Color};

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct RenderError {
    pub path: String,
    pub message: String,
}

/// One focal agent's forecast in the world frame: modes as (score, positions per step).
#[derive(Clone, Debug)]
pub struct Forecast {
    pub track_id: i64,
    pub modes: Vec<(f32, Vec<[f64; 2]>)>,
}

/// What to draw over the scenario.
pub struct Picture<'a> {
    pub scenario: &'a Scenario,
    pub forecasts: &'a [Forecast],
    /// Waypoints shared with another agent's in a cluster, to highlight.
    pub clustered: &'a [[f64; 2]],
    /// Pixels per side.
    pub size: u32,
}

const BACKGROUND: Color = [250, 250, 248];
/// Focal agents' colours in scenes, and runs' in plots.
const SERIES_COLORS: [Color; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];

fn type_color(t: ObjectType) -> Color {
    match t {
        ObjectType::Vehicle => [90, 110, 160],
        ObjectType::Pedestrian => [200, 120, 40],
        ObjectType::Cyclist => [60, 150, 80],
        _ => [130, 130, 130],
    }
}

/// The world square the picture shows: the focal agents' paths with a margin.
fn view(p: &Picture<'_>) -> (f64, f64, f64) {
    let s = p.scenario;
    let now = s.current_time_index;
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for f in p.forecasts {
        for (_, positions) in &f.modes {
            for q in positions {
                xs.push(q[0]);
                ys.push(q[1]);
            }
        }
        if let Some(track) = s.tracks.iter().find(|t| t.id == f.track_id) {
            for st in track.states.iter().filter(|st| st.valid) {
                xs.push(st.center_x);
                ys.push(st.center_y);
            }
        }
    }
    if xs.is_empty() {
        for t in s.tracks.iter().filter(|t| t.states.get(now).is_some_and(|st| st.valid)) {
            xs.push(t.states[now].center_x);
            ys.push(t.states[now].center_y);
        }
    }
    if xs.is_empty() {
        return (0.0, 0.0, 100.0);
    }
    let (min_x, max_x) = xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    let (min_y, max_y) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &y| (a.min(y), b.max(y)));
    let side = (max_x - min_x).max(max_y - min_y).max(40.0) + 30.0;
    ((min_x + max_x) / 2.0, (min_y + max_y) / 2.0, side)
}

/// Draws the picture into an RGB canvas.
fn draw(p: &Picture<'_>) -> Canvas {
    let (cx, cy, side) = view(p);
    let mut c = Canvas::new(p.size, BACKGROUND, cx, cy, side);
    let s = p.scenario;
    // Map: lanes light, road lines by colour, road edges dark, crosswalks outlined.
    for feature in &s.map_features {
        let pts = |v: &[scenemotion_formats::MapPoint]| v.iter().map(|m| [m.x, m.y]).collect::<Vec<_>>();
        match &feature.kind {
            MapFeatureKind::Lane(l) => c.polyline(&pts(&l.polyline), 0.25, [205, 205, 205], 1.0),
            MapFeatureKind::RoadLine(l) => {
                let color = match l.line_type {
                    RoadLineType::BrokenSingleYellow
                    | RoadLineType::BrokenDoubleYellow
                    | RoadLineType::SolidSingleYellow
                    | RoadLineType::SolidDoubleYellow
                    | RoadLineType::PassingDoubleYellow => [220, 180, 40],
                    _ => [170, 170, 170],
                };
                c.polyline(&pts(&l.polyline), 0.2, color, 1.0)
            }
            MapFeatureKind::RoadEdge(e) => c.polyline(&pts(&e.polyline), 0.35, [60, 60, 60], 1.0),
            MapFeatureKind::Crosswalk(poly) | MapFeatureKind::SpeedBump(poly) => {
                let mut closed = pts(poly);
                if let Some(first) = closed.first().copied() {
                    closed.push(first);
                }
                c.polyline(&closed, 0.2, [150, 150, 190], 1.0)
            }
            _ => {}
        }
    }
    let now = s.current_time_index;
    // History of every agent seen now, then the agents as boxes.
    for t in &s.tracks {
        let Some(current) = t.states.get(now).filter(|st| st.valid) else { continue };
        let history: Vec<[f64; 2]> =
            t.states[..=now].iter().filter(|st| st.valid).map(|st| [st.center_x, st.center_y]).collect();
        c.polyline(&history, 0.3, type_color(t.object_type), 0.6);
        c.rotated_box(
            [current.center_x, current.center_y],
            f64::from(current.heading),
            f64::from(current.length.max(0.5)),
            f64::from(current.width.max(0.5)),
            type_color(t.object_type),
            0.85,
        );
    }
    // Forecasts: each focal agent's modes in its colour, more opaque the likelier; its ground
    // truth future in black.
    for (i, f) in p.forecasts.iter().enumerate() {
        let color = SERIES_COLORS[i % SERIES_COLORS.len()];
        let best = f.modes.iter().map(|m| m.0).fold(f32::EPSILON, f32::max);
        for (score, positions) in &f.modes {
            c.polyline(positions, 0.35, color, 0.15 + 0.85 * f64::from(score / best));
        }
        if let Some(track) = s.tracks.iter().find(|t| t.id == f.track_id) {
            let future: Vec<[f64; 2]> =
                track.states.iter().skip(now).filter(|st| st.valid).map(|st| [st.center_x, st.center_y]).collect();
            c.polyline(&future, 0.25, [20, 20, 20], 0.9);
        }
    }
    for q in p.clustered {
        c.ring(*q, 1.25, 0.3, [220, 20, 60], 1.0);
    }
    c
}

/// Writes the picture as an 8-bit RGB PNG.
pub fn write_png(p: &Picture<'_>, path: &Path) -> Result<(), RenderError> {
    encode_png(&draw(p), path)
}

fn encode_png(canvas: &Canvas, path: &Path) -> Result<(), RenderError> {
    let fail = |e: &dyn std::fmt::Display| RenderError { path: path.display().to_string(), message: e.to_string() };
    let file = std::fs::File::create(path).map_err(|e| fail(&e))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), canvas.width(), canvas.height());
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(|e| fail(&e))?;
    writer.write_image_data(canvas.pixels()).map_err(|e| fail(&e))?;
    writer.finish().map_err(|e| fail(&e))
}
