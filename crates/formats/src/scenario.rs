//! The project's own scenario types: one shape for WOMD and Argoverse 2 alike.
//!
//! They mirror WOMD's `Scenario` protobuf closely enough that a decoded scenario re-encodes to
//! the same logical content; Argoverse 2 scenarios are mapped onto them (see `av2`).

use serde::Serialize;

/// Which dataset a scenario came from; decides the horizon (WOMD 11 + 80 steps, AV2 50 + 60).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub enum Dataset {
    #[default]
    Womd,
    Av2,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scenario {
    pub dataset: Dataset,
    pub scenario_id: String,
    pub timestamps_seconds: Vec<f64>,
    /// Index of the "current" step: the last observed one.
    pub current_time_index: usize,
    pub sdc_track_index: usize,
    pub tracks: Vec<Track>,
    /// One entry per step, as many as there are timestamps (may be empty when unknown).
    pub dynamic_map_states: Vec<DynamicMapState>,
    pub map_features: Vec<MapFeature>,
    /// Track ids (not indices) of objects that interact.
    pub objects_of_interest: Vec<i64>,
    pub tracks_to_predict: Vec<RequiredPrediction>,
}

impl Scenario {
    pub fn num_steps(&self) -> usize {
        self.timestamps_seconds.len()
    }

    pub fn sdc_track(&self) -> Option<&Track> {
        self.tracks.get(self.sdc_track_index)
    }

    pub fn track_index_by_id(&self, id: i64) -> Option<usize> {
        self.tracks.iter().position(|t| t.id == id)
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize)]
#[repr(u8)]
pub enum ObjectType {
    #[default]
    Unset = 0,
    Vehicle = 1,
    Pedestrian = 2,
    Cyclist = 3,
    Other = 4,
}

impl ObjectType {
    /// proto2 semantics: an unknown enum value leaves the field unset.
    pub fn from_wire(value: i64) -> Self {
        match value {
            1 => ObjectType::Vehicle,
            2 => ObjectType::Pedestrian,
            3 => ObjectType::Cyclist,
            4 => ObjectType::Other,
            _ => ObjectType::Unset,
        }
    }

    /// The name Waymo's tools use (`TYPE_VEHICLE`, ...).
    pub fn waymo_name(self) -> &'static str {
        match self {
            ObjectType::Unset => "TYPE_UNSET",
            ObjectType::Vehicle => "TYPE_VEHICLE",
            ObjectType::Pedestrian => "TYPE_PEDESTRIAN",
            ObjectType::Cyclist => "TYPE_CYCLIST",
            ObjectType::Other => "TYPE_OTHER",
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Track {
    pub id: i64,
    pub object_type: ObjectType,
    /// One state per timestamp; invalid states are present with `valid == false`.
    pub states: Vec<ObjectState>,
}

impl Track {
    pub fn num_valid(&self) -> usize {
        self.states.iter().filter(|s| s.valid).count()
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ObjectState {
    pub center_x: f64,
    pub center_y: f64,
    pub center_z: f64,
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub heading: f32,
    pub velocity_x: f32,
    pub velocity_y: f32,
    pub valid: bool,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MapPoint {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl MapPoint {
    pub fn new(x: f64, y: f64, z: f64) -> Self {
        MapPoint { x, y, z }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Difficulty {
    #[default]
    None,
    Level1,
    Level2,
}

impl Difficulty {
    pub fn from_wire(value: i64) -> Self {
        match value {
            1 => Difficulty::Level1,
            2 => Difficulty::Level2,
            _ => Difficulty::None,
        }
    }

    pub fn to_wire(self) -> i64 {
        match self {
            Difficulty::None => 0,
            Difficulty::Level1 => 1,
            Difficulty::Level2 => 2,
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RequiredPrediction {
    pub track_index: usize,
    pub difficulty: Difficulty,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct DynamicMapState {
    pub lane_states: Vec<TrafficSignalLaneState>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TrafficSignalLaneState {
    /// Feature id of the controlled lane.
    pub lane: i64,
    pub state: SignalState,
    pub stop_point: MapPoint,
}

/// WOMD's traffic signal states, with their wire numbers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum SignalState {
    #[default]
    Unknown = 0,
    ArrowStop = 1,
    ArrowCaution = 2,
    ArrowGo = 3,
    Stop = 4,
    Caution = 5,
    Go = 6,
    FlashingStop = 7,
    FlashingCaution = 8,
}

impl SignalState {
    pub fn from_wire(value: i64) -> Self {
        match value {
            1 => SignalState::ArrowStop,
            2 => SignalState::ArrowCaution,
            3 => SignalState::ArrowGo,
            4 => SignalState::Stop,
            5 => SignalState::Caution,
            6 => SignalState::Go,
            7 => SignalState::FlashingStop,
            8 => SignalState::FlashingCaution,
            _ => SignalState::Unknown,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct MapFeature {
    pub id: i64,
    pub kind: MapFeatureKind,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub enum MapFeatureKind {
    /// A feature whose `feature_data` was absent or of a kind this schema does not know.
    #[default]
    Unset,
    Lane(Lane),
    RoadLine(RoadLine),
    RoadEdge(RoadEdge),
    StopSign(StopSign),
    Crosswalk(Vec<MapPoint>),
    SpeedBump(Vec<MapPoint>),
    Driveway(Vec<MapPoint>),
}

impl MapFeatureKind {
    /// The name used in WOMD's `feature_data` one-of.
    pub fn name(&self) -> &'static str {
        match self {
            MapFeatureKind::Unset => "unset",
            MapFeatureKind::Lane(_) => "lane",
            MapFeatureKind::RoadLine(_) => "road_line",
            MapFeatureKind::RoadEdge(_) => "road_edge",
            MapFeatureKind::StopSign(_) => "stop_sign",
            MapFeatureKind::Crosswalk(_) => "crosswalk",
            MapFeatureKind::SpeedBump(_) => "speed_bump",
            MapFeatureKind::Driveway(_) => "driveway",
        }
    }

    /// The feature's points: polyline, polygon, or the one stop-sign position.
    pub fn points(&self) -> &[MapPoint] {
        match self {
            MapFeatureKind::Unset => &[],
            MapFeatureKind::Lane(lane) => &lane.polyline,
            MapFeatureKind::RoadLine(line) => &line.polyline,
            MapFeatureKind::RoadEdge(edge) => &edge.polyline,
            MapFeatureKind::StopSign(sign) => std::slice::from_ref(&sign.position),
            MapFeatureKind::Crosswalk(p) | MapFeatureKind::SpeedBump(p) | MapFeatureKind::Driveway(p) => p,
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LaneType {
    #[default]
    Undefined,
    Freeway,
    SurfaceStreet,
    BikeLane,
}

impl LaneType {
    pub fn from_wire(value: i64) -> Self {
        match value {
            1 => LaneType::Freeway,
            2 => LaneType::SurfaceStreet,
            3 => LaneType::BikeLane,
            _ => LaneType::Undefined,
        }
    }

    pub fn to_wire(self) -> i64 {
        match self {
            LaneType::Undefined => 0,
            LaneType::Freeway => 1,
            LaneType::SurfaceStreet => 2,
            LaneType::BikeLane => 3,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Lane {
    pub speed_limit_mph: f64,
    pub lane_type: LaneType,
    pub interpolating: bool,
    pub polyline: Vec<MapPoint>,
    pub entry_lanes: Vec<i64>,
    pub exit_lanes: Vec<i64>,
    pub left_neighbors: Vec<LaneNeighbor>,
    pub right_neighbors: Vec<LaneNeighbor>,
    pub left_boundaries: Vec<BoundarySegment>,
    pub right_boundaries: Vec<BoundarySegment>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct LaneNeighbor {
    pub feature_id: i64,
    pub self_start_index: i64,
    pub self_end_index: i64,
    pub neighbor_start_index: i64,
    pub neighbor_end_index: i64,
    pub boundaries: Vec<BoundarySegment>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BoundarySegment {
    pub lane_start_index: i64,
    pub lane_end_index: i64,
    pub boundary_feature_id: i64,
    pub boundary_type: RoadLineType,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(u8)]
pub enum RoadLineType {
    #[default]
    Unknown = 0,
    BrokenSingleWhite = 1,
    SolidSingleWhite = 2,
    SolidDoubleWhite = 3,
    BrokenSingleYellow = 4,
    BrokenDoubleYellow = 5,
    SolidSingleYellow = 6,
    SolidDoubleYellow = 7,
    PassingDoubleYellow = 8,
}

impl RoadLineType {
    pub fn from_wire(value: i64) -> Self {
        match value {
            1 => RoadLineType::BrokenSingleWhite,
            2 => RoadLineType::SolidSingleWhite,
            3 => RoadLineType::SolidDoubleWhite,
            4 => RoadLineType::BrokenSingleYellow,
            5 => RoadLineType::BrokenDoubleYellow,
            6 => RoadLineType::SolidSingleYellow,
            7 => RoadLineType::SolidDoubleYellow,
            8 => RoadLineType::PassingDoubleYellow,
            _ => RoadLineType::Unknown,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct RoadLine {
    pub line_type: RoadLineType,
    pub polyline: Vec<MapPoint>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RoadEdgeType {
    #[default]
    Unknown,
    Boundary,
    Median,
}

impl RoadEdgeType {
    pub fn from_wire(value: i64) -> Self {
        match value {
            1 => RoadEdgeType::Boundary,
            2 => RoadEdgeType::Median,
            _ => RoadEdgeType::Unknown,
        }
    }

    pub fn to_wire(self) -> i64 {
        match self {
            RoadEdgeType::Unknown => 0,
            RoadEdgeType::Boundary => 1,
            RoadEdgeType::Median => 2,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct RoadEdge {
    pub edge_type: RoadEdgeType,
    pub polyline: Vec<MapPoint>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct StopSign {
    pub lanes: Vec<i64>,
    pub position: MapPoint,
}
