#!/usr/bin/env python3
"""Compares `scenemotion metrics --json` with Waymo's official motion metrics op on the same
submission and scenarios.

Needs the waymo-open-dataset package (with TensorFlow), which the project itself does not:
    python3 -m venv wod-venv && wod-venv/bin/pip install waymo-open-dataset-tf-2-12-0
    wod-venv/bin/python tools/compare_waymo_metrics.py --submission S --scenarios F.tfrecord \
        --ours ours.json
Exits non-zero when any breakdown differs by more than --tolerance (default 1e-4).
"""
import argparse
import json
import pathlib
import sys

import numpy as np
import tensorflow as tf
from google.protobuf import text_format
from waymo_open_dataset.metrics.ops import py_metrics_ops
from waymo_open_dataset.metrics.python import config_util_py
from waymo_open_dataset.protos import motion_metrics_pb2, motion_submission_pb2, scenario_pb2

# The challenge's config, in the text format (shared with the Python package's fixtures).
CONFIG = (pathlib.Path(__file__).resolve().parents[1] / "python" / "tests" / "fixtures" / "challenge_config.txt").read_text()


def groups(p):
    """(object ids, [(confidence, [trajectory per object])]) per prediction group."""
    if p.HasField("joint_prediction"):
        modes = []
        ids = None
        for j in p.joint_prediction.joint_trajectories:
            ids = [t.object_id for t in j.trajectories]
            modes.append((j.confidence, [np.stack([t.trajectory.center_x, t.trajectory.center_y], -1) for t in j.trajectories]))
        return [(ids, modes)]
    return [
        ([o.object_id], [(t.confidence, [np.stack([t.trajectory.center_x, t.trajectory.center_y], -1)]) for t in o.trajectories])
        for o in p.single_predictions.predictions
    ]


def official(submission, scenarios):
    """The official op on every scenario of the submission in one batch (padded)."""
    config = motion_metrics_pb2.MotionMetricsConfig()
    text_format.Parse(CONFIG, config)
    by_id = {s.scenario_id: s for s in scenarios}
    entries = [(by_id[p.scenario_id], groups(p)) for p in submission.scenario_predictions]
    b = len(entries)
    tracks = max(len(s.tracks) for s, _ in entries)
    preds = max(len(g) for _, g in entries)
    agents = max(len(ids) for _, g in entries for ids, _ in g)
    k = 6
    gt = np.zeros([b, tracks, 91, 7], np.float32)
    valid = np.zeros([b, tracks, 91], bool)
    types = np.zeros([b, tracks], np.int64)
    trajectories = np.zeros([b, preds, k, agents, 16, 2], np.float32)
    scores = np.zeros([b, preds, k], np.float32)
    gt_indices = np.zeros([b, preds, agents], np.int64)
    gt_mask = np.zeros([b, preds, agents], bool)
    for bi, (s, g) in enumerate(entries):
        index = {}
        for i, t in enumerate(s.tracks):
            index[t.id] = i
            types[bi, i] = t.object_type
            for step, st in enumerate(t.states):
                gt[bi, i, step] = [st.center_x, st.center_y, st.length, st.width, st.heading, st.velocity_x, st.velocity_y]
                valid[bi, i, step] = st.valid
        for gi, (ids, modes) in enumerate(g):
            for a, object_id in enumerate(ids):
                gt_indices[bi, gi, a] = index[object_id]
                gt_mask[bi, gi, a] = True
            for mi, (confidence, per_object) in enumerate(modes[:k]):
                scores[bi, gi, mi] = confidence
                for a, t in enumerate(per_object):
                    trajectories[bi, gi, mi, a] = t
    results = py_metrics_ops.motion_metrics(
        config=config.SerializeToString(),
        prediction_trajectory=tf.constant(trajectories),
        prediction_score=tf.constant(scores),
        ground_truth_trajectory=tf.constant(gt),
        ground_truth_is_valid=tf.constant(valid),
        prediction_ground_truth_indices=tf.constant(gt_indices),
        prediction_ground_truth_indices_mask=tf.constant(gt_mask),
        object_type=tf.constant(types),
    )
    names = config_util_py.get_breakdown_names_from_motion_config(config)
    fields = ["min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision"]
    if len(results) > 5:
        fields.append("soft_mean_average_precision")
    return {name: {f: float(results[j][i]) for j, f in enumerate(fields)} for i, name in enumerate(names)}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--submission", required=True)
    parser.add_argument("--scenarios", required=True)
    parser.add_argument("--ours", required=True)
    parser.add_argument("--tolerance", type=float, default=1e-4)
    args = parser.parse_args()
    submission = motion_submission_pb2.MotionChallengeSubmission()
    submission.ParseFromString(open(args.submission, "rb").read())
    scenarios = []
    for record in tf.data.TFRecordDataset(tf.io.gfile.glob(args.scenarios)):
        s = scenario_pb2.Scenario()
        s.ParseFromString(record.numpy())
        scenarios.append(s)
    theirs = official(submission, scenarios)
    ours = json.load(open(args.ours))
    worst = 0.0
    for name, metrics in theirs.items():
        for field, value in metrics.items():
            mine = ours[name][field]
            diff = abs(mine - value)
            worst = max(worst, diff)
            flag = "" if diff <= args.tolerance else "  <-- differs"
            print(f"{name:<22} {field:<28} official {value:10.5f} ours {mine:10.5f}{flag}")
    print(f"largest difference {worst:.2e}")
    sys.exit(0 if worst <= args.tolerance else 1)


if __name__ == "__main__":
    main()
