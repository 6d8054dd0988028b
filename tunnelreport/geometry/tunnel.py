"""The parametric tunnel: centreline, cross-section profile, surface coordinates and a triangle mesh.

Frames and coordinates (DESIGN.md section 3):

- ``map``: x along the tunnel axis at the portal, y to the left, z up (ENU-like, REP 103). The
  centreline starts at the origin heading +x, at floor level (z = 0 is the floor at the centreline).
- Chainage ``s`` (m): arc length along the centreline.
- Local cross-section coordinates at chainage s: ``y_l`` lateral (to the left of the direction of
  increasing s) and ``z_l`` height above the centreline's floor level.
- Ring coordinate ``u`` (m): arc length around the profile, starting at the base of the **right**
  wall (y_l = -width/2, z_l = 0, looking towards increasing s), going up the right wall, over the
  crown, down the left wall and back across the floor. The lining's developed view is (s, u).
- Regions: ``floor`` (the invert, including a track bench), ``wall`` (below the spring line) and
  ``ceiling`` (the arch above it). The "half tunnel" of the paper is the right half, u <= u_crown.

The centreline is a chain of straight and circular-arc pieces in the horizontal plane with an
optional constant grade. Everything here is pure geometry; the Open3D raycasting scene is built on
demand for the sensor models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from tunnelreport.config import load_dataclass, read_toml
from tunnelreport.errors import ConfigError


class Region(IntEnum):
    FLOOR = 0
    WALL = 1
    CEILING = 2
    CATENARY = 3
    TAG = 4


# ----------------------------------------------------------------------------------------------
# Specification (the documented TOML schema; see presets/tunnel/*.toml)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProfileSpec:
    """Cross-section. ``horseshoe``: vertical walls and a semicircular arch of radius width/2;
    ``circular``: a circle of diameter width cut by a flat floor so that the clear height is
    height; ``rectangular-arch``: vertical walls and a segmental roof arch of rise ``arch_rise_m``."""

    kind: Literal["horseshoe", "circular", "rectangular-arch"] = "horseshoe"
    width_m: float = 7.0
    height_m: float = 9.0
    arch_rise_m: float = 1.5


@dataclass(frozen=True)
class BenchSpec:
    """A raised track bench along one side of the floor (the real tunnel: ~1.2 m on one side)."""

    side: Literal["left", "right"] = "right"
    width_m: float = 3.0
    height_m: float = 1.2


@dataclass(frozen=True)
class FloorSpec:
    """Uneven floor: smooth deterministic bumps of ``roughness_m`` amplitude (0 = flat)."""

    roughness_m: float = 0.0
    wavelength_m: float = 3.0


@dataclass(frozen=True)
class SegmentSpec:
    """One centreline piece: ``straight`` of length_m, or ``arc`` of length_m and radius_m."""

    kind: Literal["straight", "arc"] = "straight"
    length_m: float = 10.0
    radius_m: float = 0.0
    turn: Literal["left", "right"] = "left"


@dataclass(frozen=True)
class CatenarySpec:
    """A contact wire along the tunnel (an obstacle for the depth camera and the planner)."""

    height_m: float = 6.0
    lateral_m: float = 0.0
    diameter_m: float = 0.03


@dataclass(frozen=True)
class AprilTagSpec:
    """AprilTags (36h11) laid flat on the floor every ``spacing_m`` from ``start_m``."""

    spacing_m: float = 5.0
    start_m: float = 3.0
    size_m: float = 0.4
    lateral_m: float = 0.0


@dataclass(frozen=True)
class MeshSpec:
    """Mesh resolution along the tunnel and around the profile (m)."""

    ds_m: float = 0.25
    du_m: float = 0.15


@dataclass(frozen=True)
class SiteLimitsSpec:
    """The site's flight limits for missions flown in this tunnel (unset: the planner's Table 3 defaults).

    The paper's real test (section 4): 0.5 m/s, 5 m under a catenary at about 6 m, 1.5 m from obstacles.
    """

    max_speed_m_s: float | None = None
    max_height_m: float | None = None
    safety_distance_m: float | None = None


@dataclass(frozen=True)
class TunnelSpec:
    name: str
    centreline: tuple[SegmentSpec, ...]
    profile: ProfileSpec = field(default_factory=ProfileSpec)
    bench: BenchSpec | None = None
    floor: FloorSpec = field(default_factory=FloorSpec)
    catenary: CatenarySpec | None = None
    apriltags: AprilTagSpec | None = None
    mesh: MeshSpec = field(default_factory=MeshSpec)
    limits: SiteLimitsSpec = field(default_factory=SiteLimitsSpec)
    grade_pct: float = 0.0
    seed: int = 0
    description: str = ""

    def validate(self, where: str = "tunnel") -> TunnelSpec:
        p = self.profile
        if p.width_m <= 0 or p.height_m <= 0:
            raise ConfigError(f"{where}: [profile] width_m and height_m must be positive")
        if p.kind == "horseshoe" and p.height_m < p.width_m / 2:
            raise ConfigError(f"{where}: [profile] horseshoe needs height_m >= width_m/2")
        if p.kind == "circular" and not p.width_m / 2 < p.height_m <= p.width_m:
            raise ConfigError(f"{where}: [profile] circular needs width_m/2 < height_m <= width_m")
        if p.kind == "rectangular-arch" and not 0 < p.arch_rise_m < min(p.height_m, p.width_m / 2 + 1e-9):
            raise ConfigError(f"{where}: [profile] arch_rise_m must be in (0, min(height, width/2))")
        if not self.centreline:
            raise ConfigError(f"{where}: [[centreline]] needs at least one segment")
        for i, seg in enumerate(self.centreline):
            if seg.length_m <= 0:
                raise ConfigError(f"{where}: centreline[{i}].length_m must be positive")
            if seg.kind == "arc" and seg.radius_m <= p.width_m / 2:
                raise ConfigError(f"{where}: centreline[{i}].radius_m must exceed half the tunnel width")
        if self.bench is not None and not 0 < self.bench.width_m < p.width_m:
            raise ConfigError(f"{where}: [bench] width_m must be in (0, profile width)")
        if self.mesh.ds_m <= 0 or self.mesh.du_m <= 0:
            raise ConfigError(f"{where}: [mesh] ds_m and du_m must be positive")
        for k in ("max_speed_m_s", "max_height_m", "safety_distance_m"):
            v = getattr(self.limits, k)
            if v is not None and not v > 0:
                raise ConfigError(f"{where}: [limits] {k} must be positive, got {v}")
        return self


def load_tunnel_spec(name_or_path: str | Path) -> TunnelSpec:
    """A shipped preset (``rome-sim``, ``italy-real``, ...) or a user TOML file of the same schema."""
    data, where = read_toml(name_or_path, "tunnel")
    return load_dataclass(TunnelSpec, data, where).validate(where)


# ----------------------------------------------------------------------------------------------
# Centreline
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Piece:
    s0: float
    length: float
    p0: np.ndarray  # (2,) start xy
    heading0: float  # rad
    curvature: float  # 1/m, + = left


class Centreline:
    """Planar chain of straight / arc pieces; ``z = grade * s``."""

    def __init__(self, segments: tuple[SegmentSpec, ...], grade_pct: float = 0.0):
        self.grade = grade_pct / 100.0
        pieces = []
        s, p, h = 0.0, np.zeros(2), 0.0
        for seg in segments:
            k = 0.0 if seg.kind == "straight" else (1.0 if seg.turn == "left" else -1.0) / seg.radius_m
            pieces.append(_Piece(s, seg.length_m, p.copy(), h, k))
            p, h = self._advance(p, h, k, seg.length_m)
            s += seg.length_m
        self.pieces = pieces
        self.length = s
        self._s0 = np.array([pc.s0 for pc in pieces])

    @staticmethod
    def _advance(p: np.ndarray, h: float, k: float, ds):
        ds = np.asarray(ds, dtype=float)
        if k == 0.0:
            xy = p + np.stack([np.cos(h) * ds, np.sin(h) * ds], axis=-1)
            return xy, np.full_like(ds, h) if ds.ndim else h
        hh = h + k * ds
        xy = p + np.stack([(np.sin(hh) - np.sin(h)) / k, (np.cos(h) - np.cos(hh)) / k], axis=-1)
        return xy, hh

    def frame(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline point (N,3), unit tangent (N,3) and unit left normal (N,3) at chainages s (N,).

        Chainages outside [0, length] extrapolate the first / last piece (straight continuation
        for a straight piece, the arc for an arc).
        """
        s = np.atleast_1d(np.asarray(s, dtype=float))
        idx = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self.pieces) - 1)
        xy = np.empty((s.size, 2))
        head = np.empty(s.size)
        for i, pc in enumerate(self.pieces):
            m = idx == i
            if m.any():
                xy[m], head[m] = self._advance(pc.p0, pc.heading0, pc.curvature, s[m] - pc.s0)
        p = np.column_stack([xy, self.grade * s])
        t = np.column_stack([np.cos(head), np.sin(head), np.full(s.size, self.grade)])
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        n = np.column_stack([-np.sin(head), np.cos(head), np.zeros(s.size)])
        return p, t, n

    def heading(self, s) -> np.ndarray:
        _, t, _ = self.frame(s)
        return np.arctan2(t[:, 1], t[:, 0])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest centreline chainage for points (N,3): returns (s, y_l, z_l).

        Exact for straight and arc pieces; clipped to [0, length] except past the ends, where the
        end pieces are extended so that points beyond the portals get s < 0 or s > length.
        """
        P = np.atleast_2d(np.asarray(points, dtype=float))
        best_d = np.full(len(P), np.inf)
        best_s = np.zeros(len(P))
        last = len(self.pieces) - 1
        for i, pc in enumerate(self.pieces):
            lo = -np.inf if i == 0 else 0.0
            hi = np.inf if i == last else pc.length
            rel = P[:, :2] - pc.p0
            if pc.curvature == 0.0:
                d = np.array([math.cos(pc.heading0), math.sin(pc.heading0)])
                ds = np.clip(rel @ d, lo, hi)
            else:
                r = 1.0 / pc.curvature  # signed radius (+ left)
                centre = pc.p0 + r * np.array([-math.sin(pc.heading0), math.cos(pc.heading0)])
                v = P[:, :2] - centre
                ang0 = math.atan2(pc.p0[1] - centre[1], pc.p0[0] - centre[0])
                ang = np.arctan2(v[:, 1], v[:, 0])
                dang = np.angle(np.exp(1j * (ang - ang0)))  # wrapped
                ds = dang * r  # arc length along the piece (sign follows the turn)
                ds = np.where(ds < -math.pi * abs(r) / 2, ds + 2 * math.pi * abs(r), ds)
                ds = np.clip(ds, max(lo, -0.25 * math.pi * abs(r)), min(hi, 1.5 * math.pi * abs(r)))
            xy, _ = self._advance(pc.p0, pc.heading0, pc.curvature, ds)
            dist = np.linalg.norm(P[:, :2] - xy, axis=1)
            better = dist < best_d
            best_d[better] = dist[better]
            best_s[better] = pc.s0 + ds[better]
        c, _, n = self.frame(best_s)
        y_l = np.einsum("ij,ij->i", P - c, n)
        z_l = P[:, 2] - c[:, 2]
        return best_s, y_l, z_l


# ----------------------------------------------------------------------------------------------
# Cross-section profile
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Profile:
    """A closed polyline in (y_l, z_l), ordered by the ring coordinate u (see module docstring)."""

    yz: np.ndarray  # (M, 2) vertices, closed (last != first; the floor edge closes it)
    u: np.ndarray  # (M,) ring coordinate of each vertex
    region: np.ndarray  # (M,) Region of the edge from vertex i to vertex i+1
    perimeter: float
    u_crown: float  # ring coordinate of the crown (top, y_l = 0)
    lining_length: float  # u where the lining ends and the floor starts (base of the left wall)


def _arc(cy: float, cz: float, r: float, a0: float, a1: float, du: float) -> np.ndarray:
    n = max(2, int(math.ceil(abs(a1 - a0) * r / du)) + 1)
    a = np.linspace(a0, a1, n)
    return np.column_stack([cy + r * np.cos(a), cz + r * np.sin(a)])


def _crown_arc(cz: float, r: float, a0: float, a_crown: float, a1: float, du: float) -> np.ndarray:
    """An arc through the crown with a vertex exactly at the crown (so the clear height is exact)."""
    return np.vstack([_arc(0.0, cz, r, a0, a_crown, du), _arc(0.0, cz, r, a_crown, a1, du)[1:]])


def _line(p0, p1, du: float) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = max(2, int(math.ceil(np.linalg.norm(p1 - p0) / du)) + 1)
    return p0 + np.linspace(0, 1, n)[:, None] * (p1 - p0)


def build_profile(spec: ProfileSpec, bench: BenchSpec | None, du: float) -> Profile:
    """Sample the profile as a closed polyline ordered by u (right wall base -> crown -> left wall
    -> floor). A bench raises the base of the wall on its side to the bench top."""
    w, H = spec.width_m, spec.height_m
    hw = w / 2
    if bench is not None and spec.kind == "circular":
        raise ConfigError("tunnel: [bench] is supported for horseshoe and rectangular-arch profiles only")
    z_right = bench.height_m if bench is not None and bench.side == "right" else 0.0
    z_left = bench.height_m if bench is not None and bench.side == "left" else 0.0
    parts: list[tuple[np.ndarray, Region]] = []
    if spec.kind in ("horseshoe", "rectangular-arch"):
        if spec.kind == "horseshoe":
            spring, R, cz = H - hw, hw, H - hw
        else:
            rise = spec.arch_rise_m
            spring = H - rise
            R = (hw**2 + rise**2) / (2 * rise)  # segmental arch through both springers and the crown
            cz = H - R
        th_r = math.atan2(spring - cz, -hw)
        th_l = math.atan2(spring - cz, hw)
        parts.append((_line((-hw, z_right), (-hw, spring), du), Region.WALL))
        parts.append((_crown_arc(cz, R, th_r, math.pi / 2, th_l, du), Region.CEILING))
        parts.append((_line((hw, spring), (hw, z_left), du), Region.WALL))
        y_floor = hw
    else:  # circular: circle of radius hw centred at H - hw, cut by the floor z = 0
        R = hw
        cz = H - R
        y_floor = math.sqrt(max(R**2 - cz**2, 0.0))
        th_rf = math.atan2(-cz, -y_floor)  # in (-pi, -pi/2]
        th_lf = math.atan2(-cz, y_floor) - 2 * math.pi
        parts.append((_arc(0.0, cz, R, th_rf, -math.pi, du), Region.WALL))
        parts.append((_crown_arc(cz, R, -math.pi, -1.5 * math.pi, -2 * math.pi, du), Region.CEILING))
        parts.append((_arc(0.0, cz, R, -2 * math.pi, th_lf, du), Region.WALL))
    floor_pts: list[tuple[float, float]] = [(y_floor, z_left)]
    if bench is not None and bench.side == "left":
        floor_pts += [(y_floor - bench.width_m, bench.height_m), (y_floor - bench.width_m, 0.0)]
    if bench is not None and bench.side == "right":
        floor_pts += [(-y_floor + bench.width_m, 0.0), (-y_floor + bench.width_m, bench.height_m)]
    floor_pts.append((-y_floor, z_right))
    for a, b in zip(floor_pts[:-1], floor_pts[1:], strict=True):
        parts.append((_line(a, b, du), Region.FLOOR))
    # vertices in order; the region of vertex i is that of the edge i -> i+1
    verts, regs = [], []
    for k, (pts, reg) in enumerate(parts):
        verts.append(pts[:-1] if k < len(parts) - 1 else pts[:-1])
        regs.append(np.full(len(pts) - 1, int(reg)))
    yz = np.vstack(verts)
    region = np.concatenate(regs).astype(np.int64)
    closed = np.vstack([yz, yz[:1]])
    seg_len = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    keep = seg_len > 1e-9
    yz, region, seg_len = yz[keep], region[keep], seg_len[keep]
    u = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    n_lining = sum(len(p) - 1 for p, r in parts if r != Region.FLOOR)
    crown_idx = int(np.argmax(yz[:n_lining, 1] - 1e-9 * np.abs(yz[:n_lining, 0])))
    return Profile(yz=yz, u=u, region=region, perimeter=float(seg_len.sum()),
                   u_crown=float(u[crown_idx]), lining_length=float(u[n_lining]) if n_lining < len(u)
                   else float(seg_len.sum()))


# ----------------------------------------------------------------------------------------------
# Tunnel = centreline x profile, with floor unevenness, mesh and raycasting
# ----------------------------------------------------------------------------------------------


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float64, map frame
    triangles: np.ndarray  # (T, 3) int32
    vertex_su: np.ndarray  # (V, 2) surface coordinates (s, u); NaN for non-lining parts
    triangle_region: np.ndarray  # (T,) Region

    def area(self, region: Region | None = None) -> float:
        v = self.vertices[self.triangles]
        a = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        if region is not None:
            a = a[self.triangle_region == int(region)]
        return float(a.sum())


@dataclass
class RayHits:
    t: np.ndarray  # (N,) distance along the (unit) ray, inf for no hit
    s: np.ndarray  # (N,) chainage of the hit (NaN where no lining hit)
    u: np.ndarray  # (N,) ring coordinate
    normal: np.ndarray  # (N, 3) unit surface normal facing the ray origin
    region: np.ndarray  # (N,) Region, -1 for no hit
    primitive: np.ndarray  # (N,) triangle id, -1 for no hit

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


def _raycasting_scene(vertices, triangles: np.ndarray):
    """An Open3D (Embree) raycasting scene of one triangle mesh; ``vertices`` (V, 3) or an Open3D float32
    tensor of them (a buffer several scenes share: only the triangles that index it differ)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    tm = o3d.t.geometry.TriangleMesh()
    tm.vertex.positions = (vertices if isinstance(vertices, o3d.core.Tensor)
                           else o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)))
    tm.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, np.int32))
    scene.add_triangles(tm)
    return scene


class _NearScenes:
    """Raycasting scenes of the triangles near a cell of space, for casts that need hits within a distance.

    A ray from a point in cell C whose hit is within ``max_dist`` hits a triangle whose centroid is within
    ``max_dist + r_tri + h`` of C's centre (``r_tri``: the largest centroid-to-vertex distance of the
    mesh, ``h``: the cell's half diagonal). The scene of those triangles gives that ray the hit of the whole
    mesh (the nearest hit among the triangles that can be nearest). Scenes are built on first use and the
    most recently used ``keep`` are kept (a flight moves through the cells in order).
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, cell_m: float = 4.0, keep: int = 16):
        import open3d as o3d
        from scipy.spatial import cKDTree

        self.triangles = np.ascontiguousarray(triangles, np.int32)
        corners = np.asarray(vertices, np.float64)[self.triangles]
        centroids = corners.mean(axis=1)
        self.r_tri = float(np.linalg.norm(corners - centroids[:, None], axis=2).max(initial=0.0))
        self._tree = cKDTree(centroids)
        # every scene indexes the whole vertex buffer (uploaded once); only its triangles differ
        self._positions = o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32))
        self.cell_m = float(cell_m)
        self.keep = int(keep)
        self._scenes: dict[tuple[int, int, int, int], object] = {}

    def scene(self, origins: np.ndarray, max_dist: float):
        """The scene for rays from ``origins`` (N, 3) with hits needed within ``max_dist`` (m), or None when
        the origins are not all in one cell (or not finite): the caller casts on the whole mesh."""
        if len(origins) == 0 or not math.isfinite(max_dist):
            return None
        x, y, z = (float(v) for v in origins[0])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return None
        cm = self.cell_m
        c = (math.floor(x / cm), math.floor(y / cm), math.floor(z / cm))
        if len(origins) > 1 and not (np.floor(np.asarray(origins, np.float64) / cm) == c).all():
            return None
        key = (*c, math.ceil(max_dist))  # the distance rounded up to the metre
        sc = self._scenes.pop(key, None)
        if sc is None:
            centre = (np.array(c, np.float64) + 0.5) * cm
            reach = key[3] + self.r_tri + 0.5 * math.sqrt(3.0) * self.cell_m + 1e-6
            near = np.sort(np.asarray(self._tree.query_ball_point(centre, reach), np.int64))  # the mesh's order
            sc = _raycasting_scene(self._positions, self.triangles[near])
            if len(self._scenes) >= self.keep:
                self._scenes.pop(next(iter(self._scenes)))
        self._scenes[key] = sc  # most recent last
        return sc


class Tunnel:
    """A built tunnel: geometry queries, a triangle mesh and an Open3D raycasting scene."""

    def __init__(self, spec: TunnelSpec):
        self.spec = spec.validate(spec.name)
        self.centreline = Centreline(spec.centreline, spec.grade_pct)
        self.profile = build_profile(spec.profile, spec.bench, spec.mesh.du_m)
        self.length = self.centreline.length
        self._rng_phase = np.random.default_rng(spec.seed).uniform(0, 2 * np.pi, size=6)

    @classmethod
    def from_preset(cls, name_or_path: str | Path) -> Tunnel:
        return cls(load_tunnel_spec(name_or_path))

    # -- geometry ---------------------------------------------------------------------------
    def floor_offset(self, s, y_l) -> np.ndarray:
        """Height of the uneven floor above its nominal level (m) at (s, y_l); 0 for a flat floor."""
        f = self.spec.floor
        if f.roughness_m <= 0:
            return np.zeros(np.broadcast(np.asarray(s), np.asarray(y_l)).shape)
        k = 2 * np.pi / f.wavelength_m
        ph = self._rng_phase
        s, y = np.asarray(s, float), np.asarray(y_l, float)
        z = (np.sin(k * s + ph[0]) * np.cos(0.7 * k * y + ph[1])
             + 0.6 * np.sin(1.9 * k * s + ph[2] + 0.3 * k * y)
             + 0.4 * np.sin(3.7 * k * s + ph[3]) * np.sin(2.3 * k * y + ph[4]))
        return f.roughness_m * z / 2.0

    def surface_point(self, s, u) -> np.ndarray:
        """Lining point(s) (N,3) at surface coordinates (s, u), u taken modulo the perimeter."""
        s = np.atleast_1d(np.asarray(s, float))
        u = np.mod(np.atleast_1d(np.asarray(u, float)), self.profile.perimeter)
        s, u = np.broadcast_arrays(s, u)
        uu = np.append(self.profile.u, self.profile.perimeter)
        yy = np.append(self.profile.yz[:, 0], self.profile.yz[0, 0])
        zz = np.append(self.profile.yz[:, 1], self.profile.yz[0, 1])
        y_l = np.interp(u, uu, yy)
        z_l = np.interp(u, uu, zz)
        reg = self.region_at_u(u)
        lower = (reg == Region.FLOOR) & (np.abs(z_l) < 1e-9)
        z_l = z_l + np.where(lower, self.floor_offset(s, y_l), 0.0)
        c, _, n = self.centreline.frame(s.ravel())
        return c + y_l.ravel()[:, None] * n + z_l.ravel()[:, None] * np.array([0.0, 0.0, 1.0])

    def region_at_u(self, u) -> np.ndarray:
        u = np.mod(np.asarray(u, float), self.profile.perimeter)
        idx = np.clip(np.searchsorted(self.profile.u, u, side="right") - 1, 0, len(self.profile.u) - 1)
        return self.profile.region[idx]

    def local_coordinates(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, y_l, z_l) of map points."""
        return self.centreline.project(points)

    def surface_area(self, region: Region | None = None) -> float:
        """Analytic lining area (straight or curved centreline of total length L):
        L * profile length of the region (exact for a straight tunnel; the curved-case error is
        O(width^2 / radius^2) and cancels between the inner and outer walls)."""
        p = self.profile
        closed = np.vstack([p.yz, p.yz[:1]])
        seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        if region is not None:
            seg = seg[p.region == int(region)]
        return float(seg.sum() * self.length)

    # -- mesh -------------------------------------------------------------------------------
    @cached_property
    def mesh(self) -> Mesh:
        return self._build_mesh()

    def _build_mesh(self) -> Mesh:
        p = self.profile
        ns = max(2, int(math.ceil(self.length / self.spec.mesh.ds_m)) + 1)
        s = np.linspace(0.0, self.length, ns)
        M = len(p.yz)
        c, _, n = self.centreline.frame(s)
        y_l = np.broadcast_to(p.yz[:, 0], (ns, M))
        z_l = p.yz[:, 1]
        # floor vertices follow the uneven floor; a vertex is a floor vertex when both its edges are
        prev_reg = np.roll(p.region, 1)
        # the lower floor is uneven; a bench top and the lining are not
        is_floor_v = (p.region == Region.FLOOR) & (prev_reg == Region.FLOOR) & (np.abs(p.yz[:, 1]) < 1e-9)
        zz = np.broadcast_to(z_l, (ns, M)) + np.where(is_floor_v, self.floor_offset(s[:, None], y_l), 0.0)
        verts = (c[:, None, :] + y_l[..., None] * n[:, None, :]
                 + zz[..., None] * np.array([0.0, 0.0, 1.0])).reshape(-1, 3)
        su = np.column_stack([np.repeat(s, M), np.tile(p.u, ns)])
        # quads between ring i and i+1, vertex j and j+1 (closed ring); the seam vertex (u = perimeter
        # == u = 0) is duplicated so u interpolates without wrapping
        ring = np.arange(M)
        j0, j1 = ring, (ring + 1) % M
        i = np.arange(ns - 1)[:, None]
        a = i * M + j0
        b = i * M + j1
        c2 = (i + 1) * M + j1
        d = (i + 1) * M + j0
        seam = j1 == 0
        # duplicate the u=0 column as u=perimeter for the closing edge
        extra = np.column_stack([s, np.full(ns, p.perimeter)])
        base = len(verts)
        verts = np.vstack([verts, verts.reshape(ns, M, 3)[:, 0, :]])
        su = np.vstack([su, extra])
        b = np.where(seam, base + i, b)
        c2 = np.where(seam, base + i + 1, c2)
        # Orientation: normals point into the tunnel (towards the axis)
        tris = np.concatenate([np.stack([a, d, b], -1), np.stack([b, d, c2], -1)], axis=1).reshape(-1, 3)
        reg = np.tile(np.concatenate([p.region, p.region]), ns - 1)  # (A-type j..., B-type j...) per quad row
        parts_v, parts_t, parts_su, parts_r = [verts], [tris], [su], [reg]
        nv = len(verts)
        for v2, t2, r2 in self._extra_objects():
            parts_v.append(v2)
            parts_t.append(t2 + nv)
            parts_su.append(np.full((len(v2), 2), np.nan))
            parts_r.append(np.full(len(t2), int(r2)))
            nv += len(v2)
        return Mesh(np.vstack(parts_v), np.vstack(parts_t).astype(np.int32), np.vstack(parts_su),
                    np.concatenate(parts_r).astype(np.int64))

    def _extra_objects(self):
        """Catenary wire (a thin square tube) and floor AprilTags (thin plates)."""
        cat = self.spec.catenary
        if cat is not None:
            ns = max(2, int(math.ceil(self.length / 1.0)) + 1)
            s = np.linspace(0, self.length, ns)
            c, _, n = self.centreline.frame(s)
            r = cat.diameter_m / 2
            offs = [(-r, -r), (r, -r), (r, r), (-r, r)]
            rings = np.stack([c + (cat.lateral_m + dy) * n + np.array([0, 0, cat.height_m + dz])
                              for dy, dz in offs], axis=1)  # (ns, 4, 3)
            v = rings.reshape(-1, 3)
            tris = []
            for i in range(ns - 1):
                for k in range(4):
                    a, b = i * 4 + k, i * 4 + (k + 1) % 4
                    tris += [(a, b, a + 4), (b, b + 4, a + 4)]
            yield v, np.array(tris), Region.CATENARY
        for tag in self.tag_poses():
            yield tag["corners"], np.array([[0, 1, 2], [0, 2, 3]]), Region.TAG

    def tag_poses(self) -> list[dict]:
        """Floor AprilTags: id, centre, corners (4,3: tag-frame order TL, TR, BR, BL seen from above)."""
        spec = self.spec.apriltags
        if spec is None:
            return []
        out = []
        s_vals = np.arange(spec.start_m, self.length - 1.0, spec.spacing_m)
        for k, s in enumerate(s_vals):
            c, t, n = self.centreline.frame(s)
            c, t, n = c[0], t[0], n[0]
            z = float(self.floor_offset(s, spec.lateral_m)) + 0.005
            centre = c + spec.lateral_m * n + np.array([0, 0, z])
            h = spec.size_m / 2
            corners = np.array([centre + h * t + h * n, centre + h * t - h * n,
                                centre - h * t - h * n, centre - h * t + h * n])
            out.append({"id": k, "s": float(s), "centre": centre, "corners": corners, "size_m": spec.size_m,
                        "x_axis": t, "y_axis": n})
        return out

    # -- raycasting -------------------------------------------------------------------------
    @cached_property
    def _scene(self):
        m = self.mesh
        return _raycasting_scene(m.vertices, m.triangles)

    @cached_property
    def _near(self) -> _NearScenes:
        m = self.mesh
        return _NearScenes(m.vertices, m.triangles)

    def cast(self, origins: np.ndarray, dirs: np.ndarray, want_su: bool = True) -> RayHits:
        """Cast rays (N,3 origins, N,3 unit directions) against the mesh (Open3D, multithreaded)."""
        import open3d as o3d

        o = np.asarray(origins, np.float32).reshape(-1, 3)
        d = np.asarray(dirs, np.float32).reshape(-1, 3)
        o, d = np.broadcast_arrays(o, d)
        rays = o3d.core.Tensor(np.ascontiguousarray(np.hstack([o, d])))
        ans = self._scene.cast_rays(rays)
        t = ans["t_hit"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        prim = np.where(hit, prim, -1)
        nrm = ans["primitive_normals"].numpy().astype(np.float64)
        flip = np.einsum("ij,ij->i", nrm, d) > 0
        nrm[flip] *= -1
        region = np.full(len(t), -1, dtype=np.int64)
        region[hit] = self.mesh.triangle_region[prim[hit]]
        s = np.full(len(t), np.nan)
        u = np.full(len(t), np.nan)
        if want_su and hit.any():
            uv = ans["primitive_uvs"].numpy()[hit].astype(np.float64)
            tri = self.mesh.triangles[prim[hit]]
            w = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
            su = np.einsum("ij,ijk->ik", w, self.mesh.vertex_su[tri])
            s[hit], u[hit] = su[:, 0], su[:, 1]
        return RayHits(t=t, s=s, u=u, normal=nrm, region=region, primitive=prim)

    def cast_raw(self, rays: np.ndarray, nthreads: int = 0) -> dict:
        """Open3D ``cast_rays`` on the mesh for (N, 6) float32 rays [origin, unit direction]; returns its
        dict of numpy arrays (t_hit, primitive_ids, primitive_uvs, primitive_normals). nthreads=0: all."""
        import open3d as o3d

        ans = self._scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32)), nthreads=nthreads)
        return {k: v.numpy() for k, v in ans.items()}

    def cast_distance(self, origins: np.ndarray, dirs: np.ndarray, nthreads: int = 0,
                      max_dist: float | None = None) -> np.ndarray:
        """Only the hit distance (N,) along unit rays, inf for no hit: the cheap path for depth sensors.
        Small batches are faster with ``nthreads=1`` (no thread hand-off; measured on 2 busy cores).

        ``max_dist`` (m): hits farther than it are reported as no hit (inf). The rays are then cast
        against the part of the mesh near their origins (``_NearScenes``): the same distances, without
        the walk through the whole tunnel of the rays that leave along it."""
        import open3d as o3d

        o = np.asarray(origins, np.float32).reshape(-1, 3)
        d = np.asarray(dirs, np.float32).reshape(-1, 3)
        n = max(len(o), len(d))
        rays = np.empty((n, 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d
        scene = self._scene if max_dist is None else self._near.scene(o, float(max_dist)) or self._scene
        t = scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)["t_hit"].numpy()
        if max_dist is not None:
            t[t > max_dist] = np.inf
        return t

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) from points (N,3) to the nearest surface (lining, catenary, tags)."""
        import open3d as o3d

        q = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        return self._scene.compute_distance(q).numpy().astype(np.float64)

    def closest_points(self, points: np.ndarray, normals: bool = False):
        """The closest surface point (N, 3) of each of ``points`` (N, 3) (lining, catenary, tags); with
        ``normals``, also the unit normal (N, 3) of the triangle it lies on (orientation as meshed)."""
        import open3d as o3d

        q = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        ans = self._scene.compute_closest_points(q)
        c = ans["points"].numpy().astype(np.float64)
        return (c, ans["primitive_normals"].numpy().astype(np.float64)) if normals else c

    def inside(self, points: np.ndarray) -> np.ndarray:
        """True where points lie inside the lining's cross-section (and between the portals)."""
        s, y, z = self.local_coordinates(points)
        from matplotlib.path import Path as MplPath

        poly = MplPath(self.profile.yz)
        zf = z - np.where(z < 0.5, self.floor_offset(s, y), 0.0)
        return poly.contains_points(np.column_stack([y, zf])) & (s >= 0) & (s <= self.length)
