//! Argoverse 2 motion-forecasting scenarios: `scenario_<id>.parquet` and
//! `log_map_archive_<id>.json`, mapped onto the project's scenario types.
//!
//! The mapping, in short: 110 steps at 10 Hz with step 49 current; a track is valid at the
//! steps where it has a row; the ego (`AV`) is the SDC; scored and focal tracks (categories 2
//! and 3) are `tracks_to_predict`, and the focal track is the one object of interest. AV2 has
//! no box sizes, so each type gets a typical size. Lanes use the centerline (or the mean of
//! the two boundaries), resampled to 0.5 m like WOMD; marked lane boundaries become road lines,
//! drivable-area outlines road edges, pedestrian crossings crosswalk polygons. AV2 has no
//! traffic lights: every step's dynamic map state is empty.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type, UInt32Type, UInt64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::Deserialize;

use crate::error::FormatError;
use crate::scenario::*;

pub const AV2_STEPS: usize = 110;
pub const AV2_CURRENT_INDEX: usize = 49;
const STEP_SECONDS: f64 = 0.1;
/// WOMD map polylines are sampled about every 0.5 m; AV2's are resampled to match.
const POLYLINE_SPACING_M: f64 = 0.5;

/// An AV2 scenario together with what AV2 carries beyond the common scenario types.
#[derive(Clone, Debug)]
pub struct Av2Scenario {
    pub scenario: Scenario,
    pub city: String,
    pub map_id: u64,
    pub focal_track_id: String,
    /// Nanoseconds, as stored (a double in the published files).
    pub start_timestamp: f64,
    pub end_timestamp: f64,
    pub num_timestamps: u64,
    pub num_rows: usize,
    /// AV2's string track ids, parallel to `scenario.tracks`.
    pub track_names: Vec<String>,
    /// AV2's object categories (0 fragment, 1 unscored, 2 scored, 3 focal), parallel to tracks.
    pub track_categories: Vec<u8>,
    /// Rows flagged `observed` per track, parallel to tracks.
    pub track_observed_rows: Vec<usize>,
    /// AV2's fine object types (`bus`, `motorcyclist`, ...), parallel to tracks.
    pub track_object_types: Vec<String>,
    pub parquet_created_by: Option<String>,
    /// Compression codec per parquet column, in schema order.
    pub parquet_codecs: Vec<(String, String)>,
    pub map_counts: Av2MapCounts,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Av2MapCounts {
    pub lane_segments: usize,
    pub pedestrian_crossings: usize,
    pub drivable_areas: usize,
}

/// Reads a scenario folder (`<dir>/scenario_<id>.parquet` and `<dir>/log_map_archive_<id>.json`).
pub fn read_scenario_dir(dir: &Path) -> Result<Av2Scenario, FormatError> {
    let id =
        dir.file_name().and_then(|n| n.to_str()).ok_or_else(|| av2_error(dir, "folder name is not a scenario id"))?;
    let parquet_path = dir.join(format!("scenario_{id}.parquet"));
    let map_path = dir.join(format!("log_map_archive_{id}.json"));
    let mut scenario = read_tracks(&parquet_path)?;
    let map = read_map(&map_path)?;
    scenario.map_counts = map.counts;
    scenario.scenario.map_features = map.features;
    Ok(scenario)
}

/// True if `dir` looks like an AV2 scenario folder.
pub fn is_scenario_dir(dir: &Path) -> bool {
    let Some(id) = dir.file_name().and_then(|n| n.to_str()) else {
        return false;
    };
    dir.join(format!("scenario_{id}.parquet")).is_file()
}

fn av2_error(path: &Path, message: impl Into<String>) -> FormatError {
    FormatError::Av2 { path: path.to_owned(), message: message.into() }
}

fn column<'a>(batch: &'a RecordBatch, path: &Path, name: &str) -> Result<&'a ArrayRef, FormatError> {
    batch.column_by_name(name).ok_or_else(|| av2_error(path, format!("missing column `{name}`")))
}

fn strings(array: &ArrayRef, path: &Path, name: &str) -> Result<Vec<String>, FormatError> {
    let get = |i: usize| -> Option<String> {
        match array.data_type() {
            DataType::Utf8 => Some(array.as_string::<i32>().value(i).to_owned()),
            DataType::LargeUtf8 => Some(array.as_string::<i64>().value(i).to_owned()),
            DataType::Utf8View => Some(array.as_string_view().value(i).to_owned()),
            DataType::Dictionary(_, _) => {
                let dict = array.as_any_dictionary();
                let key = dict.normalized_keys()[i];
                let values = dict.values();
                match values.data_type() {
                    DataType::Utf8 => Some(values.as_string::<i32>().value(key).to_owned()),
                    DataType::LargeUtf8 => Some(values.as_string::<i64>().value(key).to_owned()),
                    _ => None,
                }
            }
            _ => None,
        }
    };
    (0..array.len())
        .map(|i| {
            if array.is_null(i) {
                return Err(av2_error(path, format!("column `{name}` row {i} is null")));
            }
            get(i)
                .ok_or_else(|| av2_error(path, format!("column `{name}` has type {}, not a string", array.data_type())))
        })
        .collect()
}

fn numbers(array: &ArrayRef, path: &Path, name: &str) -> Result<Vec<f64>, FormatError> {
    let values: Vec<f64> = match array.data_type() {
        DataType::Float64 => array.as_primitive::<Float64Type>().values().iter().copied().collect(),
        DataType::Float32 => array.as_primitive::<Float32Type>().values().iter().map(|&v| f64::from(v)).collect(),
        DataType::Int64 => array.as_primitive::<Int64Type>().values().iter().map(|&v| v as f64).collect(),
        DataType::Int32 => array.as_primitive::<Int32Type>().values().iter().map(|&v| f64::from(v)).collect(),
        DataType::UInt64 => array.as_primitive::<UInt64Type>().values().iter().map(|&v| v as f64).collect(),
        DataType::UInt32 => array.as_primitive::<UInt32Type>().values().iter().map(|&v| f64::from(v)).collect(),
        other => return Err(av2_error(path, format!("column `{name}` has type {other}, not a number"))),
    };
    if let Some(i) = (0..array.len()).find(|&i| array.is_null(i)) {
        return Err(av2_error(path, format!("column `{name}` row {i} is null")));
    }
    Ok(values)
}

fn integers(array: &ArrayRef, path: &Path, name: &str) -> Result<Vec<i64>, FormatError> {
    let values = numbers(array, path, name)?;
    if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| v.fract() != 0.0) {
        return Err(av2_error(path, format!("column `{name}` row {i} holds {v}, not an integer")));
    }
    Ok(values.into_iter().map(|v| v as i64).collect())
}

fn bools(array: &ArrayRef, path: &Path, name: &str) -> Result<Vec<bool>, FormatError> {
    match array.data_type() {
        DataType::Boolean => Ok(array.as_boolean().iter().map(|v| v.unwrap_or(false)).collect()),
        other => Err(av2_error(path, format!("column `{name}` has type {other}, not a boolean"))),
    }
}

/// Maps AV2's fine object types onto WOMD's four, with a typical box for each.
fn object_type_and_size(av2_type: &str) -> (ObjectType, [f32; 3]) {
    match av2_type {
        "vehicle" => (ObjectType::Vehicle, [4.5, 2.0, 1.6]),
        "bus" => (ObjectType::Vehicle, [12.0, 2.6, 3.2]),
        "pedestrian" => (ObjectType::Pedestrian, [0.6, 0.6, 1.75]),
        "cyclist" | "riderless_bicycle" => (ObjectType::Cyclist, [1.8, 0.7, 1.7]),
        "motorcyclist" => (ObjectType::Cyclist, [2.1, 0.8, 1.6]),
        _ => (ObjectType::Other, [1.0, 1.0, 1.0]),
    }
}

struct TrackBuilder {
    name: String,
    av2_type: String,
    category: u8,
    observed_rows: usize,
    states: Vec<ObjectState>,
}

fn read_tracks(path: &Path) -> Result<Av2Scenario, FormatError> {
    let file = File::open(path).map_err(|e| FormatError::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| av2_error(path, e.to_string()))?;
    crate::parquet_digest::verify(path, builder.metadata())?;
    let metadata = builder.metadata().clone();
    let created_by = metadata.file_metadata().created_by().map(str::to_owned);
    let codecs = match metadata.row_groups().first() {
        Some(group) => {
            group.columns().iter().map(|c| (c.column_path().string(), c.compression().to_string())).collect()
        }
        None => Vec::new(),
    };
    let reader = builder.build().map_err(|e| av2_error(path, e.to_string()))?;

    let mut tracks: Vec<TrackBuilder> = Vec::new();
    let mut by_name: HashMap<String, usize> = HashMap::new();
    let mut meta: Option<(String, String, String, u64, f64, f64, u64)> = None;
    let mut num_rows = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| av2_error(path, e.to_string()))?;
        let col = |name| column(&batch, path, name);
        let track_id = strings(col("track_id")?, path, "track_id")?;
        let object_type = strings(col("object_type")?, path, "object_type")?;
        let category = integers(col("object_category")?, path, "object_category")?;
        let timestep = integers(col("timestep")?, path, "timestep")?;
        let observed = bools(col("observed")?, path, "observed")?;
        let px = numbers(col("position_x")?, path, "position_x")?;
        let py = numbers(col("position_y")?, path, "position_y")?;
        let heading = numbers(col("heading")?, path, "heading")?;
        let vx = numbers(col("velocity_x")?, path, "velocity_x")?;
        let vy = numbers(col("velocity_y")?, path, "velocity_y")?;
        if meta.is_none() && batch.num_rows() > 0 {
            let first = |name: &str| -> Result<String, FormatError> {
                Ok(strings(column(&batch, path, name)?, path, name)?.swap_remove(0))
            };
            let first_number =
                |name: &str| -> Result<f64, FormatError> { Ok(numbers(column(&batch, path, name)?, path, name)?[0]) };
            meta = Some((
                first("scenario_id")?,
                first("focal_track_id")?,
                first("city")?,
                first_number("map_id")? as u64,
                first_number("start_timestamp")?,
                first_number("end_timestamp")?,
                first_number("num_timestamps")? as u64,
            ));
        }
        for row in 0..batch.num_rows() {
            let global_row = num_rows + row;
            let step = usize::try_from(timestep[row]).ok().filter(|&s| s < AV2_STEPS).ok_or_else(|| {
                av2_error(path, format!("row {global_row}: timestep {} outside 0..{AV2_STEPS}", timestep[row]))
            })?;
            let values = [px[row], py[row], heading[row], vx[row], vy[row]];
            if values.iter().any(|v| !v.is_finite()) {
                return Err(av2_error(path, format!("row {global_row}: non-finite position, heading or velocity")));
            }
            let index = *by_name.entry(track_id[row].clone()).or_insert_with(|| {
                tracks.push(TrackBuilder {
                    name: track_id[row].clone(),
                    av2_type: object_type[row].clone(),
                    category: category[row].clamp(0, 3) as u8,
                    observed_rows: 0,
                    states: vec![ObjectState::default(); AV2_STEPS],
                });
                tracks.len() - 1
            });
            let track = &mut tracks[index];
            if track.states[step].valid {
                return Err(av2_error(
                    path,
                    format!("row {global_row}: track {} has two rows for timestep {step}", track.name),
                ));
            }
            track.observed_rows += usize::from(observed[row]);
            let (_, [length, width, height]) = object_type_and_size(&track.av2_type);
            track.states[step] = ObjectState {
                center_x: px[row],
                center_y: py[row],
                center_z: 0.0,
                length,
                width,
                height,
                heading: heading[row] as f32,
                velocity_x: vx[row] as f32,
                velocity_y: vy[row] as f32,
                valid: true,
            };
        }
        num_rows += batch.num_rows();
    }
    let (scenario_id, focal_track_id, city, map_id, start_timestamp, end_timestamp, num_timestamps) =
        meta.ok_or_else(|| av2_error(path, "no rows"))?;

    let mut next_synthetic_id = -1i64;
    let mut scenario = Scenario {
        dataset: Dataset::Av2,
        scenario_id,
        timestamps_seconds: (0..AV2_STEPS).map(|i| i as f64 * STEP_SECONDS).collect(),
        current_time_index: AV2_CURRENT_INDEX,
        dynamic_map_states: vec![DynamicMapState::default(); AV2_STEPS],
        ..Scenario::default()
    };
    let mut sdc = None;
    for (index, t) in tracks.iter().enumerate() {
        // Numeric AV2 ids are kept; others (the ego's `AV`) get negative ids.
        let id = t.name.parse::<i64>().unwrap_or_else(|_| {
            next_synthetic_id -= 1;
            next_synthetic_id + 1
        });
        if t.name == "AV" {
            sdc = Some(index);
        }
        if t.category >= 2 {
            scenario.tracks_to_predict.push(RequiredPrediction { track_index: index, difficulty: Difficulty::None });
        }
        if t.name == focal_track_id {
            scenario.objects_of_interest.push(id);
        }
        scenario.tracks.push(Track { id, object_type: object_type_and_size(&t.av2_type).0, states: t.states.clone() });
    }
    scenario.sdc_track_index = sdc.ok_or_else(|| av2_error(path, "no `AV` track"))?;
    Ok(Av2Scenario {
        scenario,
        city,
        map_id,
        focal_track_id,
        start_timestamp,
        end_timestamp,
        num_timestamps,
        num_rows,
        track_names: tracks.iter().map(|t| t.name.clone()).collect(),
        track_categories: tracks.iter().map(|t| t.category).collect(),
        track_observed_rows: tracks.iter().map(|t| t.observed_rows).collect(),
        track_object_types: tracks.into_iter().map(|t| t.av2_type).collect(),
        parquet_created_by: created_by,
        parquet_codecs: codecs,
        map_counts: Av2MapCounts::default(),
    })
}

#[derive(Deserialize)]
struct JsonPoint {
    x: f64,
    y: f64,
    #[serde(default)]
    z: f64,
}

impl From<&JsonPoint> for MapPoint {
    fn from(p: &JsonPoint) -> Self {
        MapPoint::new(p.x, p.y, p.z)
    }
}

#[derive(Deserialize)]
struct JsonLane {
    id: i64,
    lane_type: String,
    #[serde(default)]
    centerline: Option<Vec<JsonPoint>>,
    left_lane_boundary: Vec<JsonPoint>,
    right_lane_boundary: Vec<JsonPoint>,
    left_lane_mark_type: String,
    right_lane_mark_type: String,
    #[serde(default)]
    left_neighbor_id: Option<i64>,
    #[serde(default)]
    right_neighbor_id: Option<i64>,
    #[serde(default)]
    predecessors: Vec<i64>,
    #[serde(default)]
    successors: Vec<i64>,
}

#[derive(Deserialize)]
struct JsonCrossing {
    id: i64,
    edge1: Vec<JsonPoint>,
    edge2: Vec<JsonPoint>,
}

#[derive(Deserialize)]
struct JsonArea {
    id: i64,
    area_boundary: Vec<JsonPoint>,
}

#[derive(Deserialize)]
struct JsonMap {
    lane_segments: BTreeMap<String, JsonLane>,
    #[serde(default)]
    pedestrian_crossings: BTreeMap<String, JsonCrossing>,
    #[serde(default)]
    drivable_areas: BTreeMap<String, JsonArea>,
}

struct Av2Map {
    features: Vec<MapFeature>,
    counts: Av2MapCounts,
}

fn mark_type(mark: &str) -> Option<RoadLineType> {
    Some(match mark {
        "NONE" => return None,
        "DASHED_WHITE" | "DASH_SOLID_WHITE" | "SOLID_DASH_WHITE" => RoadLineType::BrokenSingleWhite,
        "SOLID_WHITE" => RoadLineType::SolidSingleWhite,
        "DOUBLE_SOLID_WHITE" | "DOUBLE_DASH_WHITE" => RoadLineType::SolidDoubleWhite,
        "DASHED_YELLOW" => RoadLineType::BrokenSingleYellow,
        "DOUBLE_DASH_YELLOW" => RoadLineType::BrokenDoubleYellow,
        "SOLID_YELLOW" => RoadLineType::SolidSingleYellow,
        "DOUBLE_SOLID_YELLOW" => RoadLineType::SolidDoubleYellow,
        "DASH_SOLID_YELLOW" | "SOLID_DASH_YELLOW" => RoadLineType::PassingDoubleYellow,
        _ => RoadLineType::Unknown,
    })
}

/// Resamples a polyline at a fixed arc-length spacing, keeping both end points.
pub fn resample(points: &[MapPoint], spacing: f64) -> Vec<MapPoint> {
    if points.len() < 2 {
        return points.to_vec();
    }
    let mut out = vec![points[0]];
    let mut carried = 0.0; // arc length walked since the last emitted point
    for pair in points.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let seg = ((b.x - a.x).powi(2) + (b.y - a.y).powi(2)).sqrt();
        let mut s = spacing - carried;
        while s < seg {
            let t = s / seg;
            out.push(MapPoint::new(a.x + t * (b.x - a.x), a.y + t * (b.y - a.y), a.z + t * (b.z - a.z)));
            s += spacing;
        }
        carried = seg - (s - spacing);
    }
    let last = *points.last().expect("two points");
    if out.last() != Some(&last) {
        out.push(last);
    }
    out
}

/// The mean of two boundaries, each resampled to the same number of points.
fn midline(left: &[MapPoint], right: &[MapPoint]) -> Vec<MapPoint> {
    let at = |line: &[MapPoint], n: usize| -> Vec<MapPoint> {
        let total: f64 = line.windows(2).map(|w| ((w[1].x - w[0].x).powi(2) + (w[1].y - w[0].y).powi(2)).sqrt()).sum();
        if total == 0.0 || n < 2 {
            return vec![line[0]; n.max(1)];
        }
        resample(line, total / (n - 1) as f64).into_iter().take(n).collect()
    };
    let n = left.len().max(right.len()).max(2) * 4;
    at(left, n)
        .iter()
        .zip(at(right, n).iter())
        .map(|(l, r)| MapPoint::new((l.x + r.x) / 2.0, (l.y + r.y) / 2.0, (l.z + r.z) / 2.0))
        .collect()
}

fn read_map(path: &Path) -> Result<Av2Map, FormatError> {
    let text = std::fs::read(path).map_err(|e| FormatError::io(path, e))?;
    let json: JsonMap = serde_json::from_slice(&text).map_err(|e| av2_error(path, format!("map JSON: {e}")))?;
    let counts = Av2MapCounts {
        lane_segments: json.lane_segments.len(),
        pedestrian_crossings: json.pedestrian_crossings.len(),
        drivable_areas: json.drivable_areas.len(),
    };
    let points = |list: &[JsonPoint]| -> Result<Vec<MapPoint>, FormatError> {
        let pts: Vec<MapPoint> = list.iter().map(MapPoint::from).collect();
        if pts.iter().any(|p| !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite())) {
            return Err(av2_error(path, "map point is not finite"));
        }
        Ok(pts)
    };
    let mut features = Vec::new();
    let mut max_id = 0i64;
    let mut lines: Vec<(RoadLineType, Vec<MapPoint>)> = Vec::new();
    let mut seen_lines: HashSet<Vec<u64>> = HashSet::new();
    for lane in json.lane_segments.values() {
        max_id = max_id.max(lane.id);
        let left = points(&lane.left_lane_boundary)?;
        let right = points(&lane.right_lane_boundary)?;
        let center = match &lane.centerline {
            Some(c) if c.len() >= 2 => points(c)?,
            _ if !left.is_empty() && !right.is_empty() => midline(&left, &right),
            _ => return Err(av2_error(path, format!("lane {} has neither centerline nor boundaries", lane.id))),
        };
        let neighbor = |id: Option<i64>| {
            id.map(|feature_id| LaneNeighbor { feature_id, ..LaneNeighbor::default() }).into_iter().collect()
        };
        features.push(MapFeature {
            id: lane.id,
            kind: MapFeatureKind::Lane(Lane {
                speed_limit_mph: 0.0,
                lane_type: if lane.lane_type == "BIKE" { LaneType::BikeLane } else { LaneType::SurfaceStreet },
                interpolating: false,
                polyline: resample(&center, POLYLINE_SPACING_M),
                entry_lanes: lane.predecessors.clone(),
                exit_lanes: lane.successors.clone(),
                left_neighbors: neighbor(lane.left_neighbor_id),
                right_neighbors: neighbor(lane.right_neighbor_id),
                left_boundaries: Vec::new(),
                right_boundaries: Vec::new(),
            }),
        });
        for (mark, boundary) in [(&lane.left_lane_mark_type, left), (&lane.right_lane_mark_type, right)] {
            let Some(line_type) = mark_type(mark) else { continue };
            // Neighbouring lanes share a boundary: keep each one once.
            let key: Vec<u64> = boundary.iter().flat_map(|p| [p.x.to_bits(), p.y.to_bits()]).collect();
            let reversed: Vec<u64> = key.chunks(2).rev().flatten().copied().collect();
            if seen_lines.contains(&key) || seen_lines.contains(&reversed) {
                continue;
            }
            seen_lines.insert(key);
            lines.push((line_type, resample(&boundary, POLYLINE_SPACING_M)));
        }
    }
    for crossing in json.pedestrian_crossings.values() {
        max_id = max_id.max(crossing.id);
        let e1 = points(&crossing.edge1)?;
        let e2 = points(&crossing.edge2)?;
        if e1.len() != 2 || e2.len() != 2 {
            return Err(av2_error(path, format!("crossing {} edges need two points each", crossing.id)));
        }
        features
            .push(MapFeature { id: crossing.id, kind: MapFeatureKind::Crosswalk(vec![e1[0], e1[1], e2[1], e2[0]]) });
    }
    for area in json.drivable_areas.values() {
        max_id = max_id.max(area.id);
        let mut outline = points(&area.area_boundary)?;
        if let (Some(&first), Some(&last)) = (outline.first(), outline.last())
            && first != last
        {
            outline.push(first);
        }
        features.push(MapFeature {
            id: area.id,
            kind: MapFeatureKind::RoadEdge(RoadEdge {
                edge_type: RoadEdgeType::Boundary,
                polyline: resample(&outline, POLYLINE_SPACING_M),
            }),
        });
    }
    for (offset, (line_type, polyline)) in lines.into_iter().enumerate() {
        features.push(MapFeature {
            id: max_id + 1 + offset as i64,
            kind: MapFeatureKind::RoadLine(RoadLine { line_type, polyline }),
        });
    }
    Ok(Av2Map { features, counts })
}

/// The scenario folders of `root`: `root` itself if it holds a scenario's parquet file, else
/// every folder inside it but those still being written (`whole_file`), sorted (each of which
/// must be a scenario: reading an incomplete one is an error naming the file that is missing).
pub fn scenario_dirs(root: &Path) -> Result<Vec<PathBuf>, FormatError> {
    if is_scenario_dir(root) {
        return Ok(vec![root.to_owned()]);
    }
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| FormatError::io(root, e))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.is_dir() && !crate::whole_file::is_partial(p))
        .collect();
    dirs.sort();
    Ok(dirs)
}

/// All scenario folders directly inside `root` (or `root` itself if it is one), sorted.
pub fn find_scenario_dirs(root: &Path) -> Result<Vec<PathBuf>, FormatError> {
    if is_scenario_dir(root) {
        return Ok(vec![root.to_owned()]);
    }
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| FormatError::io(root, e))?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| is_scenario_dir(p))
        .collect();
    dirs.sort();
    Ok(dirs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resample_keeps_ends_and_spacing() {
        let line = [MapPoint::new(0.0, 0.0, 0.0), MapPoint::new(2.2, 0.0, 0.0)];
        let out = resample(&line, 0.5);
        let xs: Vec<f64> = out.iter().map(|p| (p.x * 10.0).round() / 10.0).collect();
        assert_eq!(xs, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.2]);
    }
}
