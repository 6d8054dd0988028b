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


# ---------------------------------------------------------------------------------------------
# Replay coverage table: per surface voxel, the best view and the best logged image of the inspection rays

COVER_OFF = 1 << 20  # ijk offset of the packed voxel key (21 bits per axis), as replay.coverage.pack
COVER_F = 5  # float columns: best distance, best ray direction x y z, best image distance
COVER_I = 6  # int columns: best camera, best stamp, views, last trigger, best image camera, best image stamp


_COVER_CELL = (3 << 42) | (3 << 21) | 3  # the low two bits of each axis: a voxel's place in its 4 x 4 x 4 cell


def _cover_hash(key, mask):  # pragma: no cover - compiled by numba
    """Home slot: the 4 x 4 x 4 cell's hash times 64 plus the voxel's place in the cell, so that the voxels
    one trigger hits (a patch of wall) share cache lines instead of scattering over the table."""
    cell = np.uint64(key & ~np.int64(_COVER_CELL)) * np.uint64(0xFF51AFD7ED558CCD)
    local = ((key >> 38) & 48) | ((key >> 19) & 12) | (key & 3)
    return np.int64(((cell >> np.uint64(40)) << np.uint64(6)) | np.uint64(local)) & mask


def _cover_slot(keys, fv, iv, key, mask):  # pragma: no cover - compiled by numba
    """Slot of ``key`` (inserted, with an empty row, if absent) and 1 if it was inserted."""
    h = _cover_hash(key, mask)
    while True:
        k = keys[h]
        if k == key:
            return h, 0
        if k == -1:
            keys[h] = key
            fv[h, 0] = np.inf
            fv[h, 1] = np.nan
            fv[h, 2] = np.nan
            fv[h, 3] = np.nan
            fv[h, 4] = np.inf
            iv[h, 0] = -1
            iv[h, 1] = -1
            iv[h, 2] = 0
            iv[h, 3] = -1
            iv[h, 4] = -1
            iv[h, 5] = -1
            return h, 1
        h = (h + 1) & mask


def _cover_update_loop(keys, fv, iv, ijk, dist, dirs, cam_idx, img_cam, stamp, trig):  # pragma: no cover
    mask = keys.shape[0] - 1
    off = np.int64(COVER_OFF)
    new = 0
    for r in range(dist.shape[0]):
        d = dist[r]
        if not np.isfinite(d):
            continue
        key = ((ijk[r, 0] + off) << 42) | ((ijk[r, 1] + off) << 21) | (ijk[r, 2] + off)
        h, ins = _cover_slot(keys, fv, iv, key, mask)
        new += ins
        c = cam_idx[r]
        if iv[h, 3] != trig:  # one view per voxel and trigger
            iv[h, 3] = trig
            iv[h, 2] += 1
        cd = fv[h, 0]
        if d < cd or (d == cd and c < iv[h, 0]):  # ties: lower camera, then the earlier ray / trigger
            x = dirs[r, 0]
            y = dirs[r, 1]
            z = dirs[r, 2]
            n = np.sqrt(x * x + y * y + z * z)
            fv[h, 0] = d
            fv[h, 1] = x / n
            fv[h, 2] = y / n
            fv[h, 3] = z / n
            iv[h, 0] = c
            iv[h, 1] = stamp
        if img_cam[c]:
            ci = fv[h, 4]
            if d < ci or (d == ci and iv[h, 5] == stamp and c < iv[h, 4]):
                fv[h, 4] = d
                iv[h, 4] = c
                iv[h, 5] = stamp
    return new


def _cover_rehash_loop(keys, fv, iv, nkeys, nfv, niv):  # pragma: no cover - compiled by numba
    mask = nkeys.shape[0] - 1
    for s in range(keys.shape[0]):
        key = keys[s]
        if key == -1:
            continue
        h = _cover_hash(key, mask)
        while nkeys[h] != -1:
            h = (h + 1) & mask
        nkeys[h] = key
        nfv[h] = fv[s]
        niv[h] = iv[s]


def _cover_jit() -> tuple[Any, Any]:
    f = _jitted.get("cover_update")
    if f is None:
        from numba import njit

        g = globals()
        for name in ("_cover_hash", "_cover_slot"):  # helpers called from the jitted loops
            if not hasattr(g[name], "py_func"):
                g[name] = njit(cache=True)(g[name])
        f = _jitted["cover_update"] = njit(cache=True)(_cover_update_loop)
        _jitted["cover_rehash"] = njit(cache=True)(_cover_rehash_loop)
    return f, _jitted["cover_rehash"]


def cover_table(capacity: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An empty coverage table: keys (S,) int64 all -1, floats (S, COVER_F), ints (S, COVER_I); S a power of 2."""
    s = 1 << max(4, int(capacity - 1).bit_length())
    return np.full(s, -1, np.int64), np.zeros((s, COVER_F)), np.zeros((s, COVER_I), np.int64)


def cover_rehash(keys: np.ndarray, fv: np.ndarray, iv: np.ndarray, capacity: int) -> tuple[
        np.ndarray, np.ndarray, np.ndarray]:
    """The table's rows in a new table of at least ``capacity`` slots."""
    nk, nf, ni = cover_table(capacity)
    _cover_jit()[1](keys, fv, iv, nk, nf, ni)
    return nk, nf, ni


def cover_update(keys: np.ndarray, fv: np.ndarray, iv: np.ndarray, ijk: np.ndarray, dist: np.ndarray,
                 dirs: np.ndarray, cam_idx: np.ndarray, img_cam: np.ndarray, stamp: int, trig: int) -> int:
    """Merge one trigger's inspection rays into the coverage table (open addressing, linear probing).

    Rays with a finite ``dist`` (first hit, m) at voxel ``ijk`` count one view per voxel and trigger
    ``trig``; the best view is the smallest distance, ties to the lower camera, then to the earlier ray and
    trigger (its stamp and unit ``dirs`` are kept); the best image is the same among rays of cameras with
    ``img_cam[camera]`` (a logged image at this trigger), ties to the lower camera within a trigger and to
    the earlier trigger. The table must have room: ``2 * (rows + len(dist)) <= len(keys)``. Returns the
    number of rows added."""
    return int(_cover_jit()[0](keys, fv, iv, ijk, dist, dirs, cam_idx, img_cam, np.int64(stamp),
                               np.int64(trig)))
