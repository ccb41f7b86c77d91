"""scenemotion: the official Waymo Open Motion Dataset metrics (with soft mAP) and a WOMD
scenario reader, in Rust, without TensorFlow.

- `scenemotion.waymo.motion_metrics`: a drop-in for Waymo's
  `py_metrics_ops.motion_metrics`, same arguments, same outputs, plus soft mAP.
- `scenemotion.waymo.MotionMetrics`: the same metrics accumulated over a split, batch by batch.
- `scenemotion.womd.scenarios`: the scenarios of TFRecord shards as NumPy arrays.
"""
from . import waymo, womd

__all__ = ["waymo", "womd"]
