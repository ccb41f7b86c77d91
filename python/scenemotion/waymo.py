"""The official Waymo motion metrics, called as Waymo's TensorFlow op is called.

Replace
    from waymo_open_dataset.metrics.ops import py_metrics_ops
    out = py_metrics_ops.motion_metrics(...)
with
    from scenemotion import waymo
    out = waymo.motion_metrics(...)

The arguments, their names, shapes, dtypes and order are the op's; the result is the op's five
arrays (min_ade, min_fde, miss_rate, overlap_rate, mean_average_precision), one value per
breakdown in `metric_names()` order, and soft mAP as a sixth.
"""
from __future__ import annotations

import math
import re
from typing import Dict, NamedTuple, Optional, Sequence, Union

import numpy as np

from . import _native

#: The challenge's MotionMetricsConfig, field by field (waymo_open_dataset/protos/motion_metrics.proto).
CHALLENGE_CONFIG = {
    "track_steps_per_second": 10,
    "prediction_steps_per_second": 2,
    "track_history_samples": 10,
    "track_future_samples": 80,
    "speed_lower_bound": 1.4,
    "speed_upper_bound": 11.0,
    "speed_scale_lower": 0.5,
    "speed_scale_upper": 1.0,
    "step_configurations": [
        {"measurement_step": 5, "lateral_miss_threshold": 1.0, "longitudinal_miss_threshold": 2.0},
        {"measurement_step": 9, "lateral_miss_threshold": 1.8, "longitudinal_miss_threshold": 3.6},
        {"measurement_step": 15, "lateral_miss_threshold": 3.0, "longitudinal_miss_threshold": 6.0},
    ],
    "max_predictions": 6,
}

# Field numbers and kinds of MotionMetricsConfig and its StepConfiguration.
_FIELDS = {
    1: ("track_steps_per_second", "int"),
    2: ("prediction_steps_per_second", "int"),
    3: ("track_history_samples", "int"),
    4: ("track_future_samples", "int"),
    5: ("speed_lower_bound", "float"),
    6: ("speed_upper_bound", "float"),
    7: ("speed_scale_lower", "float"),
    8: ("speed_scale_upper", "float"),
    9: ("step_configurations", "message"),
    10: ("max_predictions", "int"),
}
_STEP_FIELDS = {
    1: ("measurement_step", "int"),
    2: ("lateral_miss_threshold", "float"),
    3: ("longitudinal_miss_threshold", "float"),
}
_PROTO_DEFAULTS = {name: 0 for name, _ in _FIELDS.values()}


class MotionMetricsResult(NamedTuple):
    """The op's five outputs and soft mAP, each [number of breakdowns]."""

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss_rate: np.ndarray
    overlap_rate: np.ndarray
    mean_average_precision: np.ndarray
    soft_mean_average_precision: np.ndarray


def _varint(data: bytes, at: int):
    value = shift = 0
    while True:
        if at >= len(data):
            raise ValueError("config: the serialized MotionMetricsConfig ends inside a varint")
        byte = data[at]
        at += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, at
        if shift > 63:
            raise ValueError("config: a varint of the serialized MotionMetricsConfig is too long")


def _decode(data: bytes, fields, what: str) -> dict:
    out: dict = {}
    at = 0
    while at < len(data):
        key, at = _varint(data, at)
        number, wire = key >> 3, key & 7
        if number not in fields:
            raise ValueError(f"config: {what} has a field number {number} that MotionMetricsConfig does not define")
        name, kind = fields[number]
        if wire == 0:
            value, at = _varint(data, at)
            if value >= 1 << 63:
                value -= 1 << 64
        elif wire == 5:
            if at + 4 > len(data):
                raise ValueError(f"config: {what}.{name} runs past the end")
            value = float(np.frombuffer(data[at:at + 4], "<f4")[0])
            at += 4
        elif wire == 2:
            length, at = _varint(data, at)
            if at + length > len(data):
                raise ValueError(f"config: {what}.{name} runs past the end")
            value = data[at:at + length]
            at += length
        else:
            raise ValueError(f"config: {what}.{name} has wire type {wire}, not one MotionMetricsConfig uses")
        if kind == "message":
            if wire != 2:
                raise ValueError(f"config: {what}.{name} is not a message")
            out.setdefault(name, []).append(_decode(value, _STEP_FIELDS, name))
        elif kind == "float" and wire != 5 or kind == "int" and wire != 0:
            raise ValueError(f"config: {what}.{name} has wire type {wire}, not that of a {kind}")
        else:
            out[name] = value
    return out


def _parse_text(text: str) -> dict:
    """The protobuf text format of a MotionMetricsConfig (what `text_format.Parse` reads)."""
    tokens = re.findall(r"[A-Za-z_][A-Za-z0-9_]*|[-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?|[{}:]|#[^\n]*|\S", text)
    tokens = [t for t in tokens if not t.startswith("#")]
    names = {name: kind for name, kind in _FIELDS.values()}
    step_names = {name: kind for name, kind in _STEP_FIELDS.values()}

    def block(at: int, known: dict, what: str, closing: bool):
        out: dict = {}
        while at < len(tokens):
            token = tokens[at]
            if token == "}":
                if not closing:
                    raise ValueError("config: an unmatched `}` in the text format")
                return out, at + 1
            if token not in known:
                raise ValueError(f"config: {what} has no field {token!r}")
            kind = known[token]
            at += 1
            if at < len(tokens) and tokens[at] == ":":
                at += 1
            if kind == "message":
                if at >= len(tokens) or tokens[at] != "{":
                    raise ValueError(f"config: {token} must be followed by {{")
                value, at = block(at + 1, step_names, token, True)
                out.setdefault(token, []).append(value)
            else:
                if at >= len(tokens):
                    raise ValueError(f"config: {what}.{token} has no value")
                try:
                    value = int(tokens[at]) if kind == "int" else float(tokens[at])
                except ValueError:
                    raise ValueError(f"config: {what}.{token} = {tokens[at]!r} is not a {kind}") from None
                out[token] = value
                at += 1
        if closing:
            raise ValueError("config: a `{` without its `}` in the text format")
        return out, at

    return block(0, names, "MotionMetricsConfig", False)[0]


def _config(config) -> dict:
    """The config as a dict of its fields, from serialized bytes, text format, a message
    object with `SerializeToString`, or None (the challenge's)."""
    if config is None:
        return dict(CHALLENGE_CONFIG)
    if hasattr(config, "SerializeToString"):
        config = config.SerializeToString()
    if isinstance(config, np.ndarray):
        config = config.tobytes()
    if isinstance(config, (bytes, bytearray, memoryview)):
        fields = _decode(bytes(config), _FIELDS, "MotionMetricsConfig")
    elif isinstance(config, str):
        fields = _parse_text(config)
    else:
        raise ValueError(f"config: {type(config).__name__} where serialized bytes, text format or None was expected")
    out = dict(_PROTO_DEFAULTS)
    out["step_configurations"] = []
    out.update(fields)
    return out


#: The fields of MotionMetricsConfig that fix how tracks and predictions are sampled: the
#: native metrics take 91 track steps at 10 Hz and 16 predicted points at 2 Hz.
_SAMPLING = ("track_steps_per_second", "prediction_steps_per_second", "track_history_samples", "track_future_samples")

#: The behaviour buckets' classification: Waymo's current one (waymo-open-dataset 1.6.2 and
#: later), or the one of the releases before March 2024.
CLASSIFICATIONS = ("2024", "before-2024")


def _native_accumulator(config, classification: str):
    """A native accumulator for `config` (bytes, text format, a message or None) and
    `classification`, every field checked and a field we cannot honour refused by name."""
    parsed = _config(config)
    for name in _SAMPLING:
        if parsed[name] != CHALLENGE_CONFIG[name]:
            raise ValueError(
                f"config: {name} = {parsed[name]} is not supported: the native metrics take the challenge's "
                f"sampling, {name} = {CHALLENGE_CONFIG[name]} (91 track steps at 10 Hz, 16 predicted points at 2 Hz)"
            )
    floats = {}
    for name in ("speed_lower_bound", "speed_upper_bound", "speed_scale_lower", "speed_scale_upper"):
        value = float(parsed[name])
        if not math.isfinite(value):
            raise ValueError(f"config: {name} = {value} is not finite")
        floats[name] = value
    if not floats["speed_lower_bound"] < floats["speed_upper_bound"]:
        raise ValueError(
            f"config: speed_lower_bound = {floats['speed_lower_bound']} must be below "
            f"speed_upper_bound = {floats['speed_upper_bound']}"
        )
    steps = []
    for i, step in enumerate(parsed["step_configurations"]):
        m = int(step.get("measurement_step", 0))
        lateral = float(step.get("lateral_miss_threshold", 0.0))
        longitudinal = float(step.get("longitudinal_miss_threshold", 0.0))
        if not 0 <= m < _native.PREDICTION_STEPS:
            raise ValueError(
                f"config: step_configurations[{i}].measurement_step = {m} is outside the "
                f"{_native.PREDICTION_STEPS} predicted points (0 to {_native.PREDICTION_STEPS - 1})"
            )
        if m in [s[0] for s in steps]:
            raise ValueError(f"config: step_configurations[{i}].measurement_step = {m} appears twice")
        for name, value in (("lateral_miss_threshold", lateral), ("longitudinal_miss_threshold", longitudinal)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"config: step_configurations[{i}].{name} = {value} must be finite and not negative")
        steps.append((m, lateral, longitudinal))
    if not steps:
        raise ValueError("config: step_configurations is empty: at least one measurement step is needed")
    max_predictions = int(parsed["max_predictions"])
    if max_predictions < 1:
        raise ValueError(f"config: max_predictions = {max_predictions} must be at least 1")
    if classification not in CLASSIFICATIONS:
        raise ValueError(f"classification: {classification!r} where one of {CLASSIFICATIONS} was expected")
    return _native.Accumulator(floats["speed_lower_bound"], floats["speed_upper_bound"], floats["speed_scale_lower"],
                               floats["speed_scale_upper"], steps, max_predictions, classification)


def metric_names(config=None) -> list:
    """The breakdown names in the op's order, for `config` (bytes, text format, a message or
    None for the challenge's): each object type (vehicle, pedestrian, cyclist), then each
    measurement step of the config, `TYPE_VEHICLE_5`, `TYPE_VEHICLE_9`, ..."""
    return list(_native_accumulator(config, "2024").names())


def _array(name: str, value, kinds: str, dtype, rank: int) -> np.ndarray:
    """`value` as a C-contiguous array of `dtype`; a ValueError naming `name` for a wrong rank
    or a dtype of another kind (`kinds` as numpy's `dtype.kind` letters)."""
    if value is None:
        raise ValueError(f"{name}: None where an array was expected")
    try:
        array = np.asarray(value)
    except Exception as e:  # noqa: BLE001 - any failure to convert is the caller's argument
        raise ValueError(f"{name}: cannot be read as an array ({e})") from None
    if array.dtype.kind not in kinds:
        raise ValueError(f"{name}: dtype {array.dtype} where {np.dtype(dtype)} (or a dtype of kind {kinds!r}) was expected")
    if array.ndim != rank:
        raise ValueError(f"{name}: shape {tuple(array.shape)} of rank {array.ndim} where rank {rank} was expected")
    return np.ascontiguousarray(array, dtype=dtype)


def _arguments(prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
               prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type, object_id):
    pred = _array("prediction_trajectory", prediction_trajectory, "fiu", np.float32, 6)
    b, m, k, n, t, c = pred.shape
    if (t, c) != (_native.PREDICTION_STEPS, 2):
        raise ValueError(
            f"prediction_trajectory: shape {pred.shape} where [B, M, K, N, {_native.PREDICTION_STEPS}, 2] was expected "
            f"(the challenge's 16 points at 2 Hz; subsample 80 steps at 10 Hz with [..., 4::5, :])"
        )
    score = _array("prediction_score", prediction_score, "fiu", np.float32, 3)
    gt = _array("ground_truth_trajectory", ground_truth_trajectory, "fiu", np.float32, 4)
    valid = _array("ground_truth_is_valid", ground_truth_is_valid, "bui", np.bool_, 3)
    indices = _array("prediction_ground_truth_indices", prediction_ground_truth_indices, "iu", np.int64, 3)
    mask = _array("prediction_ground_truth_indices_mask", prediction_ground_truth_indices_mask, "bui", np.bool_, 3)
    types = _array("object_type", object_type, "iu", np.int64, 2)
    ids = None if object_id is None else _array("object_id", object_id, "iu", np.int64, 2)
    a = gt.shape[1]
    expected = {
        "prediction_score": (score, (b, m, k), "[B, M, K]"),
        "ground_truth_trajectory": (gt, (b, a, _native.TRACK_STEPS, 7), "[B, A, 91, 7]"),
        "ground_truth_is_valid": (valid, (b, a, _native.TRACK_STEPS), "[B, A, 91]"),
        "prediction_ground_truth_indices": (indices, (b, m, n), "[B, M, N]"),
        "prediction_ground_truth_indices_mask": (mask, (b, m, n), "[B, M, N]"),
        "object_type": (types, (b, a), "[B, A]"),
    }
    if ids is not None:
        expected["object_id"] = (ids, (b, a), "[B, A]")
    for name, (array, shape, layout) in expected.items():
        if array.shape != shape:
            raise ValueError(
                f"{name}: shape {tuple(array.shape)} where {layout} = {shape} was expected "
                f"(B={b}, M={m}, K={k}, N={n} from prediction_trajectory {tuple(pred.shape)}, A={a} from ground_truth_trajectory)"
            )
    if not np.isfinite(pred).all():
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(pred))[0])
        raise ValueError(f"prediction_trajectory: a value that is not finite at {list(where)}")
    if not np.isfinite(score).all():
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(score))[0])
        raise ValueError(f"prediction_score: a value that is not finite at {list(where)}")
    bad = ~np.isfinite(gt).all(-1) & valid
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"ground_truth_trajectory: a value that is not finite at the valid step {list(where)}")
    used = indices[mask]
    if used.size and (used.min() < 0 or used.max() >= a):
        raise ValueError(
            f"prediction_ground_truth_indices: {int(used.min() if used.min() < 0 else used.max())} is outside the {a} objects of ground_truth_trajectory"
        )
    return pred, score, gt, valid, indices, mask, types, ids


def _result(breakdowns) -> MotionMetricsResult:
    values = np.array([v for _, v in breakdowns], dtype=np.float32).reshape(len(breakdowns), 6)
    return MotionMetricsResult(*(values[:, i] for i in range(6)))


def motion_metrics(prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
                   prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type,
                   config=None, object_id=None, scenario_id=None, *, classification="2024") -> MotionMetricsResult:
    """Waymo's `py_metrics_ops.motion_metrics`, natively.

    prediction_trajectory [B, M, K, N, 16, 2] float32: M predictions of K modes for N agents
        each (marginal: N = 1, M up to 8; joint: M = 1, N = 2), 16 points at 2 Hz.
    prediction_score [B, M, K] float32: each mode's confidence.
    ground_truth_trajectory [B, A, 91, 7] float32: x, y, length, width, heading, vx, vy.
    ground_truth_is_valid [B, A, 91] bool.
    prediction_ground_truth_indices [B, M, N] int64: each predicted agent's object in A.
    prediction_ground_truth_indices_mask [B, M, N] bool: False for padded predictions.
    object_type [B, A] int64: scenario.proto's Track.ObjectType.
    config: a MotionMetricsConfig as serialized bytes, text format, a message, or None for the
        challenge's. Its speed bounds and scales, step configurations and max_predictions are
        honoured; its sampling fields must be the challenge's (refused by name otherwise).
    object_id [B, A], scenario_id [B]: accepted as the op accepts them; not used.
    classification: how mAP's behaviour buckets are told apart: "2024" (Waymo's current rules,
        waymo-open-dataset 1.6.2 and later) or "before-2024" (the releases before March 2024).

    Returns (min_ade, min_fde, miss_rate, overlap_rate, mean_average_precision,
    soft_mean_average_precision), each [number of breakdowns] in `metric_names(config)` order.
    Raises ValueError for a wrong rank, shape, dtype, a value that is not finite or an index out
    of range, naming the argument.
    """
    metrics = MotionMetrics(config, classification=classification)
    metrics.update(prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
                   prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type,
                   object_id=object_id, scenario_id=scenario_id)
    return metrics.compute_arrays()


class MotionMetrics:
    """The motion metrics accumulated over many calls, in the style of torchmetrics.

        metrics = MotionMetrics()
        for batch in validation:
            metrics.update(**arguments_of_motion_metrics)
        values = metrics.compute()   # {"TYPE_VEHICLE_5/min_ade": ..., "mean_average_precision": ...}

    The result is that of one `motion_metrics` call over everything passed to `update`, however
    the split is cut into calls; memory grows only by what AP needs (5 bytes per mode and
    measurement step of each prediction), not with the ground truth. `merge(other)` adds another
    accumulator's share (a data-parallel rank's, scored by the same config); `reset()` starts
    over. `config` and `classification` are those of `motion_metrics`.
    """

    def __init__(self, config=None, *, classification="2024"):
        self._native = _native_accumulator(config, classification)
        self._names = list(self._native.names())

    def update(self, prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
               prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type,
               object_id=None, scenario_id=None) -> int:
        """Adds one batch (the arguments of `motion_metrics`, without `config`); returns the
        number of predictions scored. A bad batch raises ValueError and adds nothing."""
        pred, score, gt, valid, indices, mask, types, ids = _arguments(
            prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
            prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type, object_id)
        if scenario_id is not None and np.asarray(scenario_id).shape[:1] != pred.shape[:1]:
            raise ValueError(f"scenario_id: shape {np.asarray(scenario_id).shape} where [B] = ({pred.shape[0]},) was expected")
        return self._native.update(pred, score, gt, valid, indices, mask, types, ids)

    def merge(self, other: "MotionMetrics") -> "MotionMetrics":
        """Adds everything `other` has seen; returns self."""
        if not isinstance(other, MotionMetrics):
            raise ValueError(f"other: a {type(other).__name__} where a MotionMetrics was expected")
        self._native.merge(other._native)
        return self

    def reset(self) -> None:
        """Forgets everything seen."""
        self._native.reset()

    @property
    def predictions(self) -> int:
        """Predictions (groups) scored so far."""
        return self._native.groups()

    def compute_arrays(self) -> MotionMetricsResult:
        """The op's outputs for everything seen: six arrays, one value per breakdown."""
        return _result(self._native.breakdowns())

    def compute(self) -> Dict[str, float]:
        """Every breakdown's metrics as `"<BREAKDOWN>/<metric>"`, and each metric averaged over
        the breakdowns that have it (the challenge's leaderboard figures) under its own name."""
        result = self.compute_arrays()
        out: Dict[str, float] = {}
        for metric, values in result._asdict().items():
            for name, value in zip(self._names, values):
                out[f"{name}/{metric}"] = float(value)
            present = values[values >= 0]
            out[metric] = float(present.mean()) if present.size else -1.0
        return out
