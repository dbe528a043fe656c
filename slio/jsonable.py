"""numpy values -> JSON values, for every JSON file the packages write."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["json_ready"]


def json_ready(x):
    """``x`` with numpy arrays and scalars turned into lists and Python numbers, tuples into lists,
    dict keys into strings, and non-finite floats into None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [json_ready(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
