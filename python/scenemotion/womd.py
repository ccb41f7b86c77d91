"""The scenarios of the Waymo Open Motion Dataset, read from its TFRecord shards without
TensorFlow or protobuf, as NumPy arrays named as in `scenario.proto`.

    from scenemotion import womd
    for scenario in womd.scenarios("/data/womd/validation"):
        scenario.tracks.center_x      # [tracks, 91] float64
        scenario.tracks_to_predict    # indices into the tracks
"""
from __future__ import annotations

import glob
import os
from typing import Iterable, Iterator, List, Union

import numpy as np

from . import _native

#: scenario.proto's Track.ObjectType.
TYPE_UNSET, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER = range(5)


class Tracks:
    """The tracks of a scenario: `id` [A], `object_type` [A], and one [A, steps] array per
    field of `ObjectState` (`center_x`, `center_y`, `center_z`, `length`, `width`, `height`,
    `heading`, `velocity_x`, `velocity_y`, `valid`)."""

    def __init__(self, arrays: dict):
        self.__dict__.update(arrays)

    def __len__(self) -> int:
        return len(self.id)

    def __repr__(self) -> str:
        return f"Tracks({len(self)} tracks, {self.valid.shape[1]} steps)"


class Scenario:
    """One scenario: `scenario_id`, `timestamps_seconds`, `current_time_index`,
    `sdc_track_index`, `tracks` (a `Tracks`), `objects_of_interest` (track ids),
    `tracks_to_predict` (track indices) and `tracks_to_predict_difficulty`,
    `dynamic_map_states` (one dict a step: `lane`, `state`, `stop_point` [L, 3]) and
    `map_features` (one dict each: `id`, `kind` and the kind's fields, its points as `polyline`,
    `polygon` or `position` [P, 3]); `path`, `record` and `offset` say where it was read."""

    def __init__(self, fields: dict, path: str):
        fields = dict(fields)
        self.tracks = Tracks(fields.pop("tracks"))
        self.__dict__.update(fields)
        self.path = path

    def __repr__(self) -> str:
        return f"Scenario({self.scenario_id!r}, {len(self.tracks)} tracks, {len(self.map_features)} map features)"


def _files(paths) -> List[str]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files: List[str] = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            found = sorted(os.path.join(p, f) for f in os.listdir(p) if ".tfrecord" in f)
            if not found:
                raise ValueError(f"{p}: a folder without TFRecord shards (files named *.tfrecord*)")
            files.extend(found)
        elif glob.has_magic(p):
            found = sorted(glob.glob(p))
            if not found:
                raise ValueError(f"{p}: no file matches")
            files.extend(found)
        else:
            files.append(p)
    return files


class ScenarioStream:
    """An iterator over the scenarios of several shards; `skipped` counts the damaged records
    passed over (with `skip_damaged=True`)."""

    def __init__(self, paths, skip_damaged: bool):
        self._files = _files(paths)
        self._skip = skip_damaged
        self.skipped = 0

    def __iter__(self) -> Iterator[Scenario]:
        for path in self._files:
            reader = _native.ScenarioFile(path)
            while True:
                try:
                    fields = next(reader)
                except StopIteration:
                    break
                except ValueError:
                    if not self._skip:
                        raise
                    self.skipped += 1
                    continue
                yield Scenario(fields, path)


def scenarios(paths: Union[str, os.PathLike, Iterable[Union[str, os.PathLike]]], skip_damaged: bool = False) -> ScenarioStream:
    """The scenarios of `paths` (TFRecord shards, folders of them, or globs), in order.

    A damaged record raises ValueError naming the file, the record and its byte offset; with
    `skip_damaged=True` it is passed over and counted in the stream's `skipped`."""
    return ScenarioStream(paths, skip_damaged)


def metrics_inputs(scenario: Scenario, joint: bool = False) -> dict:
    """The ground-truth arguments of `scenemotion.waymo.motion_metrics` for one scenario, as a
    batch of one: `ground_truth_trajectory` [1, A, 91, 7], `ground_truth_is_valid` [1, A, 91],
    `object_type` [1, A], `object_id` [1, A], `scenario_id` [1], and the predictions' agents:
    the tracks to predict, one a prediction (`prediction_ground_truth_indices` [1, M, 1]), or
    with `joint=True` the objects of interest together ([1, 1, 2]).

    Scoring a model is then: predict `prediction_trajectory` [1, M, K, N, 16, 2] for those
    agents (in this order) and `prediction_score` [1, M, K], and call `motion_metrics` with
    both and `**metrics_inputs(scenario)`."""
    t = scenario.tracks
    gt = np.stack([t.center_x, t.center_y, t.length, t.width, t.heading, t.velocity_x, t.velocity_y], -1)
    if gt.shape[1] != _native.TRACK_STEPS:
        raise ValueError(f"scenario {scenario.scenario_id}: {gt.shape[1]} steps where WOMD's {_native.TRACK_STEPS} were expected")
    if joint:
        ids = list(t.id)
        missing = [i for i in scenario.objects_of_interest if i not in ids]
        if missing or len(scenario.objects_of_interest) != 2:
            raise ValueError(
                f"scenario {scenario.scenario_id}: objects_of_interest {list(scenario.objects_of_interest)} are not two of its tracks"
            )
        indices = np.array([[[ids.index(i) for i in scenario.objects_of_interest]]], np.int64)
    else:
        indices = np.asarray(scenario.tracks_to_predict, np.int64).reshape(1, -1, 1)
    return {
        "ground_truth_trajectory": gt[None].astype(np.float32),
        "ground_truth_is_valid": t.valid[None],
        "prediction_ground_truth_indices": indices,
        "prediction_ground_truth_indices_mask": np.ones(indices.shape, bool),
        "object_type": t.object_type[None],
        "object_id": t.id[None],
        "scenario_id": np.array([scenario.scenario_id]),
    }
