//! Writing Argoverse 2 scenario folders, and turning generated WOMD-format scenes into them,
//! so that the AV2 path can be trained and evaluated end to end without AV2's data.
//!
//! A WOMD scene has 91 steps (current 10); AV2 has 110 (current 49). The conversion puts WOMD
//! steps 0..=70 at AV2 steps 39..=109: the current step lands on 49, the last 11 observed steps
//! (all a SceneMotion view reads) and the 60 future ones are there, earlier observed steps have
//! no rows. The focal track is the first track to predict seen now and at all 60 future steps;
//! the other such tracks are scored; the SDC is `AV`. Lanes become lane segments (centre line
//! every 2 m, boundaries 1.75 m to each side, unmarked), road edges drivable areas, crosswalks
//! pedestrian crossings; road lines, stop signs and speed bumps have no AV2 counterpart.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::Serialize;

use crate::av2::{AV2_CURRENT_INDEX, AV2_STEPS, Av2MapCounts, Av2Scenario};
use crate::error::FormatError;
use crate::parquet_digest::{Hashing, close_with_digest};
use crate::scenario::*;
use crate::whole_file::PartialDir;

/// WOMD steps of a generated scene that fit the AV2 layout: 0..=70.
const WOMD_STEPS_USED: usize = AV2_STEPS - (AV2_CURRENT_INDEX - 10);
const LANE_HALF_WIDTH_M: f64 = 1.75;
/// Every fourth point of a WOMD polyline (about 2 m, AV2's spacing).
const POINT_STRIDE: usize = 4;

fn av2_error(path: &Path, message: impl Into<String>) -> FormatError {
    FormatError::Av2 { path: path.to_owned(), message: message.into() }
}

fn object_type_name(t: ObjectType) -> &'static str {
    match t {
        ObjectType::Vehicle => "vehicle",
        ObjectType::Pedestrian => "pedestrian",
        ObjectType::Cyclist => "cyclist",
        ObjectType::Other | ObjectType::Unset => "unknown",
    }
}

/// A generated WOMD-format scene in the AV2 layout; None when no track is seen now and at all
/// 60 future steps (a scene AV2 would not have), which the caller counts.
pub fn from_generated_womd(s: &Scenario) -> Option<Av2Scenario> {
    let shift = AV2_CURRENT_INDEX - s.current_time_index;
    let seen_through =
        |t: &Track| (s.current_time_index..WOMD_STEPS_USED.min(t.states.len())).all(|k| t.states[k].valid);
    let full = |i: usize| {
        let t = &s.tracks[i];
        i != s.sdc_track_index && t.states.len() >= WOMD_STEPS_USED && seen_through(t)
    };
    let predicted: Vec<usize> = s.tracks_to_predict.iter().map(|r| r.track_index).filter(|&i| full(i)).collect();
    let focal = *predicted.first()?;
    let mut tracks = Vec::new();
    let (mut names, mut categories, mut observed, mut types) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut scenario = Scenario {
        dataset: Dataset::Av2,
        scenario_id: s.scenario_id.clone(),
        timestamps_seconds: (0..AV2_STEPS).map(|i| i as f64 * 0.1).collect(),
        current_time_index: AV2_CURRENT_INDEX,
        dynamic_map_states: vec![DynamicMapState::default(); AV2_STEPS],
        map_features: s.map_features.clone(),
        ..Scenario::default()
    };
    for (i, t) in s.tracks.iter().enumerate() {
        let mut states = vec![ObjectState::default(); AV2_STEPS];
        for (k, state) in t.states.iter().enumerate().take(WOMD_STEPS_USED) {
            states[k + shift] = *state;
        }
        if !states.iter().any(|st| st.valid) {
            continue;
        }
        let index = tracks.len();
        let category = if i == focal {
            3
        } else if predicted.contains(&i) {
            2
        } else if t.states.get(s.current_time_index).is_some_and(|st| st.valid) {
            1
        } else {
            0
        };
        if category >= 2 {
            scenario.tracks_to_predict.push(RequiredPrediction { track_index: index, difficulty: Difficulty::None });
        }
        if i == s.sdc_track_index {
            scenario.sdc_track_index = index;
        }
        let name = if i == s.sdc_track_index { "AV".to_owned() } else { t.id.to_string() };
        if i == focal {
            scenario.objects_of_interest.push(t.id);
        }
        observed.push(states[..=AV2_CURRENT_INDEX].iter().filter(|st| st.valid).count());
        names.push(name);
        categories.push(category);
        types.push(object_type_name(t.object_type).to_owned());
        tracks.push(Track { id: t.id, object_type: t.object_type, states });
    }
    scenario.tracks = tracks;
    let focal_track_id = names[scenario.tracks_to_predict[0].track_index].clone();
    Some(Av2Scenario {
        scenario,
        city: "generated".into(),
        map_id: 0,
        focal_track_id,
        start_timestamp: 0.0,
        end_timestamp: (AV2_STEPS - 1) as f64 * 1e8,
        num_timestamps: AV2_STEPS as u64,
        num_rows: 0,
        track_names: names,
        track_categories: categories,
        track_observed_rows: observed,
        track_object_types: types,
        parquet_created_by: None,
        parquet_codecs: Vec::new(),
        map_counts: Av2MapCounts::default(),
    })
}

#[derive(Serialize)]
struct Point {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
struct LaneSegment {
    id: i64,
    is_intersection: bool,
    lane_type: &'static str,
    centerline: Vec<Point>,
    left_lane_boundary: Vec<Point>,
    right_lane_boundary: Vec<Point>,
    left_lane_mark_type: &'static str,
    right_lane_mark_type: &'static str,
    left_neighbor_id: Option<i64>,
    right_neighbor_id: Option<i64>,
    predecessors: Vec<i64>,
    successors: Vec<i64>,
}

#[derive(Serialize)]
struct Crossing {
    id: i64,
    edge1: Vec<Point>,
    edge2: Vec<Point>,
}

#[derive(Serialize)]
struct Area {
    id: i64,
    area_boundary: Vec<Point>,
}

#[derive(Serialize)]
struct MapJson {
    drivable_areas: BTreeMap<String, Area>,
    lane_segments: BTreeMap<String, LaneSegment>,
    pedestrian_crossings: BTreeMap<String, Crossing>,
}

fn point(p: &MapPoint) -> Point {
    Point { x: p.x, y: p.y, z: p.z }
}

/// Every `POINT_STRIDE`-th point and the last.
fn thinned(line: &[MapPoint]) -> Vec<MapPoint> {
    let mut out: Vec<MapPoint> = line.iter().step_by(POINT_STRIDE).copied().collect();
    if let Some(&last) = line.last()
        && out.last() != Some(&last)
    {
        out.push(last);
    }
    out
}

/// The line moved `offset` metres to its left.
fn offset(line: &[MapPoint], offset: f64) -> Vec<Point> {
    (0..line.len())
        .map(|i| {
            let (a, b) = (line[i.saturating_sub(1)], line[(i + 1).min(line.len() - 1)]);
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            let n = dx.hypot(dy).max(1e-9);
            Point { x: line[i].x - dy / n * offset, y: line[i].y + dx / n * offset, z: line[i].z }
        })
        .collect()
}

fn map_json(features: &[MapFeature]) -> MapJson {
    let mut map = MapJson {
        drivable_areas: BTreeMap::new(),
        lane_segments: BTreeMap::new(),
        pedestrian_crossings: BTreeMap::new(),
    };
    for f in features {
        match &f.kind {
            MapFeatureKind::Lane(lane) if lane.polyline.len() >= 2 => {
                let center = thinned(&lane.polyline);
                map.lane_segments.insert(
                    f.id.to_string(),
                    LaneSegment {
                        id: f.id,
                        is_intersection: lane.interpolating,
                        lane_type: if lane.lane_type == LaneType::BikeLane { "BIKE" } else { "VEHICLE" },
                        centerline: center.iter().map(point).collect(),
                        left_lane_boundary: offset(&center, LANE_HALF_WIDTH_M),
                        right_lane_boundary: offset(&center, -LANE_HALF_WIDTH_M),
                        left_lane_mark_type: "NONE",
                        right_lane_mark_type: "NONE",
                        left_neighbor_id: lane.left_neighbors.first().map(|n| n.feature_id),
                        right_neighbor_id: lane.right_neighbors.first().map(|n| n.feature_id),
                        predecessors: lane.entry_lanes.clone(),
                        successors: lane.exit_lanes.clone(),
                    },
                );
            }
            MapFeatureKind::Crosswalk(polygon) if polygon.len() >= 4 => {
                let n = polygon.len();
                map.pedestrian_crossings.insert(
                    f.id.to_string(),
                    Crossing {
                        id: f.id,
                        edge1: vec![point(&polygon[0]), point(&polygon[1])],
                        edge2: vec![point(&polygon[n - 1]), point(&polygon[n - 2])],
                    },
                );
            }
            MapFeatureKind::RoadEdge(edge) if edge.polyline.len() >= 2 => {
                map.drivable_areas.insert(
                    f.id.to_string(),
                    Area { id: f.id, area_boundary: thinned(&edge.polyline).iter().map(point).collect() },
                );
            }
            _ => {}
        }
    }
    map
}

/// Writes `<root>/<id>/scenario_<id>.parquet` and `log_map_archive_<id>.json` (AV2's column
/// layout: a row per track and step where the track has a state, snappy-compressed, with the
/// pages' digest in the footer: `parquet_digest`) and returns the folder. The folder appears
/// whole or not at all (`whole_file`). The same scenario gives the same bytes.
pub fn write_scenario_dir(root: &Path, a: &Av2Scenario) -> Result<std::path::PathBuf, FormatError> {
    let s = &a.scenario;
    let id = &s.scenario_id;
    let scene = PartialDir::create(&root.join(id))?;
    let dir = scene.dir();
    let parquet_path = dir.join(format!("scenario_{id}.parquet"));
    let (mut observed, mut track_id, mut object_type, mut category) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut timestep, mut px, mut py, mut heading, mut vx, mut vy) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (t, track) in s.tracks.iter().enumerate() {
        for (k, st) in track.states.iter().enumerate().filter(|(_, st)| st.valid) {
            observed.push(k <= AV2_CURRENT_INDEX);
            track_id.push(a.track_names[t].as_str());
            object_type.push(a.track_object_types[t].as_str());
            category.push(i64::from(a.track_categories[t]));
            timestep.push(k as i64);
            px.push(st.center_x);
            py.push(st.center_y);
            heading.push(f64::from(st.heading));
            vx.push(f64::from(st.velocity_x));
            vy.push(f64::from(st.velocity_y));
        }
    }
    let rows = observed.len();
    let repeat = |v: &str| Arc::new(StringArray::from_iter_values(std::iter::repeat_n(v, rows))) as ArrayRef;
    let number = |v: f64| Arc::new(Float64Array::from(vec![v; rows])) as ArrayRef;
    let floats = |v: Vec<f64>| Arc::new(Float64Array::from(v)) as ArrayRef;
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("observed", Arc::new(BooleanArray::from(observed))),
        ("track_id", Arc::new(StringArray::from_iter_values(track_id))),
        ("object_type", Arc::new(StringArray::from_iter_values(object_type))),
        ("object_category", Arc::new(Int64Array::from(category))),
        ("timestep", Arc::new(Int64Array::from(timestep))),
        ("position_x", floats(px)),
        ("position_y", floats(py)),
        ("heading", floats(heading)),
        ("velocity_x", floats(vx)),
        ("velocity_y", floats(vy)),
        ("scenario_id", repeat(id)),
        ("start_timestamp", number(a.start_timestamp)),
        ("end_timestamp", number(a.end_timestamp)),
        ("num_timestamps", Arc::new(Int64Array::from(vec![a.num_timestamps as i64; rows]))),
        ("focal_track_id", repeat(&a.focal_track_id)),
        ("city", repeat(&a.city)),
        ("map_id", Arc::new(Int64Array::from(vec![a.map_id as i64; rows]))),
    ];
    let schema = Arc::new(Schema::new(
        columns.iter().map(|(name, array)| Field::new(*name, array.data_type().clone(), false)).collect::<Vec<_>>(),
    ));
    let batch = RecordBatch::try_new(schema.clone(), columns.into_iter().map(|(_, a)| a).collect())
        .map_err(|e| av2_error(&parquet_path, e.to_string()))?;
    let file = std::fs::File::create(&parquet_path).map_err(|e| FormatError::io(&parquet_path, e))?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    let mut writer = ArrowWriter::try_new(Hashing::new(file), schema, Some(props))
        .map_err(|e| av2_error(&parquet_path, e.to_string()))?;
    writer.write(&batch).map_err(|e| av2_error(&parquet_path, e.to_string()))?;
    let file = close_with_digest(writer).map_err(|e| av2_error(&parquet_path, e.to_string()))?;
    file.sync_all().map_err(|e| FormatError::io(&parquet_path, e))?;

    let map_path = dir.join(format!("log_map_archive_{id}.json"));
    let json = serde_json::to_vec(&map_json(&s.map_features)).map_err(|e| av2_error(&map_path, e.to_string()))?;
    let mut map = std::fs::File::create(&map_path).map_err(|e| FormatError::io(&map_path, e))?;
    map.write_all(&json).and_then(|()| map.sync_all()).map_err(|e| FormatError::io(&map_path, e))?;
    let path = scene.path().to_owned();
    scene.commit()?;
    Ok(path)
}
