"""numba kernels of the log writer and of the replay's coverage table, each with a numpy reference
(``scatter_rows_ref`` here; ``replay.coverage.VoxelCoverageRef`` for the table).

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
# MCAP chunk records: one pass over a decompressed chunk instead of a Python step per record

REC_OK, REC_HEADER_CUT, REC_RUNS_PAST, REC_MESSAGE_SHORT, REC_FULL = 0, 1, 2, 3, -1
REC_WHAT = {REC_HEADER_CUT: "record header cut inside chunk", REC_RUNS_PAST: "record inside chunk runs past the chunk",
            REC_MESSAGE_SHORT: "message record too short"}  # the damage, as the reader reports it


def _chunk_records_loop(buf, out):  # pragma: no cover - compiled by numba
    n = buf.shape[0]
    p = 0
    m = 0
    while p < n:
        if p + 9 > n:
            return m, REC_HEADER_CUT
        op = np.int64(buf[p])
        length = np.uint64(0)
        for b in range(8):
            length |= np.uint64(buf[p + 1 + b]) << np.uint64(8 * b)
        p += 9
        if length > np.uint64(n - p):
            return m, REC_RUNS_PAST
        ln = np.int64(length)
        cid = np.int64(-1)
        t = np.int64(0)
        if op == 5:
            if ln < 22:
                return m, REC_MESSAGE_SHORT
            cid = np.int64(buf[p]) | (np.int64(buf[p + 1]) << 8)
            tu = np.uint64(0)
            for b in range(8):
                tu |= np.uint64(buf[p + 6 + b]) << np.uint64(8 * b)
            t = np.int64(tu)
        if m == out.shape[0]:
            return m, REC_FULL
        out[m, 0] = op
        out[m, 1] = p
        out[m, 2] = ln
        out[m, 3] = cid
        out[m, 4] = t
        m += 1
        p += ln
    return m, REC_OK


def chunk_records(data: bytes) -> tuple[np.ndarray, int]:
    """Records of a decompressed MCAP chunk: (M, 5) int64 rows (opcode, body offset, body length, channel id
    and log time of message records, else -1 and 0; a log time of 2^63 ns or more, past the year 2262, comes as
    its int64 bits, negative), and a status: REC_OK, or why the record after the M
    returned is bad (REC_HEADER_CUT, REC_RUNS_PAST, REC_MESSAGE_SHORT: as ``mcapio.iter_chunk_records`` and
    the reader raise). Jitted with ``numba.njit(cache=True)`` on first call."""
    f = _jitted.get("chunk_records")
    if f is None:
        from numba import njit

        f = _jitted["chunk_records"] = njit(cache=True)(_chunk_records_loop)
    buf = np.frombuffer(data, np.uint8)
    out = np.empty((len(buf) // 31 + 16, 5), np.int64)  # a message record takes >= 31 bytes
    m, st = f(buf, out)
    if st == REC_FULL:  # many small non-message records
        out = np.empty((len(buf) // 9 + 1, 5), np.int64)
        m, st = f(buf, out)
    return out[:m], int(st)


# ---------------------------------------------------------------------------------------------
# Replay coverage table: per surface voxel, the best view and the best logged image of the inspection rays

COVER_OFF = 1 << 20  # ijk offset of the packed voxel key (21 bits per axis), as replay.coverage.pack
COVER_F = 5  # float columns: best distance, best ray direction x y z, best image distance
COVER_I = 6  # int columns: best camera, best stamp, views, last trigger, best image camera, best image stamp


def _cover_update_loop(rowmap, rkey, fv, iv, meta, vox, ijk, dist, dirs, cam_idx, img_cam, stamp,
                       trig):  # pragma: no cover - compiled by numba
    off = np.int64(COVER_OFF)
    new = 0
    prev = np.int64(-1)
    h = np.int64(0)
    for r in range(dist.shape[0]):
        d = dist[r]
        if not np.isfinite(d):
            continue
        v = vox[r]
        if v < 0 or v >= rowmap.shape[0]:
            raise ValueError("coverage table: a hit's voxel index is outside the row map")
        if v != prev:  # neighbouring rays of a camera often hit the same voxel: its row is at hand
            h = np.int64(rowmap[v])
            if h < 0:  # the voxel's first hit: a new row, in insertion order
                h = meta[0]
                meta[0] = h + 1
                rowmap[v] = h
                rkey[h] = ((ijk[r, 0] + off) << 42) | ((ijk[r, 1] + off) << 21) | (ijk[r, 2] + off)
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
                new += 1
            prev = v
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


def _cover_jit() -> Any:
    f = _jitted.get("cover_update")
    if f is None:
        from numba import njit

        f = _jitted["cover_update"] = njit(cache=True)(_cover_update_loop)
    return f


class CoverTable:
    """The coverage table's storage: dense rows in insertion order (``rkey`` (N,) packed key, ``fv`` (N,
    COVER_F), ``iv`` (N, COVER_I)), ``n`` of them used, found through ``rowmap`` (V,) int32: the row of each
    voxel by its flat index in the voxel map (-1: none yet). A map never moves a voxel to another index, so
    the row map is a direct look-up where a hash on the voxel's key took two random reads and the hash (3.2 s
    of a 1750 s flight's replay). 4 bytes per voxel slot of the map, plus 96 bytes per row."""

    def __init__(self, capacity: int = 1 << 14) -> None:
        cap = max(16, int(capacity))
        self.meta = np.zeros(1, np.int64)
        self.rkey = np.empty(cap, np.int64)
        self.fv = np.empty((cap, COVER_F))
        self.iv = np.empty((cap, COVER_I), np.int64)
        self.rowmap = np.full(0, -1, np.int32)

    @property
    def n(self) -> int:
        return int(self.meta[0])

    def reserve(self, more: int, slots: int) -> None:
        """Room for ``more`` new rows (rows grow by 1.5x) and for voxel indices below ``slots``."""
        need = self.n + int(more)
        if need > len(self.rkey):
            cap = max(need, len(self.rkey) * 3 // 2)
            n = self.n
            for name, shape in (("rkey", (cap,)), ("fv", (cap, COVER_F)), ("iv", (cap, COVER_I))):
                old = getattr(self, name)
                a = np.empty(shape, old.dtype)
                a[:n] = old[:n]
                setattr(self, name, a)
        if slots > len(self.rowmap):
            if slots > np.iinfo(np.int32).max:
                raise ValueError(f"coverage table: voxel index {slots - 1} is beyond the row map's int32 range")
            m = np.full(max(slots, len(self.rowmap) * 3 // 2), -1, np.int32)
            m[:len(self.rowmap)] = self.rowmap
            self.rowmap = m

    def update(self, vox: np.ndarray, ijk: np.ndarray, dist: np.ndarray, dirs: np.ndarray, cam_idx: np.ndarray,
               img_cam: np.ndarray, stamp: int, trig: int) -> int:
        """Merge one trigger's inspection rays; returns the number of rows added.

        Rays with a finite ``dist`` (first hit, m) at voxel ``ijk`` (flat map index ``vox``, >= 0) count one
        view per voxel and trigger ``trig``; the best view is the smallest distance, ties to the lower
        camera, then to the earlier ray and trigger (its stamp and unit ``dirs`` are kept); the best image is
        the same among rays of cameras with ``img_cam[camera]`` (a logged image at this trigger), ties to the
        lower camera within a trigger and to the earlier trigger. A voxel's ``ijk`` must be the same at every
        hit (its key is taken at the first)."""
        self.reserve(len(dist), int(vox.max()) + 1 if len(vox) else 0)
        return int(_cover_jit()(self.rowmap, self.rkey, self.fv, self.iv, self.meta, vox, ijk, dist, dirs, cam_idx,
                                img_cam, np.int64(stamp), np.int64(trig)))



# ---------------------------------------------------------------------------------------------
# Ring coordinate: the closest point of a closed profile polyline


def _ring_loop(a, u0, perimeter, y, z, out):  # pragma: no cover - compiled by numba
    m = a.shape[0]
    for q in range(y.shape[0]):
        py = y[q]
        pz = z[q]
        best = np.inf
        bu = np.nan
        for i in range(m):
            j = i + 1 if i + 1 < m else 0
            ay = a[i, 0]
            az = a[i, 1]
            dy = a[j, 0] - ay
            dz = a[j, 1] - az
            L2 = dy * dy + dz * dz
            t = 0.0
            if L2 > 0.0:
                t = ((py - ay) * dy + (pz - az) * dz) / L2
                t = min(1.0, max(0.0, t))
            ey = ay + t * dy - py
            ez = az + t * dz - pz
            d2 = ey * ey + ez * ez
            if d2 < best:  # ties: the first segment
                best = d2
                bu = u0[i] + t * np.sqrt(L2)
        out[q] = bu % perimeter if np.isfinite(bu) else np.nan


def ring_coordinate(yz: np.ndarray, u: np.ndarray, perimeter: float, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Ring coordinate (m along a closed profile polyline, vertices ``yz`` (M, 2) at ring coordinates ``u``)
    of the closest profile point to each (y, z): exact projection on every segment (~3 ns per point and
    segment; a k-d tree over the polyline resampled every 5 mm took ~5 us per point, for 2.5 mm
    resolution). Non-finite points give nan."""
    f = _jitted.get("ring")
    if f is None:
        from numba import njit

        f = _jitted["ring"] = njit(cache=True)(_ring_loop)
    y = np.ascontiguousarray(y, np.float64)
    out = np.empty(len(y))
    f(np.ascontiguousarray(yz, np.float64), np.ascontiguousarray(u, np.float64), float(perimeter), y,
      np.ascontiguousarray(z, np.float64), out)
    return out
