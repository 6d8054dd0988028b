"""Small array helpers shared by the stages.

``unique_sorted`` exists because numpy 2.4's ``np.unique`` takes a hash-table path for integer arrays that
is 10-20x slower than sorting when most values are distinct (3.5 M int64 keys: 22 s against 1 s on the
project's 2-core machine; it dominated the ground-truth coverage of long flights).
"""

from __future__ import annotations

import numpy as np


def unique_sorted(x: np.ndarray) -> np.ndarray:
    """The sorted distinct values of a 1-D array (``np.unique(x)`` without its hash path)."""
    s = np.sort(np.asarray(x).ravel())
    if s.size < 2:
        return s
    keep = np.empty(s.size, bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def union_sorted(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.union1d`` through :func:`unique_sorted`."""
    return unique_sorted(np.concatenate([np.asarray(a).ravel(), np.asarray(b).ravel()]))
