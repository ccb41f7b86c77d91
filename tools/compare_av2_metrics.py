"""Compares `scenemotion metrics --dataset av2 --json` with the `av2` package's own metric
functions (`av2.datasets.motion_forecasting.eval.metrics`) on the same submission and scenarios.

Needs the `av2` package (its metrics, submission and scenario modules need only numpy, pandas,
pyarrow and universal-pathlib: `pip install numpy pandas pyarrow universal-pathlib` and
`pip install --no-deps av2`). Usage:
    python3 tools/compare_av2_metrics.py --submission S.parquet --data DIR --ours ours.json
where DIR is a scenario folder or a folder of them. The submission must load with the package's
`ChallengeSubmission.from_parquet` (which checks shapes and that probabilities sum to 1).
Exits non-zero when any metric differs by more than --tolerance (default 1e-6).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from av2.datasets.motion_forecasting import scenario_serialization
from av2.datasets.motion_forecasting.eval import metrics
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

PREDICTED = range(50, 110)


def scenario_dirs(root: Path):
    if any(root.glob("scenario_*.parquet")):
        return [root]
    return sorted(p for p in root.iterdir() if p.is_dir())


def ground_truth(folder: Path):
    """(focal track id, {scored or focal track id: (60, 2) future})"""
    scenario = scenario_serialization.load_argoverse_scenario_parquet(
        folder / f"scenario_{folder.name}.parquet"
    )
    futures = {}
    for track in scenario.tracks:
        if track.category.value < 2:
            continue
        by_step = {s.timestep: s.position for s in track.object_states}
        futures[track.track_id] = np.array([by_step[t] for t in PREDICTED], dtype=np.float64)
    return scenario.focal_track_id, futures


def rows(submission: pd.DataFrame, scenario_id: str):
    """{track id: (probabilities (K,), trajectories (K, 60, 2))}, rows in file order."""
    out = {}
    for track_id, df in submission[submission.scenario_id == scenario_id].groupby("track_id", sort=False):
        xs = np.stack(df.predicted_trajectory_x.values)
        ys = np.stack(df.predicted_trajectory_y.values)
        out[track_id] = (df.probability.to_numpy(np.float64), np.stack((xs, ys), axis=-1))
    return out


def single(probabilities, trajectories, gt, k):
    order = np.argsort(-probabilities, kind="stable")[:k]
    p, t = probabilities[order], trajectories[order]
    fde = metrics.compute_fde(t, gt)
    best = int(np.argmin(fde))
    ade = metrics.compute_ade(t, gt)
    brier = metrics.compute_brier_fde(t, gt, p, normalize=True)
    missed = metrics.compute_is_missed_prediction(t, gt)
    return ade[best], fde[best], float(missed[best]), brier[best]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--submission", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--ours", required=True)
    parser.add_argument("--tolerance", type=float, default=1e-6)
    args = parser.parse_args()

    ChallengeSubmission.from_parquet(Path(args.submission))  # the package's own checks
    submission = pd.read_parquet(args.submission)
    # More than the focal track predicted anywhere: a multi-agent submission, scored as worlds.
    multi_agent = bool((submission.groupby("scenario_id").track_id.nunique() > 1).any())
    sums = {1: np.zeros(4), 6: np.zeros(4)}
    world = np.zeros(3)
    missed_actors = actors = scenarios = worlds = 0
    for folder in scenario_dirs(Path(args.data)):
        focal, futures = ground_truth(folder)
        predicted = rows(submission, folder.name)
        scenarios += 1
        p, t = predicted[focal]
        for k in (1, 6):
            sums[k] += np.array(single(p, t, futures[focal], k))
        if multi_agent:
            names = list(futures)
            forecast = np.stack([predicted[n][1] for n in names])  # (M, K, 60, 2)
            gt = np.stack([futures[n] for n in names])
            fde = metrics.compute_world_fde(forecast, gt)
            best = int(np.argmin(fde))
            world += [
                metrics.compute_world_ade(forecast, gt)[best],
                fde[best],
                metrics.compute_world_brier_fde(forecast, gt, predicted[focal][0])[best],
            ]
            missed_actors += int(metrics.compute_world_misses(forecast, gt)[:, best].sum())
            actors += len(names)
            worlds += 1

    theirs = {
        f"k{k}": dict(zip(["min_ade", "min_fde", "miss_rate", "brier_min_fde"], sums[k] / scenarios))
        for k in (1, 6)
    }
    if worlds:
        theirs["multi_agent"] = {
            "avg_min_ade": world[0] / worlds,
            "avg_min_fde": world[1] / worlds,
            "actor_miss_rate": missed_actors / actors,
            "avg_brier_min_fde": world[2] / worlds,
        }
    ours = json.load(open(args.ours))
    worst = 0.0
    for group, values in theirs.items():
        for name, value in values.items():
            mine = ours[group][name]
            diff = abs(mine - value)
            worst = max(worst, diff)
            flag = "" if diff <= args.tolerance else "   <-- differs"
            print(f"{group:<12} {name:<18} av2 {value:12.8f} ours {mine:12.8f}{flag}")
    print(f"{scenarios} scenarios, {worlds} with worlds; largest difference {worst:.2e}")
    if worst > args.tolerance:
        sys.exit(1)


if __name__ == "__main__":
    main()
