"""Reconstruction-gain RRT* baseline after Schmid et al. 2020 (``ethz-asl/mav_active_3d_planning``), as
the paper ran it ("TSDF-based Informed RRT*", PAPER.md section 3; /work/shared/notes/planner.md).

It shares the tree, the collision checks, the re-rooting and the back-tracker with the inspection
planner (:class:`~tunnelreport.planner.inspection.InspectionPlanner`) and swaps four parts:

* **gain** — MA3P's ``VoxelWeightEvaluator`` on the depth camera's sensor model, evaluated at the end
  point of a segment only (MA3P evaluates the last trajectory point). Over every voxel a ray passes, up to
  and including the first occupied one:

  - occupied (a surface voxel): the *impact factor* ``g = w_new / (w_new + W)`` with ``W`` the voxel's
    TSDF-style weight in the onboard map and ``w_new = a^2 / (ray_angle_x * ray_angle_y) / z^2`` the
    weight a new observation from distance ``z`` would add (``a = 2 atan(voxel / 2z)`` the voxel's
    angular size: ``a^2 / (ray_angle_x ray_angle_y)`` depth pixels land on it, each weighing ``1/z^2``).
    ``g`` counts only above ``min_impact_factor`` = 0.01 (the paper's Table 3), else the voxel is "done";
  - unknown: ``frontier_voxel_weight`` = 1.0 if it is a surface frontier (MA3P ``accurate_frontiers``: the
    first *known* of its 26 neighbours at ``checking_distance`` voxels is occupied), else
    ``new_voxel_weight`` = 1.5 (the paper raised it from MA3P's 0.0 "to explore more");
  - free: 0.

  A voxel counts once per yaw section even when several rays cross it.
* **yaw** — MA3P's ``ContinuousYawPlanningEvaluator`` (``n_directions`` 12, ``n_sections_fov``): the
  sensor is evaluated in 12 sections of 30 deg around the node, the node gain is the best sum over
  ``round(hfov / 30 deg)`` adjacent sections (2 for the 60 deg depth camera) and the node yaw the centre of
  that window;
* **value** — MA3P's ``GlobalNormalizedGain``: gain over time from the root, ``sum G / sum T`` with
  ``T = length / v_max`` (``RRT::connectPoses`` flies segments at v_max); a root child's value is the
  best over its subtree (the harness picks the best node and walks up to the root child, which is the
  same);
* **sampler** — MA3P's ``semilocal`` mode: on a shell [min, max sample distance] around the root until
  ``semilocal_count`` (10) nodes lie within the max distance, otherwise uniform in a box around the vehicle
  (MA3P's "spheric" mode over the bounding volume); no wall detection, no bins.

Gain refresh: only segments ending within ``update_range_m`` (3 m) of the vehicle are re-evaluated
(MA3P ``update_range``), the oldest first.

Differences from MA3P, deliberate: the parent of a new node is the lowest cost-to-come neighbour (the
shared RRT*; MA3P rewires to the best *value*); rays per section are a fixed pinhole grid (MA3P's
``IterativeRayCaster`` with ``downsampling_factor`` 5 would cast only 4 x 6 rays per section at 6 m and
0.2 m voxels, which misses most of a far wall); the TSDF weight is the onboard map's hit weight (the
sum of ``1/r^2`` of the depth points ending in the voxel, ``mapping/kernels.py``), so ``W`` and ``w_new``
use the same pixel model (the simulated depth camera's pixel angles).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from tunnelreport.errors import BadInput
from tunnelreport.mapping import kernels as K
from tunnelreport.planner.base import Limits, register
from tunnelreport.planner.inspection import InspectionParams, InspectionPlanner


@dataclass(frozen=True)
class ReconstructionParams:
    """Parameters of the reconstruction gain (paper Table 3; MA3P ``reconstruction_planner.yaml``).

    Attributes
    ----------
    min_impact_factor : a surface voxel whose impact factor is at most this gives no gain (Table 3: 0.01).
    frontier_voxel_weight : gain of an unknown surface-frontier voxel (Table 3: 1.0).
    new_voxel_weight : gain of any other unknown voxel (Table 3: 1.5; MA3P's yaml has 0.0).
    accurate_frontiers : 26 neighbours (True, the yaml) or 6 for the frontier test.
    checking_distance : neighbour offset of the frontier test, in voxels (yaml: 2.0).
    ray_length_m : sensor ray length (m); the paper's depth range 6.0 m (Table 3).
    hfov_deg, vfov_deg : depth camera FOV (Table 3: 60 x 49.5 deg).
    depth_width_px, depth_height_px : pixels of the depth camera that builds the map (the simulator's
        64 x 48 by default); they set ``ray_angle_x/y`` of ``w_new`` so it matches the map's weights.
    n_directions : yaw sections around a node (MA3P: 12, 30 deg each).
    rays_x, rays_y : rays per yaw section (pinhole grid over 360/n_directions deg x vfov).
    update_range_m : gains of segments ending within this distance of the vehicle are refreshed (MA3P 3.0).
    semilocal_count : nodes within the max sample distance before sampling switches to the box (MA3P 10).
    box_half_along_m : half extent along the tunnel axis of the box sampler (m).
    """

    min_impact_factor: float = 0.01
    frontier_voxel_weight: float = 1.0
    new_voxel_weight: float = 1.5
    accurate_frontiers: bool = True
    checking_distance: float = 2.0
    ray_length_m: float = 6.0
    hfov_deg: float = 60.0
    vfov_deg: float = 49.5
    depth_width_px: int = 64
    depth_height_px: int = 48
    n_directions: int = 12
    rays_x: int = 6
    rays_y: int = 10
    update_range_m: float = 3.0
    semilocal_count: int = 10
    box_half_along_m: float = 10.0

    def __post_init__(self) -> None:
        if not 1 <= self.n_directions <= 62:  # the kernel keeps a 64-bit mask of counted sections per voxel
            raise BadInput(f"ReconstructionParams.n_directions must be in [1, 62], got {self.n_directions}")
        if not (self.ray_length_m > 0 and self.rays_x >= 1 and self.rays_y >= 1):
            raise BadInput("ReconstructionParams: ray_length_m, rays_x and rays_y must be positive")
        if not 0.0 <= self.checking_distance <= 8.0:
            raise BadInput(f"ReconstructionParams.checking_distance must be in [0, 8] voxels, got "
                           f"{self.checking_distance}")

    @property
    def ray_angle_x(self) -> float:
        """Angle per depth pixel, horizontal (rad): MA3P's ``ray_angle_x`` = fov / width."""
        return math.radians(self.hfov_deg) / self.depth_width_px

    @property
    def ray_angle_y(self) -> float:
        return math.radians(self.vfov_deg) / self.depth_height_px

    @property
    def sections_fov(self) -> int:
        """Adjacent sections that make up the camera's horizontal FOV (MA3P ``n_sections_fov``)."""
        return max(1, int(round(self.hfov_deg / (360.0 / self.n_directions))))


def impact_factor(z_m: np.ndarray | float, weight: np.ndarray | float, voxel_size_m: float, ray_angle_x: float,
                  ray_angle_y: float) -> np.ndarray:
    """MA3P ``VoxelWeightEvaluator`` impact factor ``w_new / (w_new + W)`` of a voxel at distance z (m)."""
    z = np.maximum(np.asarray(z_m, float), 1e-6)
    a = 2.0 * np.arctan2(voxel_size_m, 2.0 * z)
    w_new = a * a / (ray_angle_x * ray_angle_y) / (z * z)
    return w_new / (w_new + np.asarray(weight, float))


# --- kernel --------------------------------------------------------------------------------------------
_OFFS26 = np.array([(dx, dy, dz) for dx in (1, 0, -1) for dz in (0, 1, -1) for dy in (0, 1, -1)
                    if (dx, dy, dz) != (0, 0, 0)], dtype=np.int64)  # MA3P c_neighbor_voxels_ order
_OFFS6 = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], dtype=np.int64)


@njit(cache=True)
def _neighbourhood_slots(hkeys, hvals, blk, b0, nbs):
    """Slots of the 2 x 2 x 2 blocks from block b0 (3,) into nbs (2, 2, 2) (-1 = missing); returns True if
    none of them holds an observed voxel (then every voxel there is unknown)."""
    empty = True
    for a in range(2):
        for b in range(2):
            for c in range(2):
                s = K.get_slot(hkeys, hvals, b0[0] + a, b0[1] + b, b0[2] + c)
                nbs[a, b, c] = s
                if s >= 0 and blk[s, 4] > 0:
                    empty = False
    return empty


@njit(cache=True)
def _is_surface_frontier(flags, nbs, b0, i, j, k, offs, step):
    """MA3P ``isFrontierVoxel`` with ``surface_frontiers``: the first known neighbour decides (occupied).
    ``nbs`` holds the slots of the 2 x 2 x 2 blocks from ``b0`` that contain every neighbour (step <= 8)."""
    for n in range(offs.shape[0]):
        ii = i + offs[n, 0] * step
        jj = j + offs[n, 1] * step
        kk = k + offs[n, 2] * step
        s = nbs[(ii >> K.BLOCK_SHIFT) - b0[0], (jj >> K.BLOCK_SHIFT) - b0[1], (kk >> K.BLOCK_SHIFT) - b0[2]]
        if s < 0:
            continue
        f = flags[s * K.BLOCK_VOXELS + K.local_index(ii, jj, kk)]
        if (f & (K.FREE | K.OCC)) != 0:
            return (f & K.OCC) != 0
    return False


@njit(cache=True)
def recon_gain_kernel(hkeys, hvals, blk, flags, weight, origin, dirs, group, n_groups, max_dist, vs, inv_vs,
                      min_impact, w_frontier, w_new_voxel, ray_ax, ray_ay, offs, step, stamp, gmask, gval, call_id,
                      bound_o, bound_axis, bound_lo, bound_hi):
    """Reconstruction gain of rays from one origin, summed per ray group (yaw section).

    Parameters
    ----------
    origin : (3,) float64; dirs : (R, 3) unit float64; group : (R,) int64 in [0, min(n_groups, 62)).
    max_dist : ray length (m). offs/step : frontier neighbour offsets (N, 3) and the offset in voxels (<= 8).
    stamp (S, S, S) int64, gmask (S, S, S) int64, gval (S, S, S) float64: a dense scratch cube centred on the
        origin's voxel, S = 2 * ceil(max_dist / vs) + 5; a cell is valid for this call when
        ``stamp == call_id`` (a new id per call, so the cube never needs clearing). It caches each voxel's
        value (independent of the group) and the groups that already counted it.
    bound_o (3,), bound_axis (3,) unit, bound_lo, bound_hi : the bounding volume (MA3P's evaluator
        ``bounding_volume``): voxels whose centre lies outside ``bound_lo <= (c - bound_o) . bound_axis <=
        bound_hi`` (m) are worth 0 (the ray goes on; it still stops at an occupied voxel).

    Returns
    -------
    (n_groups,) float64 gains: each voxel on a ray up to and including its first occupied voxel counts once
    per group with the value described in the module docstring.
    """
    out = np.zeros(n_groups)
    e = np.empty(3)
    nbs = np.full((2, 2, 2), -1, np.int64)
    half = (stamp.shape[0] - 1) // 2
    ci = K.vidx(origin[0], inv_vs) - half
    cj = K.vidx(origin[1], inv_vs) - half
    ck = K.vidx(origin[2], inv_vs) - half
    for r in range(dirs.shape[0]):
        g = group[r]
        bit = np.int64(1) << g
        for a in range(3):
            e[a] = origin[a] + dirs[r, a] * max_dist
        vox, _ = K.dda_voxels(origin, e, vs, inv_vs)
        cb0 = np.int64(1) << 40  # block of the cached slot
        cb1 = np.int64(0)
        cb2 = np.int64(0)
        slot = np.int64(-1)
        nb0 = np.full(3, np.int64(1) << 40)  # first block of the cached neighbourhood
        nb_empty = True
        for s in range(vox.shape[0]):
            i = vox[s, 0]
            j = vox[s, 1]
            k = vox[s, 2]
            b0 = i >> K.BLOCK_SHIFT
            b1 = j >> K.BLOCK_SHIFT
            b2 = k >> K.BLOCK_SHIFT
            if b0 != cb0 or b1 != cb1 or b2 != cb2:
                cb0 = b0
                cb1 = b1
                cb2 = b2
                slot = K.get_slot(hkeys, hvals, b0, b1, b2)
            b = slot * K.BLOCK_VOXELS + K.local_index(i, j, k) if slot >= 0 else np.int64(-1)
            f = flags[b] if b >= 0 else np.uint8(0)
            occ = (f & K.OCC) != 0
            li = i - ci
            lj = j - cj
            lk = k - ck
            if stamp[li, lj, lk] != call_id:
                # value of a voxel from this origin (independent of the group)
                along = (((i + 0.5) * vs - bound_o[0]) * bound_axis[0] + ((j + 0.5) * vs - bound_o[1]) * bound_axis[1]
                         + ((k + 0.5) * vs - bound_o[2]) * bound_axis[2])
                if along < bound_lo or along > bound_hi:
                    val = 0.0
                elif occ:
                    cx = (i + 0.5) * vs - origin[0]
                    cy = (j + 0.5) * vs - origin[1]
                    cz = (k + 0.5) * vs - origin[2]
                    z = max(math.sqrt(cx * cx + cy * cy + cz * cz), 1e-6)
                    ang = 2.0 * math.atan2(vs, 2.0 * z)
                    wn = ang * ang / (ray_ax * ray_ay) / (z * z)
                    wv = weight[b] / K.WEIGHT_ONE
                    val = wn / (wn + wv)
                    if not val > min_impact:
                        val = 0.0
                elif (f & K.FREE) != 0:
                    val = 0.0
                else:
                    # the neighbours span at most 2 blocks per axis: from block((i, j, k) - step)
                    lo0 = (i - step) >> K.BLOCK_SHIFT
                    lo1 = (j - step) >> K.BLOCK_SHIFT
                    lo2 = (k - step) >> K.BLOCK_SHIFT
                    if lo0 != nb0[0] or lo1 != nb0[1] or lo2 != nb0[2]:
                        nb0[0] = lo0
                        nb0[1] = lo1
                        nb0[2] = lo2
                        nb_empty = _neighbourhood_slots(hkeys, hvals, blk, nb0, nbs)
                    if not nb_empty and _is_surface_frontier(flags, nbs, nb0, i, j, k, offs, step):
                        val = w_frontier
                    else:
                        val = w_new_voxel
                stamp[li, lj, lk] = call_id
                gval[li, lj, lk] = val
                gmask[li, lj, lk] = bit
                out[g] += val
            elif (gmask[li, lj, lk] & bit) == 0:
                gmask[li, lj, lk] |= bit
                out[g] += gval[li, lj, lk]
            if occ:
                break
    return out


def recon_gain_reference(arrays: dict, origin: np.ndarray, dirs: np.ndarray, group: np.ndarray, n_groups: int,
                         max_dist: float, params: ReconstructionParams, bounds=None) -> np.ndarray:
    """Plain-Python twin of :func:`recon_gain_kernel` on a ``mapping.to_arrays`` snapshot (for tests);
    ``bounds`` = (origin, unit axis, lo, hi) as in ``ReconstructionGain.set_bounds`` (default unbounded)."""
    bounds = bounds or (np.zeros(3), np.array([1.0, 0.0, 0.0]), -math.inf, math.inf)
    vs = float(arrays["voxel_size_m"])
    table = {tuple(int(x) for x in ijk): (int(st), float(w)) for ijk, st, w in
             zip(arrays["ijk"], arrays["state"], arrays["weight"], strict=True)}
    offs = _OFFS26 if params.accurate_frontiers else _OFFS6
    step = max(1, int(round(params.checking_distance)))

    def state(v):
        return table.get(v, (0, 0.0))

    def value(v):
        st, w = state(v)
        along = float(((np.array(v) + 0.5) * vs - bounds[0]) @ bounds[1])
        if along < bounds[2] or along > bounds[3]:
            return 0.0
        if st == 2:
            z = max(float(np.linalg.norm((np.array(v) + 0.5) * vs - origin)), 1e-6)
            g = float(impact_factor(z, w, vs, params.ray_angle_x, params.ray_angle_y))
            return g if g > params.min_impact_factor else 0.0
        if st == 1:
            return 0.0
        for o in offs:
            nst, _ = state(tuple(int(x) for x in np.array(v) + o * step))
            if nst != 0:
                return params.frontier_voxel_weight if nst == 2 else params.new_voxel_weight
        return params.new_voxel_weight

    out = np.zeros(n_groups)
    seen: set[tuple[int, tuple[int, int, int]]] = set()
    for r in range(len(dirs)):
        vox, _ = K.dda_voxels(np.asarray(origin, float), origin + dirs[r] * max_dist, vs, 1.0 / vs)
        for v in map(tuple, vox.tolist()):
            if (int(group[r]), v) not in seen:
                seen.add((int(group[r]), v))
                out[int(group[r])] += value(v)
            if state(v)[0] == 2:
                break
    return out


# --- gain object -----------------------------------------------------------------------------------------
def section_rays(params: ReconstructionParams) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (n_directions * rays_x * rays_y, 3) in a level body frame at yaw 0 and their section index.

    Section s looks along yaw ``s * 360 / n_directions``; its rays form a pinhole grid (pixel centres) over
    ``360 / n_directions`` deg horizontally and ``vfov_deg`` vertically.
    """
    p = params
    sec = 2 * math.pi / p.n_directions
    tx, ty = math.tan(sec / 2), math.tan(math.radians(p.vfov_deg) / 2)
    u = ((np.arange(p.rays_x) + 0.5) / p.rays_x * 2 - 1) * tx
    v = ((np.arange(p.rays_y) + 0.5) / p.rays_y * 2 - 1) * ty
    uu, vv = np.meshgrid(u, v)
    d = np.column_stack([np.ones(uu.size), uu.ravel(), vv.ravel()])  # x forward, y left, z up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dirs, grp = [], []
    for s in range(p.n_directions):
        c, sn = math.cos(s * sec), math.sin(s * sec)
        R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        dirs.append(d @ R.T)
        grp.append(np.full(len(d), s, dtype=np.int64))
    return np.ascontiguousarray(np.vstack(dirs)), np.concatenate(grp)


class ReconstructionGain:
    """MA3P's reconstruction gain with yaw optimisation; same interface as ``InspectionGain``.

    ``viewpoint(vmap, p, yaw=None)`` returns the best window gain and leaves its yaw in ``last_yaw``;
    ``trajectory(vmap, a, b, yaw, n_points)`` evaluates the end point ``b`` only (MA3P).
    """

    def __init__(self, params: ReconstructionParams | None = None):
        self.params = params or ReconstructionParams()
        self.dirs, self.group = section_rays(self.params)
        self._scratch_for(0.2)
        self._offs = _OFFS26 if self.params.accurate_frontiers else _OFFS6
        self._step = max(1, min(8, int(round(self.params.checking_distance))))  # 2 blocks span <= 8 voxels
        self.set_bounds(np.zeros(3), np.array([1.0, 0.0, 0.0]), -math.inf, math.inf)
        self.evaluations = 0
        self.last_yaw = 0.0
        self.last_sections = np.zeros(self.params.n_directions)

    def sections(self, vmap, p: np.ndarray) -> np.ndarray:
        """(n_directions,) gain of each yaw section seen from ``p`` (3,), map frame."""
        pr = self.params
        o = np.ascontiguousarray(np.asarray(p, float).reshape(3))
        vmap._check_extent(o, pr.ray_length_m, "ReconstructionGain: position + ray length")
        self._scratch_for(vmap.voxel_size_m)
        self.evaluations += 1
        self._call += 1
        return recon_gain_kernel(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, vmap.weight, o, self.dirs, self.group,
                                 pr.n_directions, pr.ray_length_m, vmap.voxel_size_m, vmap.inv_voxel,
                                 pr.min_impact_factor, pr.frontier_voxel_weight, pr.new_voxel_weight,
                                 pr.ray_angle_x, pr.ray_angle_y, self._offs, self._step, self._stamp, self._gmask,
                                 self._gval, self._call, self.bound_origin, self.bound_axis, self.bound_lo_m,
                                 self.bound_hi_m)

    def set_bounds(self, origin: np.ndarray, axis: np.ndarray, lo_m: float, hi_m: float) -> None:
        """Bounding volume: only voxels with ``lo_m <= (c - origin) . axis <= hi_m`` give gain (a slab across
        the tunnel axis; the operator's section, like MA3P's ``bounding_volume``). Default: unbounded."""
        a = np.asarray(axis, float).reshape(3)
        self.bound_origin = np.ascontiguousarray(np.asarray(origin, float).reshape(3))
        self.bound_axis = np.ascontiguousarray(a / max(np.linalg.norm(a), 1e-12))
        self.bound_lo_m, self.bound_hi_m = float(lo_m), float(hi_m)

    def _scratch_for(self, voxel_size_m: float) -> None:
        """The dense scratch cube of ``recon_gain_kernel`` for this voxel size (reallocated on change)."""
        size = 2 * int(math.ceil(self.params.ray_length_m / voxel_size_m)) + 5
        if getattr(self, "_stamp", None) is None or self._stamp.shape[0] != size:
            self._stamp = np.zeros((size, size, size), np.int64)
            self._gmask = np.zeros((size, size, size), np.int64)
            self._gval = np.zeros((size, size, size))
            self._call = 0

    def best_window(self, sec: np.ndarray, travel_yaw: float = 0.0) -> tuple[float, float]:
        """(gain, yaw) of the best run of ``sections_fov`` adjacent sections; the yaw is the window centre.
        All equal (e.g. all zero): the direction of travel (MA3P)."""
        n, w = len(sec), self.params.sections_fov
        win = np.array([sec[(np.arange(w) + s) % n].sum() for s in range(n)])
        if np.allclose(win, win[0]):
            return float(win[0]), travel_yaw
        s = int(np.argmax(win))
        step = 2 * math.pi / n
        yaw = (s + (w - 1) / 2) * step
        return float(win[s]), math.atan2(math.sin(yaw), math.cos(yaw))

    def viewpoint(self, vmap, p: np.ndarray, yaw: float | None = None) -> float:
        sec = self.sections(vmap, p)
        self.last_sections = sec
        g, self.last_yaw = self.best_window(sec, 0.0 if yaw is None else yaw)
        return g

    def trajectory(self, vmap, a: np.ndarray, b: np.ndarray, yaw: float, n_points: int = 1) -> float:
        d = np.asarray(b, float) - np.asarray(a, float)
        travel = math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 1e-9 else yaw
        sec = self.sections(vmap, b)
        self.last_sections = sec
        g, self.last_yaw = self.best_window(sec, travel)
        return g


# --- sampler ---------------------------------------------------------------------------------------------
class SemilocalSampler:
    """MA3P ``semilocal`` sampling: a shell around the root, then a box around the vehicle (no bins)."""

    def __init__(self, inspection: InspectionParams, recon: ReconstructionParams, tree):
        self.ip, self.rp, self.tree = inspection, recon, tree
        self.centre = np.zeros(3)
        self.axis = np.array([1.0, 0.0, 0.0])
        self.half_width_m = inspection.rough_width_m / 2
        self.z_lo_m, self.z_hi_m = inspection.min_height_m, inspection.rough_height_m
        self.resets = 0  # the harness reports it; this sampler never resets
        self.guided = False

    def set_volume(self, centre, axis, lat_lo, lat_hi, z_lo, z_hi) -> None:
        """Called by the harness with the wall-cut volume; only the centre, axis and heights are used
        (the baseline knows nothing about walls)."""
        self.centre = np.asarray(centre, float).copy()
        self.axis = np.asarray(axis, float).copy()
        self.z_lo_m, self.z_hi_m = float(z_lo), float(max(z_hi, z_lo + 0.1))

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        tr, ip = self.tree, self.ip
        root = tr.pos[0] if tr.n else self.centre
        near = int((np.linalg.norm(tr.pos[: tr.n] - root, axis=1) <= ip.max_sample_dist_m).sum()) - 1
        if near < self.rp.semilocal_count:
            d = rng.normal(size=3)
            d /= max(np.linalg.norm(d), 1e-12)
            r = rng.uniform(ip.min_sample_dist_m, ip.max_sample_dist_m)
            x = root + r * d
            x[2] = float(np.clip(x[2], self.z_lo_m, self.z_hi_m))
            return x, -1
        left = np.array([-self.axis[1], self.axis[0], 0.0])
        x = (self.centre + rng.uniform(-self.rp.box_half_along_m, self.rp.box_half_along_m) * self.axis
             + rng.uniform(-self.half_width_m, self.half_width_m) * left)
        x[2] = rng.uniform(self.z_lo_m, self.z_hi_m)
        return x, -1

    def update(self, bin_idx: int, gain: float) -> None:
        return None

    def probabilities(self) -> np.ndarray:
        return np.zeros(0)


# --- planner ---------------------------------------------------------------------------------------------
class ReconstructionPlanner(InspectionPlanner):
    """The shared RRT* harness with the reconstruction gain, normalised value and semilocal sampling."""

    name = "reconstruction"
    yaw_follows_motion = False  # a node's yaw is its best gain window's centre

    def __init__(self, rig, params: InspectionParams | None = None, limits: Limits | None = None,
                 axis_yaw: float = 0.0, recon: ReconstructionParams | None = None, extent_m: float = 150.0,
                 behind_m: float = 1.5, **kw):
        self.recon = recon or ReconstructionParams()
        self.extent_m, self.behind_m = float(extent_m), float(behind_m)
        super().__init__(rig, params, limits, axis_yaw, gain=ReconstructionGain(self.recon), extent_m=extent_m)
        self.sampler = SemilocalSampler(self.p, self.recon, self.tree)
        # the baseline keeps every impact-factor gain
        self.p = dataclasses.replace(self.p, min_gain=0.0, min_gain_per_d2=0.0)

    def plan(self, inp):
        first = self.takeoff is None
        sp = super().plan(inp)
        if first:  # the surveyed section: from just inside the portal behind take-off to extent_m ahead
            self.gain.set_bounds(self.takeoff, self.axis, -self.behind_m, self.extent_m)
        return sp

    def _expand(self, vmap) -> None:
        n0 = self.tree.n
        super()._expand(vmap)
        if self.tree.n > n0:  # the node's yaw is the centre of its best gain window
            self.tree.yaw[self.tree.n - 1] = self.gain.last_yaw

    def _evaluate(self, vmap, i: int) -> None:
        tr = self.tree
        tr.gain[i] = self.gain.trajectory(vmap, tr.pos[tr.parent[i]], tr.pos[i], tr.yaw[i])
        tr.yaw[i] = self.gain.last_yaw
        tr.gain_iter[i] = self.iteration

    def _refresh(self, vmap) -> None:
        tr = self.tree
        if tr.n <= 1 or self._robot is None:
            return
        idx = np.arange(1, tr.n)
        near = idx[np.linalg.norm(tr.pos[1: tr.n] - self._robot, axis=1) <= self.recon.update_range_m]
        for i in near[np.argsort(tr.gain_iter[near])][: self.p.refresh_per_plan]:
            self._evaluate(vmap, int(i))

    def branch_values(self) -> np.ndarray:
        """MA3P ``GlobalNormalizedGain``: accumulated gain over accumulated flight time from the root."""
        tr = self.tree
        g_acc = np.zeros(tr.n)
        for i in tr.topological()[1:]:
            g_acc[i] = g_acc[tr.parent[i]] + tr.gain[i]
        t_acc = tr.cost_to_come[: tr.n] / max(self.limits.v_max_m_s, 1e-6)
        out = np.zeros(tr.n)
        ok = t_acc > 1e-9
        out[ok] = g_acc[ok] / t_acc[ok]
        return out


@register("reconstruction")
def _make(d_sensed: float = 2.5, limits: Limits | None = None, rig=None, axis_yaw: float = 0.0, seed: int = 0,
          extent_m: float = 150.0, **kw) -> ReconstructionPlanner:
    """Factory for ``--planner reconstruction``; ``d_sensed`` does not change its path (PAPER.md Table 5).
    ``extent_m`` (the section length the simulator passes, as for wall following) bounds the gain volume:
    without it the open portal behind take-off is unknown forever and the planner hovers looking out."""
    from tunnelreport.rig import load_rig

    rig = rig or load_rig()
    lim = limits or Limits()
    params = dataclasses.replace(InspectionParams(), d_sensed=d_sensed, seed=seed, n_traj_points=1)
    recon = dataclasses.replace(ReconstructionParams(), ray_length_m=rig.depth.max_range_m,
                                hfov_deg=rig.depth.hfov_deg, vfov_deg=rig.depth.vfov_deg,
                                depth_width_px=rig.depth.width_px, depth_height_px=rig.depth.height_px)
    return ReconstructionPlanner(rig, params, lim, axis_yaw, recon=recon, extent_m=extent_m)
