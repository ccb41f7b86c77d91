"""scenemotion.womd against what Waymo's scenario_pb2 parses from the WOMD sample
(fixtures/womd_reference.json, made by make_womd_reference.py), field by field."""
import json
import shutil

import numpy as np
import pytest

import digests
from conftest import FIXTURES
from scenemotion import waymo, womd


def our_digests(s: womd.Scenario) -> dict:
    t = s.tracks
    fields = {
        "scenario_id": np.frombuffer(s.scenario_id.encode(), np.uint8),
        "timestamps_seconds": s.timestamps_seconds,
        "current_time_index": np.array([s.current_time_index], np.int64),
        "sdc_track_index": np.array([s.sdc_track_index], np.int64),
        "tracks.id": t.id,
        "tracks.object_type": t.object_type,
        "objects_of_interest": s.objects_of_interest,
        "tracks_to_predict": s.tracks_to_predict,
        "tracks_to_predict_difficulty": s.tracks_to_predict_difficulty,
        "map_features.id": np.array([f["id"] for f in s.map_features], np.int64),
    }
    for name in ["center_x", "center_y", "center_z", "length", "width", "height", "heading", "velocity_x",
                 "velocity_y", "valid"]:
        fields[f"tracks.{name}"] = getattr(t, name)
    items = digests.Items()
    for step in s.dynamic_map_states:
        for name in ("lane", "state", "stop_point"):
            items.add(f"dynamic_map_states.{name}", step[name])
    for f in s.map_features:
        kind = f["kind"]
        items.add("map_features.kind", np.frombuffer(kind.encode(), np.uint8))
        if kind == "lane":
            items.add("map_features.lane.type", np.array([f["type"]], np.int64))
            items.add("map_features.lane.speed_limit_mph", np.array([f["speed_limit_mph"]], np.float64))
            items.add("map_features.lane.interpolating", np.array([f["interpolating"]], np.bool_))
            for name in ("polyline", "entry_lanes", "exit_lanes", "left_neighbors", "right_neighbors",
                         "left_boundaries", "right_boundaries"):
                items.add(f"map_features.lane.{name}", f[name])
        elif kind in ("road_line", "road_edge"):
            items.add(f"map_features.{kind}.type", np.array([f["type"]], np.int64))
            items.add(f"map_features.{kind}.polyline", f["polyline"])
        elif kind == "stop_sign":
            items.add("map_features.stop_sign.lane", f["lane"])
            items.add("map_features.stop_sign.position", f["position"])
        else:
            items.add(f"map_features.{kind}.polygon", f["polygon"])
    return digests.digests(fields, items.items)


def test_every_field_equals_what_scenario_pb2_parses(womd_sample):
    reference = json.loads((FIXTURES / "womd_reference.json").read_text())
    read = list(womd.scenarios(womd_sample))
    assert len(read) == reference["records"]
    ours = our_digests(read[0])
    assert sorted(ours) == sorted(reference["fields"])
    different = [name for name in reference["fields"] if ours[name] != reference["fields"][name]]
    assert not different, different
    assert read[0].tracks.center_x.shape == (len(read[0].tracks), 91)
    assert (read[0].record, read[0].offset) == (0, 0)


def test_folders_and_globs_name_the_same_shards(womd_sample, tmp_path):
    shutil.copy(womd_sample, tmp_path / "a.tfrecord-00000-of-00002")
    shutil.copy(womd_sample, tmp_path / "a.tfrecord-00001-of-00002")
    by_folder = [s.path for s in womd.scenarios(tmp_path)]
    by_glob = [s.path for s in womd.scenarios(str(tmp_path / "a.tfrecord-*"))]
    assert by_folder == by_glob and len(by_folder) == 2
    with pytest.raises(ValueError, match="no file matches"):
        womd.scenarios(str(tmp_path / "b*"))


def test_a_damaged_record_is_named_or_counted(womd_sample, tmp_path):
    data = bytearray(womd_sample.read_bytes())
    data[100] ^= 0xFF
    damaged = tmp_path / "damaged.tfrecord"
    damaged.write_bytes(bytes(data) + womd_sample.read_bytes())
    with pytest.raises(ValueError, match=r"damaged.tfrecord: record 0 at byte 0"):
        list(womd.scenarios(damaged))
    stream = womd.scenarios(damaged, skip_damaged=True)
    assert len(list(stream)) == 1 and stream.skipped == 1
    with pytest.raises(OSError, match="missing.tfrecord"):
        list(womd.scenarios(tmp_path / "missing.tfrecord"))


def test_scoring_a_scenario_is_read_predict_call(womd_sample):
    scenario = next(iter(womd.scenarios(womd_sample)))
    inputs = womd.metrics_inputs(scenario)
    m = inputs["prediction_ground_truth_indices"].shape[1]
    assert m == len(scenario.tracks_to_predict)
    # A "model" that predicts the truth for the first mode and far off for the others.
    gt = inputs["ground_truth_trajectory"][0, inputs["prediction_ground_truth_indices"][0, :, 0]]
    future = gt[:, 15::5, :2]
    prediction = np.stack([future] + [future + 50.0] * 5, 1)[None, :, :, None]
    score = np.tile(np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1], np.float32), (1, m, 1))
    result = waymo.motion_metrics(prediction, score, **inputs)
    names = waymo.metric_names()
    present = result.min_ade >= 0
    assert present.any()
    np.testing.assert_allclose(result.min_ade[present], 0.0, atol=1e-4)
    np.testing.assert_allclose(result.miss_rate[present], 0.0)
    assert set(np.array(names)[present]) <= set(names)
    # The sample is of the motion (not the interactive) split: no objects of interest.
    with pytest.raises(ValueError, match="objects_of_interest"):
        womd.metrics_inputs(scenario, joint=True)
