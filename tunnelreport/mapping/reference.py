"""Plain-Python/numpy twins of the numba kernels in ``kernels.py`` (slow; for tests only).

They share no code with the kernels: a dict from voxel index to fields stands for the block store, and
every arithmetic expression is written out in the same order as in the kernel so that the comparison in
``tests/test_mapping_kernels.py`` can demand bit-for-bit equality.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

CLS_FLOOR, CLS_WALL, CLS_CEILING = 1, 2, 3
MIN_MM_NEVER = 65535


def vidx(x: float, inv_vs: float) -> int:
    return math.floor(x * inv_vs)


def _axis(i: int, ie: int, o: float, d: float, vs: float) -> tuple[int, float, float, int]:
    if ie > i:
        inv = 1.0 / d
        return 1, ((i + 1) * vs - o) * inv, vs * inv, ie - i
    if ie < i:
        inv = 1.0 / d
        return -1, (i * vs - o) * inv, -vs * inv, i - ie
    return 0, math.inf, math.inf, 0


def dda_voxels_ref(o, e, vs: float, inv_vs: float) -> tuple[list[tuple[int, int, int]], list[float]]:
    """Voxels crossed by o -> e and the entry parameter t of each (see ``kernels.dda_voxels``)."""
    cur = [vidx(float(o[a]), inv_vs) for a in range(3)]
    ax = [_axis(cur[a], vidx(float(e[a]), inv_vs), float(o[a]), float(e[a]) - float(o[a]), vs) for a in range(3)]
    n = [a[3] for a in ax]
    m = [0, 0, 0]
    T = [ax[a][1] if n[a] > 0 else math.inf for a in range(3)]
    out = [tuple(cur)]
    tt = [0.0]
    for _ in range(sum(n)):
        a = min(range(3), key=lambda q: (T[q], q))  # smallest t, ties x < y < z
        tt.append(T[a])
        cur[a] += ax[a][0]
        m[a] += 1
        n[a] -= 1
        T[a] = ax[a][1] + m[a] * ax[a][2] if n[a] > 0 else math.inf
        out.append(tuple(cur))
    return out, tt


def bundle_ref(points: np.ndarray, origin: np.ndarray, max_range: float, inv_vs: float):
    """(ends (M,3), ends_hit (M,), ends_count (M,)) in order of first appearance (see ``bundle_points``)."""
    p = np.asarray(points, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    ends, hits, counts, index = [], [], [], {}
    for q in range(p.shape[0]):
        x, y, z = (float(v) for v in p[q])
        dx, dy, dz = x - o[0], y - o[1], z - o[2]
        r2 = dx * dx + dy * dy + dz * dz
        if not r2 < math.inf:
            continue
        hit = 1
        if r2 > max_range * max_range:
            s = max_range / math.sqrt(r2)
            x, y, z = o[0] + dx * s, o[1] + dy * s, o[2] + dz * s
            hit = 0
        key = (vidx(x, inv_vs), vidx(y, inv_vs), vidx(z, inv_vs), hit)
        if key not in index:
            index[key] = len(ends)
            ends.append((x, y, z))
            hits.append(hit)
            counts.append(0)
        counts[index[key]] += 1
    return (np.array(ends, dtype=np.float64).reshape(-1, 3), np.array(hits, dtype=np.uint8),
            np.array(counts, dtype=np.int32))


@dataclass
class RefVoxel:
    free: bool = False
    occ: bool = False
    hits: int = 0
    weight_q: int = 0
    inspected: bool = False
    min_mm: int = MIN_MM_NEVER
    cam: int = 255
    nviews: int = 0


@dataclass
class ReferenceMap:
    """Dict-backed voxel map with the semantics documented in ``voxel_map.py``."""

    voxel_size_m: float = 0.2
    min_hits: int = 1
    weight_max: float = 10000.0
    floor_max_tilt_deg: float = 60.0
    ceiling_max_tilt_deg: float = 60.0
    floor_band_m: float = 1.5
    floor_scan_m: float = 3.0
    vox: dict = field(default_factory=dict)

    @property
    def inv(self) -> float:
        return 1.0 / self.voxel_size_m

    def _get(self, key) -> RefVoxel:
        if key not in self.vox:
            self.vox[key] = RefVoxel()
        return self.vox[key]

    def integrate(self, points, origin, max_range: float) -> None:
        vs = self.voxel_size_m
        o = [float(v) for v in origin]
        wmax_q = int(round(self.weight_max * 65536))
        ends, ends_hit, ends_count = bundle_ref(points, np.array(o), max_range, self.inv)
        for r in range(ends.shape[0]):
            e = ends[r]
            path, _ = dda_voxels_ref(o, e, vs, self.inv)
            hit = ends_hit[r] == 1
            for q, key in enumerate(path):
                if q == len(path) - 1 and hit:
                    v = self._get(key)
                    v.hits = min(255, v.hits + 1)
                    rr2 = (e[0] - o[0]) ** 2 + (e[1] - o[1]) ** 2 + (e[2] - o[2]) ** 2
                    wq = wmax_q
                    if rr2 > 0.0:
                        wqf = int(ends_count[r]) * 65536 / rr2
                        if wqf < wmax_q:
                            wq = int(wqf + 0.5)
                    v.weight_q = min(v.weight_q + wq, wmax_q)
                    if v.hits >= self.min_hits:
                        v.occ = True
                else:
                    self._get(key).free = True

    def flags_of(self, key) -> tuple[bool, bool]:
        v = self.vox.get(key)
        return (False, False) if v is None else (v.free, v.occ)

    def state(self, key) -> int:
        f, o = self.flags_of(key)
        return 2 if o else (1 if f else 0)

    def normal(self, key) -> tuple[float, float, float, int]:
        i, j, k = key
        sx = sy = sz = 0.0
        n = 0
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    if dx == 0 and dy == 0 and dz == 0:
                        continue
                    f, o = self.flags_of((i + dx, j + dy, k + dz))
                    if f and not o:
                        inv = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
                        sx += dx * inv
                        sy += dy * inv
                        sz += dz * inv
                        n += 1
        norm = math.sqrt(sx * sx + sy * sy + sz * sz)
        if norm < 1e-9:
            return 0.0, 0.0, 0.0, n
        return sx / norm, sy / norm, sz / norm, n

    def surface_class(self, key) -> int:
        if self.state(key) != 2:
            return 0
        nx, ny, nz, n = self.normal(key)
        if n == 0:
            return CLS_WALL
        vs = self.voxel_size_m
        col_n = max(1, int(round(self.floor_scan_m / vs)))
        band_n = int(round(self.floor_band_m / vs))
        open_above = any(f and not o for f, o in (self.flags_of((key[0] + dx, key[1] + dy, key[2] + 1))
                                                   for dx in (-1, 0, 1) for dy in (-1, 0, 1)))
        if nz >= math.cos(math.radians(self.floor_max_tilt_deg)) and open_above:
            lowest = 0
            for d in range(1, col_n + 1):
                if self.flags_of((key[0], key[1], key[2] - d))[1]:
                    lowest = d
            return CLS_FLOOR if lowest <= band_n else CLS_WALL
        if nz <= -math.cos(math.radians(self.ceiling_max_tilt_deg)):
            return CLS_CEILING
        return CLS_WALL

    def first_occupied(self, o, d, length: float, near_m: float = 0.0):
        """(key, entry distance) of the first occupied voxel of a ray entered at >= ``near_m`` (d normalised
        like the kernel)."""
        dx, dy, dz = (float(v) for v in d)
        nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not nrm > 0.0:
            return None
        inv = 1.0 / nrm
        dx, dy, dz = dx * inv, dy * inv, dz * inv
        o = [float(v) for v in o]
        e = (o[0] + dx * length, o[1] + dy * length, o[2] + dz * length)
        path, tt = dda_voxels_ref(o, e, self.voxel_size_m, self.inv)
        for key, t in zip(path, tt, strict=True):
            if self.state(key) == 2 and max(t, 0.0) * length >= near_m:
                return key, max(t, 0.0) * length
        return None

    def sensed_along(self, o, d, dist: float, near_n: int, ds_mm: int) -> bool:
        """A voxel within ``near_n`` voxel steps of the hit (entered at ``dist``) along the ray was sensed."""
        dx, dy, dz = (float(v) for v in d)
        inv = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx * inv, dy * inv, dz * inv
        vs = self.voxel_size_m
        for k in range(1, near_n + 1):
            for sgn in (-1.0, 1.0):
                t = dist + 0.5 * vs + sgn * k * vs
                if t <= 0.0:
                    continue
                key = (vidx(o[0] + t * dx, self.inv), vidx(o[1] + t * dy, self.inv), vidx(o[2] + t * dz, self.inv))
                v = self.vox.get(key)
                if v is not None and v.min_mm <= ds_mm:
                    return True
        return False

    def mark_inspected(self, origins, dirs, max_dist, d_sensed, camera_idx, count_only=False, near_n=0,
                       near_m=0.0) -> int:
        O = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        D = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        C = np.asarray(camera_idx).reshape(-1)
        ds_mm = int(d_sensed * 1000.0 + 0.5)
        length = d_sensed + 0.001 if (count_only and d_sensed + 0.001 < max_dist) else max_dist
        gain, seen = 0, set()
        for r in range(D.shape[0]):
            res = self.first_occupied(O[r if O.shape[0] > 1 else 0], D[r], length, near_m)
            if res is None:
                continue
            key, d = res
            v = self.vox[key]
            c = int(C[r if C.shape[0] > 1 else 0])
            d_mm = int(d * 1000.0 + 0.5)
            new_gain = d_mm <= ds_mm and self.surface_class(key) != CLS_FLOOR and v.min_mm > ds_mm
            if count_only:
                o = O[r if O.shape[0] > 1 else 0]
                if new_gain and near_n > 0 and self.sensed_along([float(x) for x in o], D[r], d, near_n, ds_mm):
                    continue
                if new_gain and key not in seen:
                    gain += 1
                    seen.add(key)
                continue
            gain += int(new_gain)
            if key not in seen:
                seen.add(key)
                v.nviews = min(255, v.nviews + 1)
            dm = min(d_mm, MIN_MM_NEVER - 1)
            if dm < v.min_mm or (dm == v.min_mm and c < v.cam):
                v.min_mm, v.cam = dm, c
            if d_mm <= ds_mm:
                v.inspected = True
        return gain

    def segment_free(self, a, b, radius: float, unknown: int) -> bool:
        """Brute force over the bounding box of the capsule (unknown: 0 free, 1 centreline, 2 occupied)."""
        vs, inv = self.voxel_size_m, self.inv
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if unknown == 1:
            path, _ = dda_voxels_ref(a, b, vs, inv)
            if any(self.state(k) != 1 for k in path):
                return False
        u = b - a
        uu = float(u @ u)
        lo = [vidx(min(a[q], a[q] + u[q]) - radius, inv) for q in range(3)]
        hi = [vidx(max(a[q], a[q] + u[q]) + radius, inv) for q in range(3)]
        for i in range(lo[0], hi[0] + 1):
            for j in range(lo[1], hi[1] + 1):
                for k in range(lo[2], hi[2] + 1):
                    p = np.array([(i + 0.5) * vs, (j + 0.5) * vs, (k + 0.5) * vs])
                    w = p - a
                    t = min(max(float(w @ u) / uu, 0.0), 1.0) if uu > 0 else 0.0
                    q = w - t * u
                    if float(q @ q) > radius * radius:
                        continue
                    s = self.state((i, j, k))
                    if s == 2 or (unknown == 2 and s == 0):
                        return False
        return True

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Same keys and order as ``voxel_map.to_arrays`` for the fields both track."""
        keys = sorted(k for k, v in self.vox.items() if v.free or v.occ or v.hits or v.nviews
                      or v.min_mm != MIN_MM_NEVER)
        vv = [self.vox[k] for k in keys]
        return {
            "ijk": np.array(keys, dtype=np.int32).reshape(-1, 3),
            "state": np.array([self.state(k) for k in keys], dtype=np.uint8),
            "hits": np.array([v.hits for v in vv], dtype=np.uint8),
            "weight_q": np.array([v.weight_q for v in vv], dtype=np.uint32),
            "inspected": np.array([v.inspected for v in vv], dtype=bool),
            "min_dist_mm": np.array([v.min_mm for v in vv], dtype=np.uint16),
            "camera_idx": np.array([-1 if v.cam == 255 else v.cam for v in vv], dtype=np.int16),
            "n_views": np.array([v.nviews for v in vv], dtype=np.uint8),
            "surface_class": np.array([self.surface_class(k) for k in keys], dtype=np.uint8),
        }


def yaw_rays(origins_base: np.ndarray, dirs_base: np.ndarray, p: np.ndarray, yaw: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Twin of ``kernels.yaw_rays``: a yaw rotation matrix applied to the base-frame rays, then p added."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return origins_base @ R.T + p, dirs_base @ R.T


def surface_planes_ref(ijk: np.ndarray, occupied: np.ndarray, hits: np.ndarray, pts: np.ndarray, half: int,
                       min_hits: int, max_flat: float, vs: float):
    """Twin of ``kernels.surface_planes`` over a voxel snapshot (``to_arrays``: ijk, occupied mask, hits)."""
    sel = occupied & (hits >= min_hits)
    cand = ijk[sel].astype(np.int64)
    P = len(pts)
    found = np.zeros(P, bool)
    c_out = np.full((P, 3), np.nan)
    n_out = np.full((P, 3), np.nan)
    for u, p in enumerate(pts):
        v = np.floor(p * (1.0 / vs)).astype(np.int64)  # the kernels' vidx convention
        near = cand[np.all(np.abs(cand - v) <= half, axis=1)]
        if len(near) < 6:
            continue
        x = (near - v) * vs
        m = x.mean(axis=0)
        S = (x - m).T @ (x - m) / len(x)
        w, V = np.linalg.eigh(S)
        if not (w[1] >= 0.05 * vs * vs and w[0] <= max_flat * w[1]):
            continue
        c = (v + 0.5) * vs + m
        n = V[:, 0]
        if n @ (p - c) < 0:
            n = -n
        found[u], c_out[u], n_out[u] = True, c, n
    return found, c_out, n_out
