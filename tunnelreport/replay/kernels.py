"""numba kernels of the log writer, each with a plain-numpy reference implementation.

numba is imported on first use of a kernel, not at import: loading it costs ~1.5 s per process
(measured on this machine), which small logs and ``tunnelreport info`` should not pay.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _scatter_rows_loop(out, rows, dest):  # pragma: no cover - compiled by numba
    n, L = rows.shape
    for i in range(n):
        out[dest[i]:dest[i] + L] = rows[i]


_jitted: dict[str, Any] = {}


def scatter_rows(out: np.ndarray, rows: np.ndarray, dest: np.ndarray) -> None:
    """Copy row ``i`` of ``rows`` (N, L) uint8 to ``out[dest[i] : dest[i] + L]`` (out: flat uint8).

    Interleaves fixed-size message records of several topics into one merged, time-ordered buffer
    at memcpy speed (the numpy version needs an (N, L) int64 index array: ~9x the bytes moved).
    Jitted with ``numba.njit(cache=True)`` on first call.
    """
    f = _jitted.get("scatter_rows")
    if f is None:
        from numba import njit

        f = _jitted["scatter_rows"] = njit(cache=True)(_scatter_rows_loop)
    f(out, rows, np.asarray(dest, dtype=np.int64))


def scatter_rows_ref(out: np.ndarray, rows: np.ndarray, dest: np.ndarray) -> None:
    """Reference implementation of :func:`scatter_rows` with a byte-index array."""
    n, L = rows.shape
    if n:
        out[(np.asarray(dest, dtype=np.int64)[:, None] + np.arange(L)).ravel()] = rows.ravel()
