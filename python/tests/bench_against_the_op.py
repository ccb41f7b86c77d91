#!/usr/bin/env python3
"""Times `scenemotion.waymo.motion_metrics` and Waymo's op on one validation-sized call, each in
a process of its own (peak memory is the process's), and prints both.

    wod-venv/bin/pip install --no-deps dist/scenemotion-*.whl
    wod-venv/bin/python python/tests/bench_against_the_op.py [BATCH]
(the venv of make_waymo_op_fixtures.py, which has both.)
"""
import json
import pathlib
import resource
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))


def run(which: str, batch_size: int) -> dict:
    import make_waymo_op_fixtures as fixtures

    inputs = fixtures.batch(np.random.default_rng(7), batch_size, 8, 6, 1, 32)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if which == "op":
        from google.protobuf import text_format
        from waymo_open_dataset.metrics.ops import py_metrics_ops
        from waymo_open_dataset.protos import motion_metrics_pb2

        config = motion_metrics_pb2.MotionMetricsConfig()
        text_format.Parse(fixtures.CHALLENGE, config)
        call = lambda: py_metrics_ops.motion_metrics(config=config.SerializeToString(), **inputs)  # noqa: E731
    else:
        from scenemotion import waymo

        call = lambda: waymo.motion_metrics(**inputs)  # noqa: E731
    call()  # the first call loads what it needs
    times = []
    for _ in range(3):
        started = time.perf_counter()
        values = call()
        times.append(time.perf_counter() - started)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"which": which, "objects": batch_size * 8, "seconds": min(times), "all_seconds": times,
            "peak_rss_mb": peak / 1024, "rss_growth_mb": (peak - before) / 1024,
            "map": float(np.asarray(values[4]).mean())}


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--one":
        print(json.dumps(run(sys.argv[2], int(sys.argv[3]))))
    else:
        batch_size = int(sys.argv[1]) if len(sys.argv) > 1 else 500
        for which in ("op", "scenemotion"):
            out = subprocess.run([sys.executable, __file__, "--one", which, str(batch_size)], capture_output=True, text=True)
            print(out.stdout.strip() or out.stderr[-2000:])
