"""numba kernels of the log writer, each with a plain-numpy reference implementation."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def scatter_rows(out: np.ndarray, rows: np.ndarray, dest: np.ndarray) -> None:  # pragma: no cover - jitted
    """Copy row ``i`` of ``rows`` (N, L) uint8 to ``out[dest[i] : dest[i] + L]`` (out: flat uint8).

    Interleaves fixed-size message records of several topics into one merged, time-ordered buffer
    at memcpy speed (the numpy version needs an (N, L) int64 index array: ~9x the bytes moved).
    """
    n, L = rows.shape
    for i in range(n):
        out[dest[i]:dest[i] + L] = rows[i]


def scatter_rows_ref(out: np.ndarray, rows: np.ndarray, dest: np.ndarray) -> None:
    """Reference implementation of :func:`scatter_rows` with a byte-index array."""
    n, L = rows.shape
    if n:
        out[(np.asarray(dest, dtype=np.int64)[:, None] + np.arange(L)).ravel()] = rows.ravel()
