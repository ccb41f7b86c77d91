#!/usr/bin/env python3
"""Writes womd_reference.json: for every field of the sample scenario that
`scenemotion.womd.scenarios` gives, its shape and the SHA-256 of its values as Waymo's
`scenario_pb2` parses them (digests.py; digests, not the values: the samples are not ours to
copy).

    wod-venv/bin/python python/tests/make_womd_reference.py ../shared/data/womd/motion_data_one_scenario.tfrecord \\
        python/tests/fixtures/womd_reference.json
(the venv of make_waymo_op_fixtures.py; TensorFlow reads the TFRecord framing.)
"""
import json
import pathlib
import sys

import numpy as np
import tensorflow as tf
from waymo_open_dataset.protos import scenario_pb2

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import digests as digests_module  # noqa: E402


def points(ps) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in ps], np.float64).reshape(-1, 3)


def reference(s: scenario_pb2.Scenario) -> dict:
    fields = {
        "scenario_id": np.frombuffer(s.scenario_id.encode(), np.uint8),
        "timestamps_seconds": np.array(s.timestamps_seconds, np.float64),
        "current_time_index": np.array([s.current_time_index], np.int64),
        "sdc_track_index": np.array([s.sdc_track_index], np.int64),
        "tracks.id": np.array([t.id for t in s.tracks], np.int64),
        "tracks.object_type": np.array([t.object_type for t in s.tracks], np.int64),
        "objects_of_interest": np.array(s.objects_of_interest, np.int64),
        "tracks_to_predict": np.array([r.track_index for r in s.tracks_to_predict], np.int64),
        "tracks_to_predict_difficulty": np.array([r.difficulty for r in s.tracks_to_predict], np.int64),
        "map_features.id": np.array([f.id for f in s.map_features], np.int64),
    }
    for name, dtype in [("center_x", np.float64), ("center_y", np.float64), ("center_z", np.float64),
                        ("length", np.float32), ("width", np.float32), ("height", np.float32),
                        ("heading", np.float32), ("velocity_x", np.float32), ("velocity_y", np.float32),
                        ("valid", np.bool_)]:
        fields[f"tracks.{name}"] = np.array([[getattr(st, name) for st in t.states] for t in s.tracks], dtype)
    dynamic = digests_module.Items()
    for step in s.dynamic_map_states:
        dynamic.add("dynamic_map_states.lane", np.array([l.lane for l in step.lane_states], np.int64))
        dynamic.add("dynamic_map_states.state", np.array([l.state for l in step.lane_states], np.int64))
        dynamic.add("dynamic_map_states.stop_point", points([l.stop_point for l in step.lane_states]))
    features = digests_module.Items()
    for f in s.map_features:
        kind = f.WhichOneof("feature_data")
        features.add("map_features.kind", np.frombuffer(kind.encode(), np.uint8))
        data = getattr(f, kind)
        if kind == "lane":
            features.add("map_features.lane.type", np.array([data.type], np.int64))
            features.add("map_features.lane.speed_limit_mph", np.array([data.speed_limit_mph], np.float64))
            features.add("map_features.lane.interpolating", np.array([data.interpolating], np.bool_))
            features.add("map_features.lane.polyline", points(data.polyline))
            features.add("map_features.lane.entry_lanes", np.array(data.entry_lanes, np.int64))
            features.add("map_features.lane.exit_lanes", np.array(data.exit_lanes, np.int64))
            for side in ("left", "right"):
                n = getattr(data, f"{side}_neighbors")
                features.add(f"map_features.lane.{side}_neighbors", np.array(
                    [[x.feature_id, x.self_start_index, x.self_end_index, x.neighbor_start_index, x.neighbor_end_index]
                     for x in n], np.int64).reshape(-1, 5))
                b = getattr(data, f"{side}_boundaries")
                features.add(f"map_features.lane.{side}_boundaries", np.array(
                    [[x.lane_start_index, x.lane_end_index, x.boundary_feature_id, x.boundary_type] for x in b],
                    np.int64).reshape(-1, 4))
        elif kind in ("road_line", "road_edge"):
            features.add(f"map_features.{kind}.type", np.array([data.type], np.int64))
            features.add(f"map_features.{kind}.polyline", points(data.polyline))
        elif kind == "stop_sign":
            features.add("map_features.stop_sign.lane", np.array(data.lane, np.int64))
            features.add("map_features.stop_sign.position", points([data.position]))
        else:
            features.add(f"map_features.{kind}.polygon", points(data.polygon))
    return digests_module.digests(fields, {**dynamic.items, **features.items})


def main(shard, out):
    records = list(tf.data.TFRecordDataset(shard).as_numpy_iterator())
    scenario = scenario_pb2.Scenario.FromString(records[0])
    result = {"records": len(records), "fields": reference(scenario)}
    with open(out, "w") as f:
        json.dump(result, f, indent=1, sort_keys=True)
    print(f"{len(result['fields'])} fields of {scenario.scenario_id}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
