"""JSON-ready values: what the result files write (NaN as null, NumPy types as Python ones)."""

from __future__ import annotations

import math

import numpy as np


def json_ready(obj):
    """``obj`` with non-finite floats replaced by None and NumPy scalars and arrays by Python values,
    so that ``json.dumps(..., allow_nan=False)`` writes valid JSON.

    Examples
    --------
    >>> json_ready({"a": np.float32(1.5), "b": [float("nan"), np.int64(2)], "c": np.array([True])})
    {'a': 1.5, 'b': [None, 2], 'c': [True]}
    """
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
