//! WOMD `Scenario` protobuf: a hand-written decoder and encoder over the field numbers of
//! `DATA.md`. Packed and unpacked repeated scalars are both accepted; unknown fields are skipped.

use crate::error::{DecodeError, DecodeErrorKind};
use crate::scenario::*;
use crate::wire::{Reader, WireType, Writer};

type Result<T> = std::result::Result<T, DecodeError>;

/// Decodes and validates one Scenario record.
pub fn decode_scenario(bytes: &[u8]) -> Result<Scenario> {
    let scenario = decode_unchecked(bytes)?;
    validate(&scenario)?;
    Ok(scenario)
}

fn decode_unchecked(bytes: &[u8]) -> Result<Scenario> {
    let mut r = Reader::new(bytes);
    let mut s = Scenario::default();
    let mut current_time_index = 0i64;
    let mut sdc_track_index = 0i64;
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => r
                .repeated_f64(wt, &mut s.timestamps_seconds)
                .map_err(|e| DecodeError::from(e).within("timestamps_seconds"))?,
            2 => {
                let index = s.tracks.len();
                r.expect(wt, WireType::Len)?;
                let track = decode_track(r.nested()?, s.timestamps_seconds.len())
                    .map_err(|e| e.within_index("tracks", index))?;
                s.tracks.push(track);
            }
            4 => r
                .repeated_int(wt, &mut s.objects_of_interest)
                .map_err(|e| DecodeError::from(e).within("objects_of_interest"))?,
            5 => {
                r.expect(wt, WireType::Len)?;
                s.scenario_id = r.string().map_err(|e| DecodeError::from(e).within("scenario_id"))?;
            }
            6 => sdc_track_index = r.int(wt).map_err(|e| DecodeError::from(e).within("sdc_track_index"))?,
            7 => {
                let index = s.dynamic_map_states.len();
                r.expect(wt, WireType::Len)?;
                let state =
                    decode_dynamic_state(r.nested()?).map_err(|e| e.within_index("dynamic_map_states", index))?;
                s.dynamic_map_states.push(state);
            }
            8 => {
                let index = s.map_features.len();
                r.expect(wt, WireType::Len)?;
                let feature = decode_map_feature(r.nested()?).map_err(|e| e.within_index("map_features", index))?;
                s.map_features.push(feature);
            }
            10 => current_time_index = r.int(wt).map_err(|e| DecodeError::from(e).within("current_time_index"))?,
            11 => {
                let index = s.tracks_to_predict.len();
                r.expect(wt, WireType::Len)?;
                let required = decode_required(r.nested()?).map_err(|e| e.within_index("tracks_to_predict", index))?;
                s.tracks_to_predict.push(required);
            }
            _ => r.skip(wt)?,
        }
    }
    s.current_time_index = to_index(current_time_index, s.timestamps_seconds.len(), "current_time_index")?;
    s.sdc_track_index = to_index(sdc_track_index, s.tracks.len(), "sdc_track_index")?;
    Ok(s)
}

fn to_index(value: i64, len: usize, field: &str) -> Result<usize> {
    usize::try_from(value)
        .ok()
        .filter(|&i| i < len)
        .ok_or_else(|| DecodeError::new(field, DecodeErrorKind::OutOfRange { index: value, len }))
}

fn decode_track(mut r: Reader<'_>, expected_states: usize) -> Result<Track> {
    let mut track = Track { states: Vec::with_capacity(expected_states), ..Track::default() };
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => track.id = r.int(wt).map_err(|e| DecodeError::from(e).within("id"))?,
            2 => {
                track.object_type =
                    ObjectType::from_wire(r.int(wt).map_err(|e| DecodeError::from(e).within("object_type"))?)
            }
            3 => {
                let index = track.states.len();
                r.expect(wt, WireType::Len)?;
                let state = decode_state(r.nested()?).map_err(|e| e.within_index("states", index))?;
                track.states.push(state);
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(track)
}

#[inline]
fn decode_state(mut r: Reader<'_>) -> Result<ObjectState> {
    let mut s = ObjectState::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            2 => s.center_x = r.f64(wt)?,
            3 => s.center_y = r.f64(wt)?,
            4 => s.center_z = r.f64(wt)?,
            5 => s.length = r.f32(wt)?,
            6 => s.width = r.f32(wt)?,
            7 => s.height = r.f32(wt)?,
            8 => s.heading = r.f32(wt)?,
            9 => s.velocity_x = r.f32(wt)?,
            10 => s.velocity_y = r.f32(wt)?,
            11 => s.valid = r.bool(wt)?,
            _ => r.skip(wt)?,
        }
    }
    Ok(s)
}

fn decode_point(mut r: Reader<'_>) -> Result<MapPoint> {
    let mut p = MapPoint::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => p.x = r.f64(wt)?,
            2 => p.y = r.f64(wt)?,
            3 => p.z = r.f64(wt)?,
            _ => r.skip(wt)?,
        }
    }
    Ok(p)
}

fn push_point(r: &mut Reader<'_>, wt: WireType, points: &mut Vec<MapPoint>, name: &str) -> Result<()> {
    let index = points.len();
    r.expect(wt, WireType::Len)?;
    let point = decode_point(r.nested()?).map_err(|e| e.within_index(name, index))?;
    points.push(point);
    Ok(())
}

fn decode_dynamic_state(mut r: Reader<'_>) -> Result<DynamicMapState> {
    let mut state = DynamicMapState::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => {
                let index = state.lane_states.len();
                r.expect(wt, WireType::Len)?;
                let lane_state = decode_lane_state(r.nested()?).map_err(|e| e.within_index("lane_states", index))?;
                state.lane_states.push(lane_state);
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(state)
}

fn decode_lane_state(mut r: Reader<'_>) -> Result<TrafficSignalLaneState> {
    let mut s = TrafficSignalLaneState::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => s.lane = r.int(wt)?,
            2 => s.state = SignalState::from_wire(r.int(wt)?),
            3 => {
                r.expect(wt, WireType::Len)?;
                s.stop_point = decode_point(r.nested()?).map_err(|e| e.within("stop_point"))?;
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(s)
}

fn decode_required(mut r: Reader<'_>) -> Result<RequiredPrediction> {
    let mut track_index = 0i64;
    let mut difficulty = Difficulty::None;
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => track_index = r.int(wt)?,
            2 => difficulty = Difficulty::from_wire(r.int(wt)?),
            _ => r.skip(wt)?,
        }
    }
    // Range-checked against the track count in `validate`, once all tracks are known.
    let track_index = usize::try_from(track_index)
        .map_err(|_| DecodeError::new("track_index", DecodeErrorKind::OutOfRange { index: track_index, len: 0 }))?;
    Ok(RequiredPrediction { track_index, difficulty })
}

fn decode_map_feature(mut r: Reader<'_>) -> Result<MapFeature> {
    let mut id = 0;
    let mut kind = MapFeatureKind::Unset;
    while let Some((field, wt)) = r.key()? {
        if field != 1 && matches!(field, 3..=5 | 7..=10) {
            r.expect(wt, WireType::Len)?;
        }
        match field {
            1 => id = r.int(wt)?,
            3 => kind = MapFeatureKind::Lane(decode_lane(r.nested()?).map_err(|e| e.within("lane"))?),
            4 => kind = MapFeatureKind::RoadLine(decode_road_line(r.nested()?).map_err(|e| e.within("road_line"))?),
            5 => kind = MapFeatureKind::RoadEdge(decode_road_edge(r.nested()?).map_err(|e| e.within("road_edge"))?),
            7 => kind = MapFeatureKind::StopSign(decode_stop_sign(r.nested()?).map_err(|e| e.within("stop_sign"))?),
            8 => kind = MapFeatureKind::Crosswalk(decode_polygon(r.nested()?).map_err(|e| e.within("crosswalk"))?),
            9 => kind = MapFeatureKind::SpeedBump(decode_polygon(r.nested()?).map_err(|e| e.within("speed_bump"))?),
            10 => kind = MapFeatureKind::Driveway(decode_polygon(r.nested()?).map_err(|e| e.within("driveway"))?),
            _ => r.skip(wt)?,
        }
    }
    Ok(MapFeature { id, kind })
}

fn decode_lane(mut r: Reader<'_>) -> Result<Lane> {
    let mut lane = Lane::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => lane.speed_limit_mph = r.f64(wt)?,
            2 => lane.lane_type = LaneType::from_wire(r.int(wt)?),
            3 => lane.interpolating = r.bool(wt)?,
            8 => push_point(&mut r, wt, &mut lane.polyline, "polyline")?,
            9 => r.repeated_int(wt, &mut lane.entry_lanes)?,
            10 => r.repeated_int(wt, &mut lane.exit_lanes)?,
            11 | 12 => {
                r.expect(wt, WireType::Len)?;
                let (list, name) = if field == 11 {
                    (&mut lane.left_neighbors, "left_neighbors")
                } else {
                    (&mut lane.right_neighbors, "right_neighbors")
                };
                let index = list.len();
                list.push(decode_neighbor(r.nested()?).map_err(|e| e.within_index(name, index))?);
            }
            13 | 14 => {
                r.expect(wt, WireType::Len)?;
                let (list, name) = if field == 13 {
                    (&mut lane.left_boundaries, "left_boundaries")
                } else {
                    (&mut lane.right_boundaries, "right_boundaries")
                };
                let index = list.len();
                list.push(decode_boundary(r.nested()?).map_err(|e| e.within_index(name, index))?);
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(lane)
}

fn decode_neighbor(mut r: Reader<'_>) -> Result<LaneNeighbor> {
    let mut n = LaneNeighbor::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => n.feature_id = r.int(wt)?,
            2 => n.self_start_index = r.int(wt)?,
            3 => n.self_end_index = r.int(wt)?,
            4 => n.neighbor_start_index = r.int(wt)?,
            5 => n.neighbor_end_index = r.int(wt)?,
            6 => {
                r.expect(wt, WireType::Len)?;
                let index = n.boundaries.len();
                n.boundaries.push(decode_boundary(r.nested()?).map_err(|e| e.within_index("boundaries", index))?);
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(n)
}

fn decode_boundary(mut r: Reader<'_>) -> Result<BoundarySegment> {
    let mut b = BoundarySegment::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => b.lane_start_index = r.int(wt)?,
            2 => b.lane_end_index = r.int(wt)?,
            3 => b.boundary_feature_id = r.int(wt)?,
            4 => b.boundary_type = RoadLineType::from_wire(r.int(wt)?),
            _ => r.skip(wt)?,
        }
    }
    Ok(b)
}

fn decode_road_line(mut r: Reader<'_>) -> Result<RoadLine> {
    let mut line = RoadLine::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => line.line_type = RoadLineType::from_wire(r.int(wt)?),
            2 => push_point(&mut r, wt, &mut line.polyline, "polyline")?,
            _ => r.skip(wt)?,
        }
    }
    Ok(line)
}

fn decode_road_edge(mut r: Reader<'_>) -> Result<RoadEdge> {
    let mut edge = RoadEdge::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => edge.edge_type = RoadEdgeType::from_wire(r.int(wt)?),
            2 => push_point(&mut r, wt, &mut edge.polyline, "polyline")?,
            _ => r.skip(wt)?,
        }
    }
    Ok(edge)
}

fn decode_stop_sign(mut r: Reader<'_>) -> Result<StopSign> {
    let mut sign = StopSign::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => r.repeated_int(wt, &mut sign.lanes)?,
            2 => {
                r.expect(wt, WireType::Len)?;
                sign.position = decode_point(r.nested()?).map_err(|e| e.within("position"))?;
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(sign)
}

fn decode_polygon(mut r: Reader<'_>) -> Result<Vec<MapPoint>> {
    let mut polygon = Vec::new();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => push_point(&mut r, wt, &mut polygon, "polygon")?,
            _ => r.skip(wt)?,
        }
    }
    Ok(polygon)
}

/// Checks what the decoder cannot check field by field: counts, ranges and finite values.
pub fn validate(s: &Scenario) -> Result<()> {
    let steps = s.timestamps_seconds.len();
    if steps == 0 {
        return Err(DecodeError::new("timestamps_seconds", DecodeErrorKind::NoTimestamps));
    }
    for (i, &t) in s.timestamps_seconds.iter().enumerate() {
        finite(t).map_err(|e| e.within_index("timestamps_seconds", i))?;
    }
    if s.tracks.is_empty() {
        return Err(DecodeError::new("tracks", DecodeErrorKind::NoTracks));
    }
    to_index(s.current_time_index as i64, steps, "current_time_index")?;
    to_index(s.sdc_track_index as i64, s.tracks.len(), "sdc_track_index")?;
    for (i, track) in s.tracks.iter().enumerate() {
        validate_track(track, steps).map_err(|e| e.within_index("tracks", i))?;
    }
    for (i, required) in s.tracks_to_predict.iter().enumerate() {
        to_index(required.track_index as i64, s.tracks.len(), "track_index")
            .map_err(|e| e.within_index("tracks_to_predict", i))?;
    }
    for (i, feature) in s.map_features.iter().enumerate() {
        if let MapFeatureKind::Lane(lane) = &feature.kind {
            finite(lane.speed_limit_mph)
                .map_err(|e| e.within("lane.speed_limit_mph").within_index("map_features", i))?;
        }
        for (j, p) in feature.kind.points().iter().enumerate() {
            finite_point(p).map_err(|e| e.within_index("points", j).within_index("map_features", i))?;
        }
    }
    for (i, state) in s.dynamic_map_states.iter().enumerate() {
        for (j, lane) in state.lane_states.iter().enumerate() {
            finite_point(&lane.stop_point).map_err(|e| {
                e.within("stop_point").within_index("lane_states", j).within_index("dynamic_map_states", i)
            })?;
        }
    }
    Ok(())
}

fn validate_track(track: &Track, steps: usize) -> Result<()> {
    if track.states.len() != steps {
        return Err(DecodeError::new(
            "states",
            DecodeErrorKind::StateCount { states: track.states.len(), timestamps: steps },
        ));
    }
    for (i, st) in track.states.iter().enumerate() {
        let values = [
            ("center_x", st.center_x),
            ("center_y", st.center_y),
            ("center_z", st.center_z),
            ("length", f64::from(st.length)),
            ("width", f64::from(st.width)),
            ("height", f64::from(st.height)),
            ("heading", f64::from(st.heading)),
            ("velocity_x", f64::from(st.velocity_x)),
            ("velocity_y", f64::from(st.velocity_y)),
        ];
        for (name, value) in values {
            finite(value).map_err(|e| e.within(name).within_index("states", i))?;
        }
    }
    Ok(())
}

fn finite(value: f64) -> Result<()> {
    if value.is_finite() { Ok(()) } else { Err(DecodeError::new("", DecodeErrorKind::NonFinite { value })) }
}

fn finite_point(p: &MapPoint) -> Result<()> {
    finite(p.x).map_err(|e| e.within("x"))?;
    finite(p.y).map_err(|e| e.within("y"))?;
    finite(p.z).map_err(|e| e.within("z"))
}

/// The top-level counts of a Scenario, read without decoding tracks or map features.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ScenarioSummary {
    pub scenario_id: String,
    pub num_tracks: u32,
    pub num_tracks_to_predict: u32,
    pub num_map_features: u32,
}

pub fn decode_summary(bytes: &[u8]) -> Result<ScenarioSummary> {
    let mut r = Reader::new(bytes);
    let mut summary = ScenarioSummary::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            2 => summary.num_tracks += 1,
            5 => {
                r.expect(wt, WireType::Len)?;
                summary.scenario_id = r.string().map_err(|e| DecodeError::from(e).within("scenario_id"))?;
                continue;
            }
            8 => summary.num_map_features += 1,
            11 => summary.num_tracks_to_predict += 1,
            _ => {}
        }
        r.skip(wt)?;
    }
    Ok(summary)
}

/// Encodes a scenario. Fields go out in field-number order with repeated scalars packed, so
/// the bytes depend only on the scenario: encoding a decoded encoding gives the same bytes.
pub fn encode_scenario(s: &Scenario) -> Vec<u8> {
    let mut w = Writer::new();
    w.packed_f64(1, &s.timestamps_seconds);
    for track in &s.tracks {
        w.message(2, |w| encode_track(w, track));
    }
    w.packed_int(4, &s.objects_of_interest);
    w.bytes(5, s.scenario_id.as_bytes());
    w.int(6, s.sdc_track_index as i64);
    for state in &s.dynamic_map_states {
        w.message(7, |w| {
            for lane in &state.lane_states {
                w.message(1, |w| {
                    w.int(1, lane.lane);
                    w.int(2, lane.state as i64);
                    w.message(3, |w| encode_point(w, &lane.stop_point));
                });
            }
        });
    }
    for feature in &s.map_features {
        w.message(8, |w| encode_map_feature(w, feature));
    }
    w.int(10, s.current_time_index as i64);
    for required in &s.tracks_to_predict {
        w.message(11, |w| {
            w.int(1, required.track_index as i64);
            w.int(2, required.difficulty.to_wire());
        });
    }
    w.buf
}

fn encode_track(w: &mut Writer, track: &Track) {
    w.int(1, track.id);
    w.int(2, track.object_type as i64);
    for st in &track.states {
        w.message(3, |w| {
            w.f64(2, st.center_x);
            w.f64(3, st.center_y);
            w.f64(4, st.center_z);
            w.f32(5, st.length);
            w.f32(6, st.width);
            w.f32(7, st.height);
            w.f32(8, st.heading);
            w.f32(9, st.velocity_x);
            w.f32(10, st.velocity_y);
            w.bool(11, st.valid);
        });
    }
}

fn encode_point(w: &mut Writer, p: &MapPoint) {
    w.f64(1, p.x);
    w.f64(2, p.y);
    w.f64(3, p.z);
}

fn encode_points(w: &mut Writer, field: u32, points: &[MapPoint]) {
    for p in points {
        w.message(field, |w| encode_point(w, p));
    }
}

fn encode_boundary(w: &mut Writer, b: &BoundarySegment) {
    w.int(1, b.lane_start_index);
    w.int(2, b.lane_end_index);
    w.int(3, b.boundary_feature_id);
    w.int(4, b.boundary_type as i64);
}

fn encode_map_feature(w: &mut Writer, feature: &MapFeature) {
    w.int(1, feature.id);
    match &feature.kind {
        MapFeatureKind::Unset => {}
        MapFeatureKind::Lane(lane) => w.message(3, |w| {
            w.f64(1, lane.speed_limit_mph);
            w.int(2, lane.lane_type.to_wire());
            w.bool(3, lane.interpolating);
            encode_points(w, 8, &lane.polyline);
            w.packed_int(9, &lane.entry_lanes);
            w.packed_int(10, &lane.exit_lanes);
            for (field, neighbors) in [(11, &lane.left_neighbors), (12, &lane.right_neighbors)] {
                for n in neighbors {
                    w.message(field, |w| {
                        w.int(1, n.feature_id);
                        w.int(2, n.self_start_index);
                        w.int(3, n.self_end_index);
                        w.int(4, n.neighbor_start_index);
                        w.int(5, n.neighbor_end_index);
                        for b in &n.boundaries {
                            w.message(6, |w| encode_boundary(w, b));
                        }
                    });
                }
            }
            for (field, boundaries) in [(13, &lane.left_boundaries), (14, &lane.right_boundaries)] {
                for b in boundaries {
                    w.message(field, |w| encode_boundary(w, b));
                }
            }
        }),
        MapFeatureKind::RoadLine(line) => w.message(4, |w| {
            w.int(1, line.line_type as i64);
            encode_points(w, 2, &line.polyline);
        }),
        MapFeatureKind::RoadEdge(edge) => w.message(5, |w| {
            w.int(1, edge.edge_type.to_wire());
            encode_points(w, 2, &edge.polyline);
        }),
        MapFeatureKind::StopSign(sign) => w.message(7, |w| {
            w.packed_int(1, &sign.lanes);
            w.message(2, |w| encode_point(w, &sign.position));
        }),
        MapFeatureKind::Crosswalk(polygon) => w.message(8, |w| encode_points(w, 1, polygon)),
        MapFeatureKind::SpeedBump(polygon) => w.message(9, |w| encode_points(w, 1, polygon)),
        MapFeatureKind::Driveway(polygon) => w.message(10, |w| encode_points(w, 1, polygon)),
    }
}

/// Where a decoded scenario came from.
#[derive(Clone, Debug)]
pub struct RecordLocation {
    pub record: u64,
    pub offset: u64,
    pub bytes: usize,
}

/// Decodes the scenarios of one TFRecord shard in order. After an error, `next` goes on with
/// the following record, so a caller that skips corrupt records just keeps calling it.
pub struct ScenarioReader {
    records: crate::tfrecord::RecordReader<std::io::BufReader<std::fs::File>>,
}

impl ScenarioReader {
    pub fn open(path: &std::path::Path) -> std::result::Result<Self, crate::FormatError> {
        Ok(ScenarioReader { records: crate::tfrecord::RecordReader::open(path)? })
    }
}

impl Iterator for ScenarioReader {
    type Item = std::result::Result<(RecordLocation, Scenario), crate::FormatError>;

    fn next(&mut self) -> Option<Self::Item> {
        let record = match self.records.next()? {
            Ok(record) => record,
            Err(e) => return Some(Err(e)),
        };
        let location = RecordLocation { record: record.index, offset: record.offset, bytes: record.data.len() };
        Some(decode_scenario(record.data).map(|s| (location.clone(), s)).map_err(|e| crate::FormatError::Record {
            path: self.records.path().to_owned(),
            record: location.record,
            offset: location.offset,
            kind: crate::RecordErrorKind::Decode(e),
        }))
    }
}
