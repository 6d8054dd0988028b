"""Onboard voxel map (Voxblox-like, block-sparse): integration, queries, inspection gain, snapshots.

Pure core: arrays in, arrays out, no I/O. The storage and the semantics of every field are described in
:mod:`tunnelreport.mapping.kernels`; this module owns the growable arrays and validates input.

Voxel state (exposed as 0 unknown / 1 free / 2 occupied): a voxel is *occupied* once at least
``MapParams.min_hits`` integrated clouds ended in it (occupied is sticky: a later ray through it does not
clear it, so grazing rays cannot erase a wall), *free* if some ray crossed it and it is not occupied,
*unknown* otherwise. Each cloud is bundled first: one ray per distinct end voxel (Voxblox "merged" /
OctoMap discretised insertion), cast from the sensor origin to the first point of the cloud in that
voxel. Because every update is an OR, a saturating integer sum or an integer minimum, integrating the
same clouds in any order gives the same map (all exposed fields, bit for bit).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.mapping import kernels as K


@dataclass(frozen=True)
class MapParams:
    """Parameters of the voxel map.

    Attributes
    ----------
    voxel_size_m : edge of a voxel (m); 0.2 m in the paper's experiments (Table 3).
    min_hits : clouds that must end in a voxel before it is occupied (1 = every surface return counts;
        raise it to reject isolated depth outliers). Saturates at 255.
    weight_max : cap of the TSDF-style weight (Voxblox ``max_weight`` default 10000).
    floor_max_tilt_deg : a surface voxel with free space above and a free-side normal within this angle
        of +z can be floor (loose: seen at a grazing angle, a floor has free neighbours towards the sensor).
    ceiling_max_tilt_deg : a surface whose free-side normal is within this angle of -z is ceiling.
    floor_band_m : an up-facing voxel is floor if the lowest occupied voxel found below it (scanning
        ``floor_scan_m`` down) is at most this far below (1.5 m covers the 1.2 m raised track bed of the
        paper's real tunnel, section 4).
    floor_scan_m : how far below a voxel the floor test looks (m).
    initial_blocks : initial block capacity (blocks of 8^3 voxels); the pool grows by 1.5x as needed.
    """

    voxel_size_m: float = 0.2
    min_hits: int = 1
    weight_max: float = 10000.0
    floor_max_tilt_deg: float = 60.0
    ceiling_max_tilt_deg: float = 60.0
    floor_band_m: float = 1.5
    floor_scan_m: float = 3.0
    initial_blocks: int = 1024

    def __post_init__(self) -> None:
        if not (math.isfinite(self.voxel_size_m) and 0.01 <= self.voxel_size_m <= 10.0):
            raise BadInput(f"MapParams.voxel_size_m must be in [0.01, 10] m, got {self.voxel_size_m}")
        if not 1 <= self.min_hits <= 255:
            raise BadInput(f"MapParams.min_hits must be in [1, 255], got {self.min_hits}")
        if not 0.0 < self.weight_max <= 60000.0:
            raise BadInput(f"MapParams.weight_max must be in (0, 60000], got {self.weight_max}")
        if self.initial_blocks < 1:
            raise BadInput(f"MapParams.initial_blocks must be >= 1, got {self.initial_blocks}")


class UnknownPolicy(enum.Enum):
    """How ``is_free_segment`` treats unknown voxels."""

    FREE = K.UNKNOWN_FREE  #: unknown space is traversable (optimistic)
    CENTRELINE = K.UNKNOWN_CENTRELINE  #: the segment itself must run through observed free voxels
    OCCUPIED = K.UNKNOWN_OCCUPIED  #: any unknown voxel within the collision radius blocks (pessimistic)


class SurfaceClass(enum.IntEnum):
    NONE = K.CLS_NONE
    FLOOR = K.CLS_FLOOR
    WALL = K.CLS_WALL
    CEILING = K.CLS_CEILING


class VoxelState(enum.IntEnum):
    UNKNOWN = K.STATE_UNKNOWN
    FREE = K.STATE_FREE
    OCCUPIED = K.STATE_OCCUPIED


@dataclass(frozen=True)
class IntegrationStats:
    """Work counters of one integration (so a speed-up from doing less work is visible)."""

    n_points: int  #: finite input points (or valid pixels)
    n_rays: int  #: rays cast (distinct end voxels)
    n_voxel_visits: int  #: voxels visited by the DDA walks
    n_new_observed: int  #: voxels that stopped being unknown
    n_new_occupied: int  #: voxels that became occupied


@dataclass(frozen=True)
class RaycastResult:
    """First occupied voxel per ray: ``ijk`` (R, 3) int64 (-1 if none), ``distance_m`` (R,) (inf if none),
    ``hit`` (R,) bool."""

    ijk: np.ndarray
    distance_m: np.ndarray
    hit: np.ndarray


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


class VoxelMap:
    """Block-sparse voxel map; memory follows the allocated blocks (8^3 voxels), not a bounding box.

    Per voxel 10 bytes (flags 1, hits 1, weight 4, min distance 2, camera 1, views 1) plus about
    0.1 byte of per-block overhead; see :meth:`nbytes` and ``tests/test_mapping_memory.py``.
    """

    def __init__(self, params: MapParams | None = None) -> None:
        self.params = params or MapParams()
        p = self.params
        self.voxel_size_m = float(p.voxel_size_m)
        self.inv_voxel = 1.0 / self.voxel_size_m
        self._wmax_q = int(round(p.weight_max * K.WEIGHT_ONE))
        self._cos_floor = math.cos(math.radians(p.floor_max_tilt_deg))
        self._cos_ceiling = math.cos(math.radians(p.ceiling_max_tilt_deg))
        self._col_n = max(1, int(round(p.floor_scan_m / self.voxel_size_m)))
        self._band_n = int(round(p.floor_band_m / self.voxel_size_m))
        self.meta = np.zeros(4, np.int64)
        # path length (m) of the sensor origins integrated so far: the age of a block's observations in metres
        # flown, over which odometry drifts (segments_free's ``stale_before``)
        self.odometer_m = 0.0
        self._last_origin: np.ndarray | None = None
        self._alloc(p.initial_blocks)
        self._seen = np.empty(4096, np.int64)  # mark_inspected's scratch: the voxels one call flagged SEEN

    # --- storage ---------------------------------------------------------------------------------------
    def _alloc(self, cap: int) -> None:
        nv = cap * K.BLOCK_VOXELS
        self.blk = np.zeros((cap, 8), np.int32)
        self.dlist = np.zeros(cap, np.int32)
        self.flags = np.zeros(nv, np.uint8)
        self.hits = np.zeros(nv, np.uint8)
        self.weight = np.zeros(nv, np.uint32)
        self.min_mm = np.full(nv, K.MIN_MM_NEVER, np.uint16)
        self.cam = np.full(nv, K.CAM_NONE, np.uint8)
        self.nviews = np.zeros(nv, np.uint8)
        self.hkeys = np.full(_next_pow2(2 * cap), K.EMPTY, np.int64)
        self.hvals = np.full(self.hkeys.shape[0], -1, np.int32)
        self.bseen = np.zeros(cap, np.float64)  # per block: odometer_m when a ray last passed it
        self.bhit = np.zeros(cap, np.float64)  # per block: odometer_m when a ray last ended in it with a hit

    # the arrays _alloc sizes: per voxel, per block (indexed by slot), and the hash table (rebuilt on growth)
    _VOXEL_ARRAYS = ("flags", "hits", "weight", "min_mm", "cam", "nviews")
    _BLOCK_ARRAYS = ("blk", "bseen", "bhit")

    def _grow(self) -> None:
        old_cap = self.blk.shape[0]
        n = int(self.meta[0])
        cap = max(old_cap + 1024, int(old_cap * 1.5))
        old = {f: getattr(self, f) for f in ("dlist", *self._VOXEL_ARRAYS, *self._BLOCK_ARRAYS)}
        self._alloc(cap)
        nv = n * K.BLOCK_VOXELS
        self.dlist[: old_cap] = old["dlist"]
        for f in self._BLOCK_ARRAYS:
            getattr(self, f)[:n] = old[f][:n]
        for f in self._VOXEL_ARRAYS:
            getattr(self, f)[:nv] = old[f][:nv]
        K.rehash(self.blk, n, self.hkeys, self.hvals)

    @property
    def n_blocks(self) -> int:
        return int(self.meta[0])

    @property
    def n_voxels_allocated(self) -> int:
        return self.n_blocks * K.BLOCK_VOXELS

    def nbytes(self) -> int:
        """Bytes held by the map's arrays (capacity included)."""
        return sum(
            getattr(self, f).nbytes
            for f in ("dlist", "hkeys", "hvals", *self._VOXEL_ARRAYS, *self._BLOCK_ARRAYS)
        )

    def bytes_per_voxel(self) -> float:
        """Bytes per voxel of capacity: the cost of one more mapped voxel (block overhead included)."""
        return self.nbytes() / (self.blk.shape[0] * K.BLOCK_VOXELS)

    def _run_cast(self, ends: np.ndarray, ends_hit: np.ndarray, ends_count: np.ndarray, origin: np.ndarray,
                  counters: np.ndarray) -> None:
        start = 0
        while True:
            start, status = K.cast_rays(
                self.hkeys, self.hvals, self.blk, self.dlist, self.meta, self.flags, self.hits, self.weight,
                ends, ends_hit, ends_count, origin, self.voxel_size_m, self.inv_voxel, start,
                self.params.min_hits, self._wmax_q, self._col_n, counters, self.bseen, self.bhit,
                self.odometer_m)
            if status == K.ST_OK:
                return
            self._grow()

    def refresh_classes(self) -> None:
        """Recompute the surface classes of blocks touched since the last call (lazy; queries call it)."""
        if self.meta[1] > 0:
            K.classify_dirty(self.hkeys, self.hvals, self.blk, self.dlist, self.meta, self.flags,
                             self._cos_floor, self._cos_ceiling, self._col_n, self._band_n)

    def _scratch(self, n_rays: int) -> np.ndarray:
        if self._seen.shape[0] < n_rays:
            self._seen = np.empty(_next_pow2(n_rays), np.int64)
        return self._seen

    def _advance_odometer(self, origin: np.ndarray) -> None:
        """``odometer_m`` += the distance from the last integration's sensor origin to ``origin`` (3,)."""
        if self._last_origin is not None:
            self.odometer_m += float(np.linalg.norm(origin - self._last_origin))
        self._last_origin = origin

    def _check_extent(self, point: np.ndarray, reach: float, what: str) -> None:
        lim = K.VOXEL_LIMIT * self.voxel_size_m
        x, y, z = point.tolist()  # (3,): Python floats beat numpy reductions here (per integration)
        if max(abs(x), abs(y), abs(z)) + reach >= lim:
            raise BadInput(f"{what}: coordinates beyond +-{lim:.0f} m are outside the map's index range")


# --- argument helpers ----------------------------------------------------------------------------------
def _vec3(x: object, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not all(map(math.isfinite, a.tolist())):
        raise BadInput(f"{what} must be 3 finite numbers, got {np.asarray(x).tolist()!r}")
    return np.ascontiguousarray(a)


def _points(x: object, what: str, allow_f32: bool = True) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2 or a.shape[1] != 3:
        raise BadInput(f"{what} must have shape (N, 3), got {a.shape}")
    if allow_f32 and a.dtype == np.float32:
        return np.ascontiguousarray(a)
    return np.ascontiguousarray(a, dtype=np.float64)


def _positive(x: float, what: str) -> float:
    v = float(x)
    if not (math.isfinite(v) and v > 0.0):
        raise BadInput(f"{what} must be a finite number > 0, got {x!r}")
    return v


# --- integration -----------------------------------------------------------------------------------------
def integrate_cloud(vmap: VoxelMap, points_world: np.ndarray, origin_world: np.ndarray,
                    max_range: float) -> IntegrationStats:
    """Integrate one point cloud (ray casting from the sensor origin).

    Parameters
    ----------
    vmap : the map, updated in place.
    points_world : (N, 3) float32/float64, world (map) frame, m. Non-finite rows (invalid returns of an
        organised cloud) are skipped.
    origin_world : (3,) sensor origin in the world frame, m.
    max_range : m. Voxels along each ray become free; the voxel holding the point becomes occupied.
        A point farther than ``max_range`` only frees the ray up to ``max_range``.
    """
    pts = _points(points_world, "integrate_cloud: points_world")
    o = _vec3(origin_world, "integrate_cloud: origin_world")
    r = _positive(max_range, "integrate_cloud: max_range")
    vmap._check_extent(o, r, "integrate_cloud: origin_world + max_range")
    vmap._advance_odometer(o)
    ends, ends_hit, ends_count = K.bundle_points(pts, o, r, vmap.inv_voxel)
    counters = np.zeros(4, np.int64)
    vmap._run_cast(ends, ends_hit, ends_count, o, counters)
    return IntegrationStats(int(ends_count.sum()), int(counters[0]), int(counters[1]), int(counters[2]),
                            int(counters[3]))


def integrate_sensor_cloud(vmap: VoxelMap, points_sensor: np.ndarray, world_from_sensor: np.ndarray,
                           max_range: float) -> IntegrationStats:
    """``integrate_cloud`` of a cloud in the sensor frame (e.g. a PointCloud2 in the depth optical frame),
    transformed by ``world_from_sensor`` (4, 4) inside the kernel; the origin is the sensor position."""
    pts = _points(points_sensor, "integrate_sensor_cloud: points_sensor")
    T = np.asarray(world_from_sensor, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise BadInput(f"integrate_sensor_cloud: world_from_sensor must be a finite (4, 4) matrix, got {T.shape}")
    r = _positive(max_range, "integrate_sensor_cloud: max_range")
    R = np.ascontiguousarray(T[:3, :3])
    t = np.ascontiguousarray(T[:3, 3])
    vmap._check_extent(t, r, "integrate_sensor_cloud: sensor position + max_range")
    vmap._advance_odometer(t)
    ends, ends_hit, ends_count = K.bundle_points_tf(pts, R, t, r, vmap.inv_voxel)
    counters = np.zeros(4, np.int64)
    vmap._run_cast(ends, ends_hit, ends_count, t, counters)
    return IntegrationStats(int(ends_count.sum()), int(counters[0]), int(counters[1]), int(counters[2]),
                            int(counters[3]))


def integrate_depth(vmap: VoxelMap, depth: np.ndarray, K_px: np.ndarray, world_from_camera: np.ndarray,
                    max_range: float, depth_scale: float = 1.0) -> IntegrationStats:
    """Integrate a depth image directly (back-projection fused into the bundling pass).

    Same semantics as ``integrate_cloud`` of the back-projected points, with origin = camera centre.

    Parameters
    ----------
    depth : (H, W) float32/float64/uint16; metres = depth * depth_scale; <= 0 or non-finite = invalid.
    K_px : (3, 3) pinhole intrinsics (px) of the optical frame (z forward, x right, y down).
    world_from_camera : (4, 4) pose of the optical frame in the world frame.
    """
    d = np.asarray(depth)
    if d.ndim != 2 or d.dtype.char not in "fdH":
        raise BadInput(f"integrate_depth: depth must be a (H, W) float32/float64/uint16 image, got "
                       f"{d.shape} {d.dtype}")
    Km = np.asarray(K_px, dtype=np.float64)
    T = np.asarray(world_from_camera, dtype=np.float64)
    if Km.shape != (3, 3) or T.shape != (4, 4) or not (np.isfinite(Km).all() and np.isfinite(T).all()):
        raise BadInput("integrate_depth: K_px must be (3, 3) and world_from_camera (4, 4), finite")
    r = _positive(max_range, "integrate_depth: max_range")
    R = np.ascontiguousarray(T[:3, :3])
    t = np.ascontiguousarray(T[:3, 3])
    vmap._check_extent(t, r, "integrate_depth: camera position + max_range")
    vmap._advance_odometer(t)
    ends, ends_hit, ends_count = K.bundle_depth(np.ascontiguousarray(d), float(depth_scale), Km[0, 0], Km[1, 1],
                                                Km[0, 2], Km[1, 2], R, t, r, vmap.inv_voxel)
    counters = np.zeros(4, np.int64)
    vmap._run_cast(ends, ends_hit, ends_count, t, counters)
    return IntegrationStats(int(ends_count.sum()), int(counters[0]), int(counters[1]), int(counters[2]),
                            int(counters[3]))


# --- queries ---------------------------------------------------------------------------------------------
def states_at(vmap: VoxelMap, points_world: np.ndarray) -> np.ndarray:
    """(N,) uint8 state (0 unknown, 1 free, 2 occupied) of the voxels holding the points (N, 3)."""
    pts = _points(points_world, "states_at: points_world", allow_f32=False)
    return K.states_at(vmap.hkeys, vmap.hvals, vmap.flags, pts, vmap.inv_voxel)


@dataclass(frozen=True)
class VoxelFields:
    """Fields of a set of voxels (all (N,)): ``state`` (:class:`VoxelState`), ``hits``, ``weight``
    (TSDF-style weight: sum of 1/r^2 over the points that ended in the voxel, saturating at
    ``MapParams.weight_max``; the W_tsdf of the reconstruction-gain baseline, planner.md section 1),
    ``min_dist_m`` (nan = never sensed by an inspection camera), ``surface_class``."""

    state: np.ndarray
    hits: np.ndarray
    weight: np.ndarray
    min_dist_m: np.ndarray
    surface_class: np.ndarray


def voxel_fields(vmap: VoxelMap, ijk: np.ndarray) -> VoxelFields:
    """Vectorised look-up of voxels ijk (N, 3) int (e.g. ``raycast(...).ijk``); surface classes refreshed."""
    q = np.asarray(ijk)
    if q.ndim != 2 or q.shape[1] != 3 or q.dtype.kind not in "iu":
        raise BadInput(f"voxel_fields: ijk must be an (N, 3) integer array, got {q.shape} {q.dtype}")
    vmap.refresh_classes()
    f, h, w, mm = K.lookup_voxels(vmap.hkeys, vmap.hvals, vmap.flags, vmap.hits, vmap.weight, vmap.min_mm,
                                  np.ascontiguousarray(q, dtype=np.int64))
    state = np.where((f & K.OCC) != 0, K.STATE_OCCUPIED, np.where((f & K.FREE) != 0, K.STATE_FREE,
                                                                   K.STATE_UNKNOWN)).astype(np.uint8)
    return VoxelFields(state, h, w.astype(np.float64) / K.WEIGHT_ONE,
                       np.where(mm == K.MIN_MM_NEVER, np.nan, mm / 1000.0),
                       ((f & K.CLASS_MASK) >> K.CLASS_SHIFT).astype(np.uint8))


def voxel_index(vmap: VoxelMap, points_world: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel indices of points; voxel (i, j, k) spans [i, i+1) * voxel_size_m on x, etc."""
    pts = _points(points_world, "voxel_index: points_world", allow_f32=False)
    return np.floor(pts * vmap.inv_voxel).astype(np.int64)


def voxel_centres(vmap: VoxelMap, ijk: np.ndarray) -> np.ndarray:
    """(N, 3) float64 centres (m) of voxels (N, 3)."""
    return (np.asarray(ijk, dtype=np.float64) + 0.5) * vmap.voxel_size_m


def segments_free(vmap: VoxelMap, a: np.ndarray, b: np.ndarray, radius: float = 1.0,
                  unknown: UnknownPolicy = UnknownPolicy.CENTRELINE, trust_m: float = math.inf,
                  margin_per_m: float = 0.0, margin_max_m: float = 0.0) -> np.ndarray:
    """Vectorised collision check of segments a[s] -> b[s] ((K, 3) each); (K,) bool, True = free.

    Blocked when an occupied voxel's centre is within ``radius`` (m; paper Table 3: collision radius
    1.0 m) of the segment, or by unknown voxels as ``unknown`` says (see :class:`UnknownPolicy`).
    ``trust_m``: with CENTRELINE / OCCUPIED, free space of a block no ray has passed in the last
    ``trust_m`` metres of the map's odometer counts as unknown (odometry drifted since it was seen).
    ``margin_per_m``, ``margin_max_m``: occupied voxels of a block last hit ``a`` odometer metres ago block
    within ``radius + min(margin_max_m, margin_per_m * a)`` (the surface has moved by the drift since).
    """
    A = _points(a, "segments_free: a", allow_f32=False)
    B = _points(b, "segments_free: b", allow_f32=False)
    if A.shape != B.shape:
        raise BadInput(f"segments_free: a and b must have the same shape, got {A.shape} and {B.shape}")
    r = float(radius)
    if not (math.isfinite(r) and r >= 0.0):
        raise BadInput(f"segments_free: radius must be finite and >= 0, got {radius!r}")
    t = float(trust_m)
    if not t > 0.0:
        raise BadInput(f"segments_free: trust_m must be > 0, got {trust_m!r}")
    mp, mm = float(margin_per_m), float(margin_max_m)
    if not (math.isfinite(mp) and mp >= 0.0 and math.isfinite(mm) and mm >= 0.0):
        raise BadInput(f"segments_free: margin_per_m and margin_max_m must be finite and >= 0, got {mp}, {mm}")
    return K.segments_free(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, A, B, r, unknown.value,
                           vmap.voxel_size_m, vmap.inv_voxel, vmap.bseen, vmap.odometer_m - t, vmap.bhit,
                           vmap.odometer_m, mp, mm)


def is_free_segment(vmap: VoxelMap, a: np.ndarray, b: np.ndarray, radius: float = 1.0,
                    unknown: UnknownPolicy = UnknownPolicy.CENTRELINE, trust_m: float = math.inf,
                    margin_per_m: float = 0.0, margin_max_m: float = 0.0) -> bool:
    """True if the segment a -> b (3,) keeps ``radius`` m from occupied voxels (see ``segments_free``)."""
    A = _vec3(a, "is_free_segment: a").reshape(1, 3)
    B = _vec3(b, "is_free_segment: b").reshape(1, 3)
    return bool(segments_free(vmap, A, B, radius, unknown, trust_m, margin_per_m, margin_max_m)[0])


class SegmentChecker:
    """The tree planners' edge check, all of it in one kernel call (:func:`kernels.planner_segment_free`): the
    planner's hot path (about 50 checks per planner call), so parameters are validated once here.

    A segment a -> b is free when (1) no occupied voxel centre lies within ``radius_m``; beyond the
    ``clearing_radius_m`` sphere around the vehicle (unknown counts as free inside it: the depth camera
    cannot see the vehicle's own surroundings) (2) occupied voxels of blocks last hit by a ray ``x``
    odometer metres ago block within ``radius_m + min(margin_max_m, margin_per_m * x)``, and (3) no unknown
    voxel lies within ``clearance_m`` (free voxels of blocks no ray passed in the last ``trust_m`` metres
    count as unknown; with a clearance below the voxel half-diagonal the centreline must also run through
    observed free voxels). Same answers as the equivalent sequence of :func:`is_free_segment` calls.
    """

    def __init__(self, radius_m: float, clearing_radius_m: float, margin_per_m: float = 0.0,
                 margin_max_m: float = 0.0, clearance_m: float = 0.0, trust_m: float = math.inf):
        vals = {"radius_m": radius_m, "clearing_radius_m": clearing_radius_m, "margin_per_m": margin_per_m,
                "margin_max_m": margin_max_m, "clearance_m": clearance_m}
        for k, v in vals.items():
            if not (math.isfinite(float(v)) and float(v) >= 0.0):
                raise BadInput(f"SegmentChecker: {k} must be finite and >= 0, got {v!r}")
        if not float(trust_m) > 0.0:
            raise BadInput(f"SegmentChecker: trust_m must be > 0, got {trust_m!r}")
        self.radius_m, self.clearing_radius_m = float(radius_m), float(clearing_radius_m)
        self.margin_per_m, self.margin_max_m = float(margin_per_m), float(margin_max_m)
        self.clearance_m, self.trust_m = float(clearance_m), float(trust_m)
        self._no_robot = np.zeros(3)

    def __call__(self, vmap: VoxelMap, a: np.ndarray, b: np.ndarray, robot: np.ndarray | None = None) -> bool:
        """Is a -> b ((3,) float64, map frame) free, with the vehicle at ``robot`` (None: no clearing sphere)?"""
        return bool(K.planner_segment_free(
            vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, a, b, self._no_robot if robot is None else robot,
            robot is not None, self.radius_m, self.clearing_radius_m, self.margin_per_m, self.margin_max_m,
            self.clearance_m, vmap.odometer_m - self.trust_m, vmap.voxel_size_m, vmap.inv_voxel, vmap.bseen,
            vmap.bhit, vmap.odometer_m))


def nearest_occupied(vmap: VoxelMap, point: np.ndarray, radius_m: float) -> tuple[float, np.ndarray] | None:
    """(distance m, centre (3,)) of the occupied voxel whose centre is nearest to ``point`` within
    ``radius_m``, or None if there is none."""
    p = _vec3(point, "nearest_occupied: point")
    r = _positive(radius_m, "nearest_occupied: radius_m")
    d, x, y, z = K.nearest_occupied(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, p[0], p[1], p[2], r,
                                    vmap.voxel_size_m, vmap.inv_voxel)
    return None if not math.isfinite(d) else (float(d), np.array([x, y, z]))


def surface_planes(vmap: VoxelMap, points_world: np.ndarray, half: int = 2, min_hits: int = 1,
                   max_flat: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The map's local plane at each point: (found (P,) bool, centroid (P, 3), unit normal (P, 3) pointing to
    the point's side); NaN rows where not found. The plane is fitted to the centres of the occupied voxels
    with at least ``min_hits`` hits in the (2 half + 1)^3 voxels around the point's voxel, and is found if
    there are >= 6 of them and their scatter is flat (smallest / middle eigenvalue <= ``max_flat``).
    Scan matching's query (``localization/mapmatch.py``)."""
    P = np.ascontiguousarray(_points(points_world, "surface_planes: points", allow_f32=False))
    if not (isinstance(half, int | np.integer) and 1 <= half <= 8):
        raise BadInput(f"surface_planes: half must be an integer in [1, 8], got {half!r}")
    if not 1 <= int(min_hits) <= 255:
        raise BadInput(f"surface_planes: min_hits must be in [1, 255], got {min_hits!r}")
    mf = _positive(max_flat, "surface_planes: max_flat")
    ok = np.isfinite(P).all(axis=1)  # non-finite rows are not found
    Pk = P if ok.all() else np.ascontiguousarray(P[ok])
    c = np.full((len(Pk), 3), np.nan)
    n = np.full((len(Pk), 3), np.nan)
    f = K.surface_planes(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, vmap.hits, Pk, int(half), int(min_hits), mf,
                         vmap.voxel_size_m, vmap.inv_voxel, c, n)
    if Pk is P:
        return f, c, n
    found = np.zeros(len(P), bool)
    ca = np.full((len(P), 3), np.nan)
    na = np.full((len(P), 3), np.nan)
    found[ok], ca[ok], na[ok] = f, c, n
    return found, ca, na


def _rays(origins: np.ndarray, dirs: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    D = _points(dirs, f"{what}: dirs", allow_f32=False)
    O = np.asarray(origins, dtype=np.float64)
    if O.ndim == 1:
        O = O.reshape(1, 3) if O.shape == (3,) else O
    if O.ndim != 2 or O.shape[1] != 3 or O.shape[0] not in (1, D.shape[0]):
        raise BadInput(f"{what}: origins must be (3,), (1, 3) or (R, 3) with R = len(dirs), got {O.shape}")
    return np.ascontiguousarray(O), D


def raycast(vmap: VoxelMap, origins: np.ndarray, dirs: np.ndarray, max_dist: float) -> RaycastResult:
    """First occupied voxel along each ray within ``max_dist`` m (unknown and free voxels pass).

    ``origins`` (3,) or (R, 3), ``dirs`` (R, 3) (normalised here). ``distance_m`` is where the ray
    enters the hit voxel.
    """
    O, D = _rays(origins, dirs, "raycast")
    md = _positive(max_dist, "raycast: max_dist")
    ijk, dist, hit = K.raycast(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, O, D, md, vmap.voxel_size_m,
                               vmap.inv_voxel)
    return RaycastResult(ijk, dist, hit)


def fov_ray_grid(hfov_deg: float, vfov_deg: float, n_u: int = 24, n_v: int = 18) -> np.ndarray:
    """(n_u * n_v, 3) unit rays in an optical frame (z forward, x right, y down) through the pixel centres
    of an n_u x n_v pinhole image with that field of view: the discretised FOV of Eq. 5.

    24 x 18 (the default) puts neighbouring rays about one 0.2 m voxel apart at 2.5 m for the IDS camera
    (84 x 68 deg, paper Table 1): 2 * 2.5 * tan(42 deg) / 24 = 0.19 m. Rotate by R_world_from_optical
    (``rays @ R.T``) before ``mark_inspected``.
    """
    if not (0 < hfov_deg < 180 and 0 < vfov_deg < 180 and n_u >= 1 and n_v >= 1):
        raise BadInput(f"fov_ray_grid: need 0 < fov < 180 deg and n >= 1, got {hfov_deg}, {vfov_deg}, {n_u}, {n_v}")
    u = ((np.arange(n_u) + 0.5) / n_u * 2 - 1) * math.tan(math.radians(hfov_deg) / 2)
    v = ((np.arange(n_v) + 0.5) / n_v * 2 - 1) * math.tan(math.radians(vfov_deg) / 2)
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


_NO_IJK = np.zeros((0, 3), np.int64)
_NO_DIST = np.zeros(0)
_NO_V = np.zeros(0, np.int64)


def mark_inspected(vmap: VoxelMap, origins: np.ndarray, dirs: np.ndarray, max_dist: float, d_sensed: float,
                   camera_idx: int | np.ndarray, count_only: bool = False, hits: bool = False,
                   sensed_near_m: float = 0.0, near_m: float = 0.0) -> int | tuple[int, RaycastResult]:
    """Inspection gain of a set of camera rays (paper Eq. 5-6) and, unless ``count_only``, record it.

    Parameters
    ----------
    origins : (3,) or (R, 3) ray origins (camera centres), world frame, m.
    dirs : (R, 3) ray directions (any length; the caller discretises each camera's FOV).
    max_dist : ray length (m). With ``count_only`` rays stop at d_sensed + 1 mm (no gain beyond).
    d_sensed : desired sensing distance (m; paper: 1.5 / 2.5 / 3.5 m).
    camera_idx : int or (R,) ints in [0, 254], the camera of each ray (stored with the min distance).
    count_only : evaluate without modifying the map (planner candidates).
    hits : also return what :func:`raycast` (same rays, ``max_dist``) returns, from the same walk; not
        with ``count_only`` (whose rays stop at d_sensed).
    sensed_near_m : with ``count_only``, a hit voxel gives no gain either when a voxel within this distance
        of it along the ray (rounded to whole voxels) was sensed: the same wall mapped again a little
        off by drifting odometry (see :func:`near_steps`). 0: the paper's Eq. 6.
    near_m : occupied voxels that a ray enters nearer than this (m) are passed through as if free: nothing
        is sensed nearer than the airframe allows (``Rig.inspection_near_m``). A camera centre inside an
        occupied voxel is then not counted as sensing it at 0 m (drifting odometry maps an old pass's wall
        where the drone flies later). 0: every hit counts, as in the paper. The hits returned with ``hits``
        follow the same rule.

    Returns
    -------
    Number of voxels newly sensed: hit (first occupied voxel on a ray) at distance <= d_sensed, not floor,
    and not sensed before (stored minimum distance > d_sensed). Distances are compared in mm.
    With ``hits``: (that number, RaycastResult).
    """
    O, D = _rays(origins, dirs, "mark_inspected")
    md = _positive(max_dist, "mark_inspected: max_dist")
    ds = _positive(d_sensed, "mark_inspected: d_sensed")
    c = _camera_idx(camera_idx, D.shape[0], "mark_inspected")
    nm = _near(near_m, min(md, ds), "mark_inspected")
    vmap.refresh_classes()
    seen = vmap._scratch(D.shape[0])
    if hits and count_only:
        raise BadInput("mark_inspected: hits=True needs count_only=False (count-only rays stop at d_sensed)")
    near = near_steps(vmap, sensed_near_m) if count_only else 0
    n = D.shape[0] if hits else 0
    ijk, dist = (np.full((n, 3), -1, np.int64), np.full(n, np.inf)) if hits else (_NO_IJK, _NO_DIST)
    vox = np.full(n, -1, np.int64) if hits else _NO_V
    gain = int(K.mark_inspected(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, vmap.min_mm, vmap.cam, vmap.nviews,
                                O, D, c, md, ds, bool(count_only), vmap.voxel_size_m, vmap.inv_voxel, seen, ijk,
                                dist, vox, near, nm))
    return (gain, RaycastResult(ijk, dist, np.isfinite(dist))) if hits else gain


SENSED_NEAR_MAX_M = 2.0  # the drift-aware gain looks at most this far along a ray (10 voxels at 0.2 m)


def near_steps(vmap: VoxelMap, sensed_near_m: float) -> int:
    """Voxel steps along a ray within which a sensed voxel takes a hit's gain away (drift-aware gain).

    With drifting odometry a wall met again after many metres is mapped a voxel or two off its first
    copy, and Eq. 6 counts the copy as new: the planner re-inspects it (measured: scenario I with drift
    reaches 68.6 % exploration, without 86.7 %). Looking ``round(sensed_near_m / voxel)`` voxels before and
    behind the hit along the ray for a sensed voxel recognises the copy."""
    r = float(sensed_near_m)
    if not (math.isfinite(r) and 0.0 <= r <= SENSED_NEAR_MAX_M):
        raise BadInput(f"sensed_near_m must be in [0, {SENSED_NEAR_MAX_M:g}] m, got {sensed_near_m!r}")
    return int(round(r / vmap.voxel_size_m))


def _near(near_m: float, max_dist: float, what: str) -> float:
    """A ray's near limit (m), checked: finite, >= 0 and below ``max_dist`` (the ray length or d_sensed)."""
    r = float(near_m)
    if not (math.isfinite(r) and 0.0 <= r < max_dist):
        raise BadInput(f"{what}: near_m must be >= 0 and below the ray length and d_sensed ({max_dist:g} m), "
                       f"got {near_m!r}")
    return r


def _camera_idx(camera_idx: int | np.ndarray, n_rays: int, what: str) -> np.ndarray:
    """Camera of each ray as the kernel wants it: contiguous int64, one value or one per ray, in [0, 254]."""
    c = np.ascontiguousarray(np.asarray(camera_idx, dtype=np.int64).reshape(-1))
    # one reduction: negative values wrap to huge unsigned ones (the replay checks 3536 rays per trigger)
    if c.shape[0] not in (1, n_rays) or (c.size and int(c.view(np.uint64).max()) > 254):
        raise BadInput(f"{what}: camera_idx must be one int or one per ray, each in [0, 254]")
    return c


class _RigRays:
    """A rig's base_link rays, validated once (origins_base / dirs_base (R, 3), camera_idx, max_dist,
    d_sensed, near_m as in :func:`mark_inspected`) for the per-pose markers below."""

    def __init__(self, origins_base: np.ndarray, dirs_base: np.ndarray, camera_idx: np.ndarray, max_dist: float,
                 d_sensed: float, near_m: float, what: str):
        O, D = _rays(origins_base, dirs_base, what)
        self.origins_base = np.ascontiguousarray(np.broadcast_to(O, D.shape), dtype=np.float64)
        self.dirs_base = D
        self.camera_idx = _camera_idx(camera_idx, D.shape[0], what)
        self.max_dist = _positive(max_dist, f"{what}: max_dist")
        self.d_sensed = _positive(d_sensed, f"{what}: d_sensed")
        self.near_m = _near(near_m, min(self.max_dist, self.d_sensed), what)


class YawedGain(_RigRays):
    """``mark_inspected(..., count_only=True)`` for one rig's rays at many (position, yaw) viewpoints: the
    planner's hot path. Inputs are validated once here; each call rotates the rays in a kernel into
    preallocated buffers and runs the ray walk (no per-call checks or allocations)."""

    def __init__(self, origins_base: np.ndarray, dirs_base: np.ndarray, camera_idx: np.ndarray,
                 max_dist: float, d_sensed: float, near_n: int = 0, near_m: float = 0.0):
        """``near_n``: voxel steps of the drift-aware check (:func:`near_steps`; 0: Eq. 6 as in the paper)."""
        super().__init__(origins_base, dirs_base, camera_idx, max_dist, d_sensed, near_m, "YawedGain")
        self._O = np.empty_like(self.origins_base)
        self._D = np.empty_like(self.dirs_base)
        self.near_n = int(near_n)
        if not 0 <= self.near_n <= 20:
            raise BadInput(f"YawedGain: near_n must be in [0, 20], got {near_n!r}")

    def __call__(self, vmap: VoxelMap, p: np.ndarray, yaw: float) -> int:
        """Voxels the rays would newly sense from base_link at ``p`` (3,) with ``yaw`` (rad), level."""
        vmap.refresh_classes()
        seen = vmap._scratch(self._D.shape[0])
        return K.yawed_gain(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, vmap.min_mm, vmap.cam, vmap.nviews,
                            self.origins_base, self.dirs_base, self.camera_idx, float(p[0]), float(p[1]),
                            float(p[2]), float(yaw), self._O, self._D, self.max_dist, self.d_sensed,
                            vmap.voxel_size_m, vmap.inv_voxel, seen, self.near_n, self.near_m)


class PosedMarks(_RigRays):
    """``mark_inspected(..., hits=True)`` of one rig's rays at successive base_link poses: the replay marks
    every camera trigger this way. The rays are validated once; each call maps them to the pose and walks
    them in one kernel, into buffers that the next call overwrites."""

    def __init__(self, origins_base: np.ndarray, dirs_base: np.ndarray, camera_idx: np.ndarray,
                 max_dist: float, d_sensed: float, near_m: float = 0.0):
        super().__init__(origins_base, dirs_base, camera_idx, max_dist, d_sensed, near_m, "PosedMarks")
        n = self.dirs_base.shape[0]
        self.origins = np.empty_like(self.origins_base)  # the last call's rays, map frame
        self.dirs = np.empty_like(self.dirs_base)
        self.ijk = np.empty((n, 3), np.int64)  # the last call's first hits (-1 / inf: none), as raycast's
        self.distance_m = np.empty(n)
        self.voxel = np.empty(n, np.int64)  # their flat voxel indices (-1: none); a voxel's index never changes

    def __call__(self, vmap: VoxelMap, T_map_from_base: np.ndarray) -> int:
        """Mark the rays from base_link pose ``T_map_from_base`` (4, 4); returns the voxels newly sensed
        (as :func:`mark_inspected`). ``origins``, ``dirs``, ``ijk`` and ``distance_m`` then hold this call's rays
        and their first hits, ``voxel`` the hits' flat voxel indices."""
        T = np.asarray(T_map_from_base, dtype=np.float64)
        if T.shape != (4, 4) or not math.isfinite(float(T[:3].sum())):
            raise BadInput(f"PosedMarks: the pose must be a finite (4, 4) matrix, got shape {T.shape}")
        vmap.refresh_classes()
        seen = vmap._scratch(self.dirs.shape[0])
        return int(K.posed_marks(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, vmap.min_mm, vmap.cam, vmap.nviews,
                                 self.origins_base, self.dirs_base, self.camera_idx, np.ascontiguousarray(T[:3, :3]),
                                 np.ascontiguousarray(T[:3, 3]), self.origins, self.dirs, self.max_dist,
                                 self.d_sensed, vmap.voxel_size_m, vmap.inv_voxel, seen, self.ijk, self.distance_m,
                                 self.voxel, self.near_m))


# --- walls ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WallParams:
    """Search window of ``detect_walls``.

    search_half_m : half size (m) of the horizontal square searched around the position.
    along_half_m : only voxels within this distance along the axis estimate the wall offsets.
    z_below_m, z_above_m : vertical band (m) around the position height.
    max_normal_z : |free-side normal z| below which a voxel counts as a wall face.
    min_voxels : voxels needed to call a wall seen (and to trust the axis estimate).
    max_axis_turn_deg : an axis estimate more than this from the hint is not taken (the hint is kept and
        ``WallEstimate.axis_rejected`` set): a tunnel does not turn that much between two checks, so such
        faces are something else (a portal, a recess, a niche). In (0, 90]; 90 takes every estimate.
    """

    search_half_m: float = 8.0
    along_half_m: float = 3.0
    z_below_m: float = 3.0
    z_above_m: float = 3.0
    max_normal_z: float = 0.5
    min_voxels: int = 12
    max_axis_turn_deg: float = 30.0


@dataclass(frozen=True)
class WallEstimate:
    """Local tunnel axis and wall offsets around a position.

    axis_dir : (3,) unit horizontal axis direction (sign follows the hint).
    left_offset_m / right_offset_m : distance (m) from the position to the left / right wall face along
        left = z x axis (nan if unseen). width_m : their sum (nan unless both are seen).
    """

    axis_dir: np.ndarray
    left_offset_m: float
    right_offset_m: float
    width_m: float
    seen_left: bool
    seen_right: bool
    n_left: int = 0
    n_right: int = 0
    axis_rejected: bool = False  # the faces gave an axis beyond ``WallParams.max_axis_turn_deg``: the hint kept


def detect_walls(vmap: VoxelMap, position: np.ndarray, axis_hint: np.ndarray,
                 params: WallParams | None = None) -> WallEstimate:
    """Estimate the local tunnel axis and both wall positions from occupied voxels around ``position``.

    The axis is the horizontal direction most perpendicular to the wall faces' free-side normals (smallest
    eigenvector of their 2x2 scatter), signed like ``axis_hint``; with too few wall voxels, or farther than
    ``max_axis_turn_deg`` from the hint, it is the hint.
    Each offset is the median lateral coordinate of the wall-face voxel centres on that side (faces whose
    normal points back towards the position) within ``along_half_m`` along the axis.
    """
    wp = params or WallParams()
    if not 0.0 < wp.max_axis_turn_deg <= 90.0:
        raise BadInput(f"detect_walls: max_axis_turn_deg must be in (0, 90], got {wp.max_axis_turn_deg!r}")
    pos = _vec3(position, "detect_walls: position")
    hint = _vec3(axis_hint, "detect_walls: axis_hint")
    h = np.array([hint[0], hint[1], 0.0])
    if np.linalg.norm(h) < 1e-9:
        raise BadInput("detect_walls: axis_hint must have a horizontal component")
    h /= np.linalg.norm(h)
    vmap.refresh_classes()
    lo = np.floor((pos - [wp.search_half_m, wp.search_half_m, wp.z_below_m]) * vmap.inv_voxel).astype(np.int64)
    hi = np.floor((pos + [wp.search_half_m, wp.search_half_m, wp.z_above_m]) * vmap.inv_voxel).astype(np.int64)
    ijk, nrm, cls = K.gather_surface(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, lo, hi)
    nh = np.hypot(nrm[:, 0], nrm[:, 1])
    sel = (cls == K.CLS_WALL) & (np.abs(nrm[:, 2]) < wp.max_normal_z) & (nh > 1e-6)
    c = voxel_centres(vmap, ijk[sel])
    n2 = nrm[sel, :2] / nh[sel, None]
    axis = h
    rejected = False
    if n2.shape[0] >= wp.min_voxels:
        S = n2.T @ n2
        w, V = np.linalg.eigh(S)
        a2 = V[:, 0]
        axis = np.array([a2[0], a2[1], 0.0])
        if axis @ h < 0:
            axis = -axis
        if float(axis @ h) < math.cos(math.radians(wp.max_axis_turn_deg)) - 1e-12:
            axis, rejected = h, True
    left = np.array([-axis[1], axis[0], 0.0])
    rel = c - pos
    t = rel @ axis
    s = rel @ left
    ns = n2 @ left[:2]
    near = np.abs(t) <= wp.along_half_m
    on_left = near & (s > 0) & (ns < 0)
    on_right = near & (s < 0) & (ns > 0)
    nl, nr = int(on_left.sum()), int(on_right.sum())
    seen_l, seen_r = nl >= wp.min_voxels, nr >= wp.min_voxels
    lo_m = float(np.median(s[on_left])) if seen_l else math.nan
    ro_m = float(np.median(-s[on_right])) if seen_r else math.nan
    width = lo_m + ro_m if (seen_l and seen_r) else math.nan
    return WallEstimate(axis, lo_m, ro_m, width, seen_l, seen_r, nl, nr, rejected)


# --- snapshots -------------------------------------------------------------------------------------------
SNAPSHOT_FIELDS = ("ijk", "centre_m", "state", "flags", "hits", "weight_q", "weight", "inspected",
                   "min_dist_mm", "min_dist_m", "camera_idx", "n_views", "surface_class")


def to_arrays(vmap: VoxelMap, observed_only: bool = True) -> dict[str, np.ndarray]:
    """Snapshot as plain arrays, voxels sorted by (i, j, k); surface classes refreshed first.

    Keys: ``voxel_size_m`` (0-d), ``ijk`` (N, 3) int32, ``centre_m`` (N, 3) float64, ``state`` uint8
    (0 unknown / 1 free / 2 occupied), ``flags`` uint8 (raw bits, see kernels), ``hits`` uint8,
    ``weight_q`` uint32 (2^-16 units) and ``weight`` float64, ``inspected`` bool, ``min_dist_mm`` uint16
    (65535 never) and ``min_dist_m`` float32 (nan never), ``camera_idx`` int16 (-1 none), ``n_views``
    uint8, ``surface_class`` uint8 (:class:`SurfaceClass`). With ``observed_only`` the voxels that carry
    no information (unknown, never hit, never inspected) are left out.
    """
    vmap.refresh_classes()
    n = vmap.n_blocks
    nv = n * K.BLOCK_VOXELS
    flags = vmap.flags[:nv]
    hits = vmap.hits[:nv]
    min_mm = vmap.min_mm[:nv]
    if observed_only:
        keep = np.flatnonzero(((flags & 3) != 0) | (hits > 0) | (min_mm != K.MIN_MM_NEVER) | (vmap.nviews[:nv] > 0))
    else:
        keep = np.arange(nv)
    slot = keep // K.BLOCK_VOXELS
    lv = keep % K.BLOCK_VOXELS
    local = np.stack([lv >> 6, (lv >> 3) & 7, lv & 7], axis=1)
    ijk = vmap.blk[slot, :3].astype(np.int64) * K.BLOCK_SIDE + local
    order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    keep = keep[order]
    ijk = ijk[order]
    f = vmap.flags[keep]
    state = np.where((f & K.OCC) != 0, K.STATE_OCCUPIED, np.where((f & K.FREE) != 0, K.STATE_FREE,
                                                                   K.STATE_UNKNOWN)).astype(np.uint8)
    mm = vmap.min_mm[keep]
    cam = vmap.cam[keep]
    wq = vmap.weight[keep]
    return {
        "voxel_size_m": np.array(vmap.voxel_size_m),
        "ijk": ijk.astype(np.int32),
        "centre_m": voxel_centres(vmap, ijk),
        "state": state,
        "flags": f.copy(),
        "hits": vmap.hits[keep].copy(),
        "weight_q": wq.copy(),
        "weight": wq.astype(np.float64) / K.WEIGHT_ONE,
        "inspected": (f & K.INSPECTED) != 0,
        "min_dist_mm": mm.copy(),
        "min_dist_m": np.where(mm == K.MIN_MM_NEVER, np.nan, mm / 1000.0).astype(np.float32),
        "camera_idx": np.where(cam == K.CAM_NONE, -1, cam.astype(np.int16)).astype(np.int16),
        "n_views": vmap.nviews[keep].copy(),
        "surface_class": ((f & K.CLASS_MASK) >> K.CLASS_SHIFT).astype(np.uint8),
    }


def from_arrays(arrays: dict[str, np.ndarray], params: MapParams | None = None) -> VoxelMap:
    """Rebuild a map from ``to_arrays`` output (``ijk``, ``flags``, ``hits``, ``weight_q``, ``min_dist_mm``,
    ``camera_idx``, ``n_views``); ``params.voxel_size_m`` must match ``arrays['voxel_size_m']``."""
    try:
        vs = float(arrays["voxel_size_m"])
        ijk = np.asarray(arrays["ijk"], dtype=np.int64).reshape(-1, 3)
        cols = {k: np.asarray(arrays[k]) for k in ("flags", "hits", "weight_q", "min_dist_mm", "camera_idx",
                                                   "n_views")}
    except KeyError as e:
        raise BadInput(f"from_arrays: missing array {e}") from None
    p = params or MapParams(voxel_size_m=vs)
    if abs(p.voxel_size_m - vs) > 1e-12:
        raise BadInput(f"from_arrays: voxel size {vs} m differs from params ({p.voxel_size_m} m)")
    if any(c.shape[0] != ijk.shape[0] for c in cols.values()):
        raise BadInput("from_arrays: arrays have different lengths")
    bcoords, inv = np.unique(ijk >> K.BLOCK_SHIFT, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    p = dataclasses.replace(p, initial_blocks=max(p.initial_blocks, bcoords.shape[0] + 1))
    vmap = VoxelMap(p)
    slots = np.empty(bcoords.shape[0], np.int64)
    for b in range(bcoords.shape[0]):
        slots[b] = K.alloc_slot(vmap.hkeys, vmap.hvals, vmap.blk, vmap.dlist, vmap.meta, int(bcoords[b, 0]),
                                int(bcoords[b, 1]), int(bcoords[b, 2]))
    li = ijk & K.LOCAL_MASK
    v = slots[inv] * K.BLOCK_VOXELS + ((li[:, 0] << 6) | (li[:, 1] << 3) | li[:, 2])
    f = cols["flags"].astype(np.uint8)
    vmap.flags[v] = f
    vmap.hits[v] = cols["hits"]
    vmap.weight[v] = cols["weight_q"]
    vmap.min_mm[v] = cols["min_dist_mm"]
    vmap.cam[v] = np.where(cols["camera_idx"] < 0, K.CAM_NONE, cols["camera_idx"]).astype(np.uint8)
    vmap.nviews[v] = cols["n_views"]
    slot_of = slots[inv]
    np.add.at(vmap.blk[:, 3], slot_of[(f & K.OCC) != 0], 1)
    np.add.at(vmap.blk[:, 4], slot_of[(f & 3) != 0], 1)
    np.add.at(vmap.blk[:, 7], slot_of[(f & K.FREE) != 0], 1)
    vmap.refresh_classes()
    return vmap


def maps_equal(a: VoxelMap, b: VoxelMap) -> bool:
    """True if both maps expose the same voxels with the same fields (storage order does not matter)."""
    sa, sb = to_arrays(a), to_arrays(b)
    return all(np.array_equal(sa[k], sb[k], equal_nan=sa[k].dtype.kind == "f") for k in sa)
