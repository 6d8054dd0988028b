"""The replay's per-voxel coverage table: the best view and the best logged image of each surface voxel.

At every trigger the inspection rays' first hits (voxel, distance, camera, direction) are merged into a
table with a row per voxel hit: views (one per voxel and trigger), the best view (smallest
distance; ties to the lower camera, then the earlier ray and trigger) with its stamp and ray direction,
and the best logged image (the same among cameras with an image at that trigger). :class:`VoxelCoverage`
merges in a numba kernel (``replay.kernels.CoverTable``: one pass over the rays, no sort, dense rows
found by the hit voxel's flat index in the map); :class:`VoxelCoverageRef` is the vectorised numpy version
it replaced, kept as its reference. After ``flush()`` both expose the same sorted columns: ``keys`` (packed,
ascending), ``d``, ``cam``, ``stamp``, ``dir`` (N, 3), ``views``, ``img_d``, ``img_cam``, ``img_stamp``.
"""

from __future__ import annotations

import numpy as np

from tunnelreport.arrays import union_sorted, unique_sorted
from tunnelreport.replay import kernels as RK


def pack(ijk: np.ndarray) -> np.ndarray:
    """Voxel indices (N, 3) -> int64 keys, 21 bits per axis (indices in [-2^20, 2^20))."""
    o = np.int64(RK.COVER_OFF)
    i = ijk.astype(np.int64) + o
    return (i[:, 0] << 42) | (i[:, 1] << 21) | i[:, 2]


def unpack(keys: np.ndarray) -> np.ndarray:
    m = (1 << 21) - 1
    return np.column_stack([(keys >> 42) & m, (keys >> 21) & m, keys & m]).astype(np.int64) - RK.COVER_OFF


class VoxelCoverage:
    """Accumulates first hits of inspection rays per voxel (see the module docstring)."""

    pack = staticmethod(pack)
    unpack = staticmethod(unpack)

    def __init__(self, capacity: int = 1 << 14) -> None:
        self._t = RK.CoverTable(capacity)
        self._trig = 0
        self.flush()

    def add(self, vox: np.ndarray, ijk: np.ndarray, d: np.ndarray, cam: np.ndarray, stamp: int, dirs: np.ndarray,
            img_cam: np.ndarray) -> None:
        """One trigger's rays: the hit voxel's flat index in the map (R,) int64 (``mapping.PosedMarks.voxel``;
        any index >= 0 that is the same for the same voxel) and its indices (R, 3) int64, first-hit distance
        (R,) (inf: no hit), camera (R,) int64, direction (R, 3) (any length), and ``img_cam`` (cameras,) bool:
        that camera logged an image."""
        self._t.update(np.ascontiguousarray(vox, np.int64), np.ascontiguousarray(ijk, np.int64),
                       np.ascontiguousarray(d, np.float64),
                       np.ascontiguousarray(dirs, np.float64), np.ascontiguousarray(cam, np.int64),
                       np.ascontiguousarray(img_cam, np.bool_), stamp, self._trig)
        self._trig += 1

    def flush(self) -> None:
        """Expose the table as sorted columns (cheap to call again: O(rows) each time)."""
        t = self._t
        n = t.n
        order = np.argsort(t.rkey[:n], kind="stable")
        f, i = t.fv[:n][order], t.iv[:n][order]
        self.keys = t.rkey[:n][order]
        self.d, self.dir, self.img_d = f[:, 0].copy(), f[:, 1:4].copy(), f[:, 4].copy()
        self.cam, self.stamp, self.views = i[:, 0].astype(np.int16), i[:, 1].copy(), i[:, 2].copy()
        self.img_cam, self.img_stamp = i[:, 4].astype(np.int16), i[:, 5].copy()


class VoxelCoverageRef:
    """numpy reference of :class:`VoxelCoverage` (sorts and merges per trigger and per flush; tests only).

    Its best-image ties across triggers follow the flush batches: flush after each ``add`` for the
    kernel's rule."""

    pack = staticmethod(pack)

    def __init__(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.d = np.zeros(0)
        self.cam = np.zeros(0, np.int16)
        self.stamp = np.zeros(0, np.int64)
        self.dir = np.zeros((0, 3))
        self.views = np.zeros(0, np.int64)
        self.img_d = np.zeros(0)
        self.img_cam = np.zeros(0, np.int16)
        self.img_stamp = np.zeros(0, np.int64)
        self._buf: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray, np.ndarray]] = []
        self._n = 0

    def add(self, vox: np.ndarray, ijk: np.ndarray, d: np.ndarray, cam: np.ndarray, stamp: int, dirs: np.ndarray,
            img_cam: np.ndarray) -> None:
        """As :meth:`VoxelCoverage.add` (``vox`` unused: rows are keyed by ``ijk`` here); the hits are reduced
        here to one row per voxel (its best ray), plus the best ray among cameras with a logged image (flagged
        rows)."""
        hit = np.isfinite(d)
        ijk, d, cam, dirs = ijk[hit], d[hit], cam[hit], dirs[hit]
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        has_image = np.asarray(img_cam, bool)[cam]
        key = self.pack(ijk)
        cam = cam.astype(np.int16)
        order = np.lexsort((cam, d, key))
        k = key[order]
        first = np.ones(len(k), bool)
        first[1:] = k[1:] != k[:-1]
        sel = order[first]
        rows = [(key[sel], d[sel], cam[sel], dirs[sel], np.zeros(len(sel), bool), np.ones(len(sel), bool))]
        if has_image.any():
            o2 = order[has_image[order]]
            k2 = key[o2]
            f2 = np.ones(len(k2), bool)
            f2[1:] = k2[1:] != k2[:-1]
            s2 = o2[f2]
            rows.append((key[s2], d[s2], cam[s2], dirs[s2], np.ones(len(s2), bool), np.zeros(len(s2), bool)))
        for r in rows:
            self._buf.append((r[0], r[1], r[2], stamp, r[3], r[4], r[5]))
            self._n += len(r[0])
        if self._n > 500_000:
            self.flush()

    def flush(self) -> None:
        if not self._buf:
            return
        k = np.concatenate([b[0] for b in self._buf])
        d = np.concatenate([b[1] for b in self._buf])
        c = np.concatenate([b[2] for b in self._buf])
        st = np.concatenate([np.full(len(b[0]), b[3], np.int64) for b in self._buf])
        dr = np.vstack([b[4] for b in self._buf])
        img = np.concatenate([b[5] for b in self._buf])  # rows for the best-image columns
        view = np.concatenate([b[6] for b in self._buf])  # rows for the best-view columns (one per voxel)
        self._buf, self._n = [], 0
        new = np.setdiff1d(unique_sorted(k), self.keys, assume_unique=True)
        if len(new):
            allk = union_sorted(self.keys, new)
            idx_old = np.searchsorted(allk, self.keys)
            n = len(allk)

            def grow(a, fill):
                out = np.full((n,) + a.shape[1:], fill, a.dtype)
                out[idx_old] = a
                return out

            self.d, self.cam, self.stamp = grow(self.d, np.inf), grow(self.cam, -1), grow(self.stamp, -1)
            self.dir, self.views = grow(self.dir, np.nan), grow(self.views, 0)
            self.img_d, self.img_cam = grow(self.img_d, np.inf), grow(self.img_cam, -1)
            self.img_stamp = grow(self.img_stamp, -1)
            self.keys = allk
        row = np.searchsorted(self.keys, k)
        # views: one best-view row per (voxel, trigger)
        np.add.at(self.views, row[view], 1)
        self._best(row[view], d[view], c[view], st[view], dr[view], None)
        if img.any():
            self._best(row[img], d[img], c[img], st[img], dr[img], "img")

    def _best(self, row, d, c, st, dr, which) -> None:
        # per row the smallest distance; ties: lower camera, then earlier stamp (the map's tie rule)
        order = np.lexsort((st, c, d, row))
        first = np.ones(len(order), bool)
        first[1:] = row[order][1:] != row[order][:-1]
        sel = order[first]
        r = row[sel]
        if which is None:
            cur_d, cur_c = self.d[r], self.cam[r]
            better = (d[sel] < cur_d) | ((d[sel] == cur_d) & (c[sel] < cur_c))
            r, sel = r[better], sel[better]
            self.d[r], self.cam[r], self.stamp[r], self.dir[r] = d[sel], c[sel], st[sel], dr[sel]
        else:
            better = d[sel] < self.img_d[r]
            r, sel = r[better], sel[better]
            self.img_d[r], self.img_cam[r], self.img_stamp[r] = d[sel], c[sel], st[sel]
