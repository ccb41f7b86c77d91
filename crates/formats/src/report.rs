//! Per-record summaries for `scenemotion inspect`: the same keys and meanings as the expected
//! values shipped with the sample data, as JSON or as readable text.

use std::collections::BTreeMap;
use std::fmt;

use serde::Serialize;

use crate::av2::Av2Scenario;
use crate::scenario::{MapFeatureKind, ObjectState, Scenario};

#[derive(Debug, Serialize)]
pub struct RequiredReport {
    pub track_index: usize,
    pub difficulty: i64,
    pub track_id: i64,
    pub object_type: u8,
    pub num_valid_states: usize,
}

/// An object state with every value widened to f64, so JSON shows the stored values exactly.
#[derive(Debug, Serialize)]
pub struct StateReport {
    pub center_x: f64,
    pub center_y: f64,
    pub center_z: f64,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    pub heading: f64,
    pub velocity_x: f64,
    pub velocity_y: f64,
    pub valid: bool,
}

impl From<&ObjectState> for StateReport {
    fn from(s: &ObjectState) -> Self {
        StateReport {
            center_x: s.center_x,
            center_y: s.center_y,
            center_z: s.center_z,
            length: f64::from(s.length),
            width: f64::from(s.width),
            height: f64::from(s.height),
            heading: f64::from(s.heading),
            velocity_x: f64::from(s.velocity_x),
            velocity_y: f64::from(s.velocity_y),
            valid: s.valid,
        }
    }
}

/// Summary of one WOMD record.
#[derive(Debug, Serialize)]
pub struct WomdReport {
    pub record: u64,
    pub offset: u64,
    pub record_bytes: usize,
    pub num_records: usize,
    pub scenario_id: String,
    pub num_timestamps: usize,
    pub timestamps_first_last: [f64; 2],
    pub current_time_index: usize,
    pub num_tracks: usize,
    pub sdc_track_index: usize,
    pub sdc_track_id: i64,
    pub sdc_object_type: u8,
    pub sdc_state_at_current: StateReport,
    pub first_track_id: i64,
    pub objects_of_interest: Vec<i64>,
    pub tracks_to_predict: Vec<RequiredReport>,
    pub num_valid_states_total: usize,
    pub track_type_counts: BTreeMap<&'static str, usize>,
    pub map_feature_counts: BTreeMap<&'static str, usize>,
    pub num_map_features: usize,
    /// Points of every polyline and polygon (stop-sign positions are not polylines).
    pub total_map_points: usize,
    pub num_dynamic_map_states: usize,
    pub total_traffic_signal_lane_states: usize,
}

impl WomdReport {
    pub fn new(s: &Scenario, record: u64, offset: u64, record_bytes: usize, num_records: usize) -> Self {
        let sdc = &s.tracks[s.sdc_track_index];
        let mut track_type_counts = BTreeMap::new();
        for t in &s.tracks {
            *track_type_counts.entry(t.object_type.waymo_name()).or_insert(0) += 1;
        }
        let mut map_feature_counts = BTreeMap::new();
        for f in &s.map_features {
            *map_feature_counts.entry(f.kind.name()).or_insert(0) += 1;
        }
        WomdReport {
            record,
            offset,
            record_bytes,
            num_records,
            scenario_id: s.scenario_id.clone(),
            num_timestamps: s.timestamps_seconds.len(),
            timestamps_first_last: [
                s.timestamps_seconds[0],
                *s.timestamps_seconds.last().expect("validated: timestamps are not empty"),
            ],
            current_time_index: s.current_time_index,
            num_tracks: s.tracks.len(),
            sdc_track_index: s.sdc_track_index,
            sdc_track_id: sdc.id,
            sdc_object_type: sdc.object_type as u8,
            sdc_state_at_current: StateReport::from(&sdc.states[s.current_time_index]),
            first_track_id: s.tracks[0].id,
            objects_of_interest: s.objects_of_interest.clone(),
            tracks_to_predict: s
                .tracks_to_predict
                .iter()
                .map(|r| {
                    let t = &s.tracks[r.track_index];
                    RequiredReport {
                        track_index: r.track_index,
                        difficulty: r.difficulty.to_wire(),
                        track_id: t.id,
                        object_type: t.object_type as u8,
                        num_valid_states: t.num_valid(),
                    }
                })
                .collect(),
            num_valid_states_total: s.tracks.iter().map(|t| t.num_valid()).sum(),
            track_type_counts,
            map_feature_counts,
            num_map_features: s.map_features.len(),
            total_map_points: s
                .map_features
                .iter()
                .filter(|f| !matches!(f.kind, MapFeatureKind::StopSign(_)))
                .map(|f| f.kind.points().len())
                .sum(),
            num_dynamic_map_states: s.dynamic_map_states.len(),
            total_traffic_signal_lane_states: s.dynamic_map_states.iter().map(|d| d.lane_states.len()).sum(),
        }
    }
}

fn counts(map: &BTreeMap<&'static str, usize>) -> String {
    map.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
}

impl fmt::Display for WomdReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "record {} at byte {} ({} bytes): scenario {}",
            self.record, self.offset, self.record_bytes, self.scenario_id
        )?;
        writeln!(
            f,
            "  {} steps ({:.2} s to {:.2} s), current step {}",
            self.num_timestamps, self.timestamps_first_last[0], self.timestamps_first_last[1], self.current_time_index
        )?;
        writeln!(
            f,
            "  {} tracks ({}), {} valid states",
            self.num_tracks,
            counts(&self.track_type_counts),
            self.num_valid_states_total
        )?;
        let sdc = &self.sdc_state_at_current;
        writeln!(
            f,
            "  SDC: track {} (id {}) at ({:.2}, {:.2}) heading {:.3} rad",
            self.sdc_track_index, self.sdc_track_id, sdc.center_x, sdc.center_y, sdc.heading
        )?;
        let predict: Vec<String> = self
            .tracks_to_predict
            .iter()
            .map(|r| format!("{} (type {}, difficulty {})", r.track_id, r.object_type, r.difficulty))
            .collect();
        writeln!(f, "  to predict: {}", predict.join(", "))?;
        writeln!(f, "  objects of interest: {:?}", self.objects_of_interest)?;
        writeln!(
            f,
            "  map: {} features ({}), {} points",
            self.num_map_features,
            counts(&self.map_feature_counts),
            self.total_map_points
        )?;
        write!(
            f,
            "  signals: {} dynamic states, {} lane states",
            self.num_dynamic_map_states, self.total_traffic_signal_lane_states
        )
    }
}

#[derive(Debug, Serialize)]
pub struct Av2State {
    pub position_x: f64,
    pub position_y: f64,
    pub heading: f64,
    pub velocity_x: f64,
    pub velocity_y: f64,
    pub timestep: usize,
}

#[derive(Debug, Serialize)]
pub struct Av2MapReport {
    pub drivable_areas: usize,
    pub lane_segments: usize,
    pub pedestrian_crossings: usize,
}

/// Summary of one AV2 scenario folder.
#[derive(Debug, Serialize)]
pub struct Av2Report {
    pub num_rows: usize,
    pub num_tracks: usize,
    pub scenario_id: String,
    pub city: String,
    pub map_id: u64,
    pub focal_track_id: String,
    pub focal_rows: usize,
    pub focal_observed_rows: usize,
    /// The focal track at the current step (49) and the last step (109).
    pub focal_state_t49: Option<Av2State>,
    pub focal_state_t109: Option<Av2State>,
    pub start_timestamp: f64,
    pub end_timestamp: f64,
    pub num_timestamps: u64,
    pub tracks_per_category: BTreeMap<String, usize>,
    pub parquet_created_by: Option<String>,
    pub parquet_codecs: BTreeMap<String, String>,
    pub map_counts: Av2MapReport,
    pub num_map_features: usize,
}

impl Av2Report {
    pub fn new(a: &Av2Scenario) -> Self {
        let s = &a.scenario;
        let focal = a.track_names.iter().position(|n| *n == a.focal_track_id);
        let state_at = |step: usize| {
            let st = focal.map(|i| s.tracks[i].states[step]).filter(|st| st.valid)?;
            Some(Av2State {
                position_x: st.center_x,
                position_y: st.center_y,
                heading: f64::from(st.heading),
                velocity_x: f64::from(st.velocity_x),
                velocity_y: f64::from(st.velocity_y),
                timestep: step,
            })
        };
        let mut tracks_per_category = BTreeMap::new();
        for c in &a.track_categories {
            *tracks_per_category.entry(c.to_string()).or_insert(0) += 1;
        }
        Av2Report {
            num_rows: a.num_rows,
            num_tracks: s.tracks.len(),
            scenario_id: s.scenario_id.clone(),
            city: a.city.clone(),
            map_id: a.map_id,
            focal_track_id: a.focal_track_id.clone(),
            focal_rows: focal.map(|i| s.tracks[i].num_valid()).unwrap_or(0),
            focal_observed_rows: focal.map(|i| a.track_observed_rows[i]).unwrap_or(0),
            focal_state_t49: state_at(crate::av2::AV2_CURRENT_INDEX),
            focal_state_t109: state_at(crate::av2::AV2_STEPS - 1),
            start_timestamp: a.start_timestamp,
            end_timestamp: a.end_timestamp,
            num_timestamps: a.num_timestamps,
            tracks_per_category,
            parquet_created_by: a.parquet_created_by.clone(),
            parquet_codecs: a.parquet_codecs.iter().cloned().collect(),
            map_counts: Av2MapReport {
                drivable_areas: a.map_counts.drivable_areas,
                lane_segments: a.map_counts.lane_segments,
                pedestrian_crossings: a.map_counts.pedestrian_crossings,
            },
            num_map_features: s.map_features.len(),
        }
    }
}

impl fmt::Display for Av2Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "AV2 scenario {} ({}, map {})", self.scenario_id, self.city, self.map_id)?;
        writeln!(f, "  {} rows, {} tracks, categories {:?}", self.num_rows, self.num_tracks, self.tracks_per_category)?;
        writeln!(
            f,
            "  focal track {}: {} rows, {} observed",
            self.focal_track_id, self.focal_rows, self.focal_observed_rows
        )?;
        write!(
            f,
            "  map: {} lane segments, {} crossings, {} drivable areas -> {} features",
            self.map_counts.lane_segments,
            self.map_counts.pedestrian_crossings,
            self.map_counts.drivable_areas,
            self.num_map_features
        )
    }
}
