"""JSON values from what the package stores: NumPy scalars and arrays, paths, non-finite floats.

One place for the conversions the run files (strict JSON: NaN and infinities become null) and the
dataset metadata (`json.dumps(..., default=json_default)`) need.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def json_default(o: Any) -> Any:
    """`json.dumps(default=...)`: NumPy scalars and arrays as Python values, paths as strings;
    anything else is a TypeError, as json's own default."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")


def json_ready(obj: Any) -> Any:
    """Plain, strict JSON values throughout `obj`: as `json_default`, and NaN and infinities as None."""
    if isinstance(obj, Mapping):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def loads(text: str | bytes, what: str = "the JSON") -> Any:
    """`json.loads`, with JSON nested too deeply for the parser (a hostile file, 100,000 brackets
    deep) as the ValueError every caller already handles instead of a RecursionError."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError(f"{what} is nested too deeply to be a corl-bench file") from None
