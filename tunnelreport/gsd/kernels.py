"""numba kernel of the model coverage (``gsd.coverage.observe``): one batch of ray hits merged into the
per-cell arrays, with ``merge_hits_ref`` (the vectorised numpy merge it replaced) as its reference.

numba is imported on first use, not at import (``tunnelreport gsd`` and ``measure`` do not need it).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tunnelreport.arrays import unique_sorted


def _merge_loop(t, s, u, normal, dirs, cap, s0, s1, u_end, max_range, g1, ci, last, min_dist, incidence, gsd,
                gsd_obl, best_cam, best_cap, n_views):  # pragma: no cover - compiled by numba
    n_s, n_u = min_dist.shape
    last[:] = -1
    span = s1 - s0
    for r in range(t.shape[0]):
        tr = t[r]
        if not (np.isfinite(tr) and np.isfinite(s[r]) and tr <= max_range):
            continue
        i_s = np.int64(np.floor((s[r] - s0) / span * n_s))
        if i_s < 0 or i_s >= n_s:
            continue
        i_u = np.int64(np.floor(u[r] / u_end * n_u)) % n_u
        c_k = cap[r]
        if last[i_s, i_u] != c_k:  # one view per (cell, capture): a capture's rays are contiguous
            last[i_s, i_u] = c_k
            n_views[i_s, i_u] += 1
        if tr < min_dist[i_s, i_u]:  # ties: the earlier ray
            cosi = -(normal[r, 0] * dirs[r, 0] + normal[r, 1] * dirs[r, 1] + normal[r, 2] * dirs[r, 2])
            cosi = min(max(cosi, 1e-3), 1.0)
            min_dist[i_s, i_u] = tr
            incidence[i_s, i_u] = np.arccos(cosi)
            gsd[i_s, i_u] = g1 * tr
            gsd_obl[i_s, i_u] = g1 * tr / cosi
            best_cam[i_s, i_u] = ci
            best_cap[i_s, i_u] = c_k


_jitted: dict[str, Any] = {}


def merge_hits(cov, t: np.ndarray, s: np.ndarray, u: np.ndarray, normal: np.ndarray, dirs: np.ndarray,
               cap: np.ndarray, max_range_m: float, g1: float, ci: int, last: np.ndarray) -> None:
    """Merge one batch of hits of camera ``ci`` into ``cov`` (a ``SurfaceCoverage``).

    Rays hitting (finite ``t`` <= ``max_range_m``, finite chainage ``s`` inside the grid) count one view per
    (cell, capture ``cap``) in the batch (a capture's rays are contiguous); a cell's best view is the
    smallest distance (ties: the earlier ray), with its incidence (from the hit ``normal`` and the unit
    ``dirs``, cosine clipped to [1e-3, 1]), GSD ``g1 * t`` and ``g1 * t / cos``, camera and capture.
    ``last`` is (n_s, n_u) int64 scratch."""
    f = _jitted.get("merge")
    if f is None:
        from numba import njit

        f = _jitted["merge"] = njit(cache=True)(_merge_loop)
    c = np.ascontiguousarray
    f(c(t, np.float64), c(s, np.float64), c(u, np.float64), c(normal, np.float64), c(dirs, np.float64),
      c(cap, np.int64), float(cov.s_edges[0]), float(cov.s_edges[-1]), float(cov.u_edges[-1]), float(max_range_m),
      float(g1), int(ci), last, cov.min_dist_m, cov.incidence_rad, cov.gsd_mm, cov.gsd_oblique_mm, cov.best_camera,
      cov.best_capture, cov.n_views)


def merge_hits_ref(cov, t: np.ndarray, s: np.ndarray, u: np.ndarray, normal: np.ndarray, dirs: np.ndarray,
                   cap: np.ndarray, max_range_m: float, g1: float, ci: int) -> None:
    """Reference of :func:`merge_hits`: distinct (cell, capture) pairs by sorting, the minimum per cell by
    lexsort, then the cells it improves."""
    n_s, n_u = cov.min_dist_m.shape
    K = int(cap.max()) + 1 if len(cap) else 1
    ok = np.isfinite(t) & np.isfinite(s) & (t <= max_range_m)
    if not ok.any():
        return
    tt = t[ok]
    cosi = np.clip(-np.einsum("ij,ij->i", normal[ok], dirs[ok]), 1e-3, 1.0)
    i_s = np.floor((s[ok] - cov.s_edges[0]) / (cov.s_edges[-1] - cov.s_edges[0]) * n_s).astype(int)
    i_u = np.floor(u[ok] / cov.u_edges[-1] * n_u).astype(int) % n_u
    inside = (i_s >= 0) & (i_s < n_s)
    i_s, i_u, tt, cosi, c_k = i_s[inside], i_u[inside], tt[inside], cosi[inside], cap[ok][inside]
    flat = i_s * n_u + i_u
    pair = unique_sorted(flat.astype(np.int64) * (K + 1) + c_k)
    np.add.at(cov.n_views.reshape(-1), pair // (K + 1), 1)
    order = np.lexsort((tt, flat))
    first = np.ones(len(order), bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    sel = order[first]
    cells, tmin = flat[sel], tt[sel]
    cur = cov.min_dist_m.reshape(-1)
    better = tmin < cur[cells]
    cells, sel = cells[better], sel[better]
    cur[cells] = tt[sel]
    cov.incidence_rad.reshape(-1)[cells] = np.arccos(cosi[sel])
    cov.gsd_mm.reshape(-1)[cells] = g1 * tt[sel]
    cov.gsd_oblique_mm.reshape(-1)[cells] = g1 * tt[sel] / cosi[sel]
    cov.best_camera.reshape(-1)[cells] = ci
    cov.best_capture.reshape(-1)[cells] = c_k[sel]
