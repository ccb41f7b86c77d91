"""The digest of a scenario's fields, shared by make_womd_reference.py (over what Waymo's
scenario_pb2 parses) and test_womd.py (over what scenemotion.womd reads): per field, the shape,
dtype and SHA-256 of its values; a field of every map feature or dynamic state is one entry,
its values concatenated in order with their lengths."""
import hashlib
from collections import defaultdict

import numpy as np


def digest(array) -> dict:
    array = np.ascontiguousarray(array)
    return {"shape": list(array.shape), "dtype": str(array.dtype), "sha256": hashlib.sha256(array.tobytes()).hexdigest()}


def digests(fields: dict, per_item: dict) -> dict:
    """`fields`: name to array; `per_item`: name to a list of arrays (one per map feature or
    dynamic state, possibly of different lengths)."""
    out = {name: digest(np.asarray(value)) for name, value in fields.items()}
    for name, items in per_item.items():
        arrays = [np.asarray(a) for a in items]
        lengths = np.array([a.size for a in arrays], np.int64)
        flat = np.concatenate([a.ravel() for a in arrays]) if arrays else np.zeros(0)
        out[name] = digest(flat)
        out[f"{name}.lengths"] = digest(lengths)
    return out


class Items:
    """Collects one array per item and field, items without a field getting an empty one."""

    def __init__(self):
        self.items = defaultdict(list)

    def add(self, name, value):
        self.items[name].append(value)
