#!/usr/bin/env python3
"""Writes the fixtures that test_waymo_op.py compares `scenemotion.waymo.motion_metrics` with:
random and adversarial batches, each with the outputs of Waymo's own op on it.

Needs Waymo's package and TensorFlow, which the tests themselves do not:
    python3 -m venv wod-venv
    wod-venv/bin/pip install "tensorflow-cpu==2.13.*"
    wod-venv/bin/pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7
    wod-venv/bin/python python/tests/make_waymo_op_fixtures.py python/tests/fixtures
and, for the behaviour buckets of the releases before March 2024, the same cases with the last
of them, 1.6.1 (built for TensorFlow 2.11, which needs Python 3.10 and NumPy 1):
    python3.10 -m venv wod-old
    wod-old/bin/pip install "tensorflow-cpu==2.11.*" numpy==1.23.5
    wod-old/bin/pip install --no-deps waymo-open-dataset-tf-2-11-0==1.6.1
    wod-old/bin/python python/tests/make_waymo_op_fixtures.py python/tests/fixtures before-2024
Deterministic: the same files from the same package versions.
"""
import pathlib
import sys

import numpy as np
import tensorflow as tf
from google.protobuf import text_format
from waymo_open_dataset.metrics.ops import py_metrics_ops
from waymo_open_dataset.metrics.python import config_util_py
from waymo_open_dataset.protos import motion_metrics_pb2

# The challenge's config, in the text format; tools/compare_waymo_metrics.py reads it too.
CHALLENGE = (pathlib.Path(__file__).parent / "fixtures" / "challenge_config.txt").read_text()

# Another config: other speed bounds and scales, four measurement steps with other thresholds
# (out of order), and 4 of the 6 modes counted.
OTHER = """
track_steps_per_second: 10
prediction_steps_per_second: 2
track_history_samples: 10
track_future_samples: 80
speed_lower_bound: 2.0
speed_upper_bound: 15.0
speed_scale_lower: 0.6
speed_scale_upper: 1.2
step_configurations { measurement_step: 3 lateral_miss_threshold: 0.8 longitudinal_miss_threshold: 1.5 }
step_configurations { measurement_step: 11 lateral_miss_threshold: 2.0 longitudinal_miss_threshold: 4.5 }
step_configurations { measurement_step: 7 lateral_miss_threshold: 1.2 longitudinal_miss_threshold: 2.5 }
step_configurations { measurement_step: 15 lateral_miss_threshold: 2.5 longitudinal_miss_threshold: 5.0 }
max_predictions: 4
"""

SIZES = {1: (4.5, 2.0), 2: (0.8, 0.8), 3: (1.9, 0.7), 4: (2.0, 1.0), 0: (3.0, 1.5)}


def tracks(rng, objects, types):
    """Ground truth [objects, 91, 7] of agents turning at constant rates, and its validity."""
    gt = np.zeros((objects, 91, 7), np.float32)
    t = np.arange(91) * 0.1
    for a in range(objects):
        x0, y0 = rng.uniform(-40, 40, 2)
        heading0 = rng.uniform(-np.pi, np.pi)
        speed = rng.choice([0.0, 0.5, rng.uniform(1, 4), rng.uniform(4, 15)])
        turn = rng.choice([0.0, rng.uniform(-0.4, 0.4)])
        heading = heading0 + turn * t
        vx, vy = speed * np.cos(heading), speed * np.sin(heading)
        x = x0 + np.cumsum(vx) * 0.1
        y = y0 + np.cumsum(vy) * 0.1
        length, width = SIZES[int(types[a])]
        gt[a] = np.stack([x, y, np.full(91, length), np.full(91, width), heading, vx, vy], -1)
    valid = rng.random((objects, 91)) > 0.05
    return gt, valid


def batch(rng, b, m, k, n, objects, joint=False, noise=(0.3, 1.0, 3.0, 10.0)):
    types = rng.integers(0, 5, (b, objects))
    types[:, : max(m, n)] = rng.integers(1, 4, (b, max(m, n)))
    gt = np.zeros((b, objects, 91, 7), np.float32)
    valid = np.zeros((b, objects, 91), bool)
    for i in range(b):
        gt[i], valid[i] = tracks(rng, objects, types[i])
    indices = np.zeros((b, m, n), np.int64)
    for i in range(b):
        indices[i] = rng.permutation(objects)[: m * n].reshape(m, n)
    mask = np.ones((b, m, n), bool)
    steps = (np.arange(16) + 1) * 5 + 10
    pred = np.zeros((b, m, k, n, 16, 2), np.float32)
    for i in range(b):
        for g in range(m):
            for mode in range(k):
                sigma = rng.choice(noise)
                for j in range(n):
                    truth = gt[i, indices[i, g, j]][steps, :2]
                    drift = np.cumsum(rng.normal(0, sigma / 4, (16, 2)), 0)
                    pred[i, g, mode, j] = truth + drift
    score = rng.random((b, m, k)).astype(np.float32)
    return dict(prediction_trajectory=pred, prediction_score=score, ground_truth_trajectory=gt,
                ground_truth_is_valid=valid, prediction_ground_truth_indices=indices,
                prediction_ground_truth_indices_mask=mask, object_type=types)


def cases(rng):
    yield "marginal", batch(rng, 4, 8, 6, 1, 16)
    yield "joint", batch(rng, 6, 1, 6, 2, 10)
    # Ties: every score equal, then pairs of equal scores.
    tied = batch(rng, 3, 6, 6, 1, 12)
    tied["prediction_score"][:] = 0.5
    yield "equal_scores", tied
    pairs = batch(rng, 3, 6, 6, 1, 12)
    pairs["prediction_score"][..., 1::2] = pairs["prediction_score"][..., 0::2]
    yield "paired_scores", pairs
    # Padding: groups masked out (M padded), modes padded with zero scores and trajectories.
    padded = batch(rng, 4, 8, 6, 1, 14)
    padded["prediction_ground_truth_indices_mask"][:, 5:] = False
    padded["prediction_ground_truth_indices"][:, 5:] = 0
    padded["prediction_score"][..., 3:] = 0.0
    padded["prediction_trajectory"][:, :, 3:] = 0.0
    yield "padded", padded
    # Invalid steps: holes at the current step, at the measurement steps and through the whole
    # future, and objects without a valid step that no prediction names (the op scores a
    # prediction of such an object against another object: see docs/python.md).
    holes = batch(rng, 4, 6, 6, 1, 12)
    holes["ground_truth_is_valid"][:, :, 10] &= rng.random((4, 12)) > 0.3
    for s in (25, 55, 90):
        holes["ground_truth_is_valid"][:, :, s] &= rng.random((4, 12)) > 0.4
    holes["ground_truth_is_valid"][:, :, 11:] &= (rng.random((4, 12)) > 0.2)[..., None]
    for i in range(4):
        unnamed = np.setdiff1d(np.arange(12), holes["prediction_ground_truth_indices"][i].ravel())
        holes["ground_truth_is_valid"][i, unnamed[:2]] = False
    yield "invalid_steps", holes
    # Joint predictions with one agent masked out: scored with the other alone.
    partial = batch(rng, 4, 1, 6, 2, 8)
    partial["prediction_ground_truth_indices_mask"][::2, 0, 1] = False
    yield "joint_partial_mask", partial
    # Every object type among the predicted ones, unset and other included.
    every = batch(rng, 5, 5, 6, 1, 10)
    every["object_type"][:, :] = np.arange(10) % 5
    for i in range(5):
        every["prediction_ground_truth_indices"][i, :, 0] = np.arange(5)
    yield "every_type", every
    # Joint groups with close, overlapping agents.
    close = batch(rng, 4, 1, 6, 2, 6, noise=(0.2, 0.5))
    for i in range(4):
        a, c = close["prediction_ground_truth_indices"][i, 0]
        close["ground_truth_trajectory"][i, c, :, :2] = close["ground_truth_trajectory"][i, a, :, :2] + 1.0
    yield "joint_close", close
    # More modes than max_predictions (8 against 6), with larger scores last.
    many = batch(rng, 3, 4, 8, 1, 10)
    many["prediction_score"] = np.sort(many["prediction_score"], -1)
    yield "eight_modes", many


def write(out, name, inputs, text, classification):
    config = motion_metrics_pb2.MotionMetricsConfig()
    text_format.Parse(text, config)
    names = config_util_py.get_breakdown_names_from_motion_config(config)
    values = py_metrics_ops.motion_metrics(config=config.SerializeToString(), **inputs)
    outputs = {k: np.asarray(v) for k, v in zip(
        ["min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision"], values)}
    np.savez_compressed(out / f"{name}.npz", **inputs, **outputs,
                        config=np.frombuffer(config.SerializeToString(), np.uint8),
                        names=np.array(names), classification=np.array(classification))
    print(name, {k: np.round(v, 4).tolist()[:3] for k, v in outputs.items()})
    return config


def main(out, classification="2024"):
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20261223)
    prefix = "" if classification == "2024" else "before_2024_"
    for name, inputs in cases(rng):
        config = write(out, prefix + name, inputs, CHALLENGE, classification)
        if name in ("marginal", "joint", "eight_modes"):
            write(out, f"{prefix}other_config_{name}", inputs, OTHER, classification)
    if classification == "2024":
        (out / "challenge_config.bin").write_bytes(config.SerializeToString())


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "python/tests/fixtures", *sys.argv[2:3])
