"""Element measurement in an inspection image (the paper's Table 6): Equation 1 and a 3D method.

Pure core (arrays in, a :class:`Measurement` out; no file I/O). Two methods, as in issue 4:

- **paper** (Table 6): ``d_sensed`` is the distance from the (estimated) camera centre to the surface
  along the optical axis; the GSD follows from Equation 1 (fronto-parallel); the element length is its
  pixel length times the GSD. On an oblique surface this under-measures by ``cos(incidence)``.
- **3d**: each end pixel is back-projected (ray through the undistorted pixel, rotated by the estimated
  camera pose) onto the surface, and the length is the 3D distance of the two surface points, so
  obliqueness and perspective are handled.

The surface is anything with ``cast(origins, dirs) -> SurfaceHits``: an analytic plane
(:class:`PlaneSurface`), the tunnel model (:class:`ModelSurface`, wraps ``Tunnel.cast``) or the mapped
surface (:class:`MappedSurface`: the voxel map finds the first occupied voxel along the ray, then a plane
fitted to the raw depth points around it gives a sub-voxel hit; a 0.2 m voxel alone would quantise the
distance by up to 10 cm, i.e. 4 % at 2.5 m).

Pixel convention: OpenCV/ROS, pixel centres at integer coordinates, (u, v) = (column, row), in the
image as logged (its camera_info; a scaled image has a scaled K).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.gsd.equation import gsd_mm

# =============================================================================================
# Camera


@dataclass(frozen=True)
class PinholeCamera:
    """A calibrated camera as logged: intrinsics ``K`` (3, 3) px, image size, plumb_bob distortion ``D``.

    ``native_width_px``: width of the sensor's full-resolution image (for the GSD of the native image,
    comparable with the paper's 1.084 mm); the logged width when unknown.
    """

    K: np.ndarray
    width_px: int
    height_px: int
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))
    native_width_px: int | None = None

    @property
    def scale_to_native(self) -> float:
        """Native pixels per logged pixel (4.0 for a Basler image logged at 0.25 scale)."""
        return (self.native_width_px or self.width_px) / self.width_px

    def _distorted(self) -> bool:
        return self.D is not None and np.any(np.abs(np.asarray(self.D, float)) > 0)

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 2) undistorted normalised coordinates x/z, y/z."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        if self._distorted():
            import cv2

            pts = cv2.undistortPoints(uv.reshape(-1, 1, 2), np.asarray(self.K, float),
                                      np.asarray(self.D, float).reshape(-1))
            return pts.reshape(-1, 2)
        K = np.asarray(self.K, float)
        return np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])

    def undistort_px(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels of the ideal pinhole image with the same K (identity without distortion)."""
        if not self._distorted():
            return np.asarray(uv, float).reshape(-1, 2)
        xy = self.normalised(uv)
        K = np.asarray(self.K, float)
        return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]])

    def rays_optical(self, uv: np.ndarray) -> np.ndarray:
        """(N, 3) unit ray directions in the optical frame (z forward, x right, y down)."""
        xy = self.normalised(uv)
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def project(self, p_optical: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) in the optical frame -> pixels (N, 2) and in-front mask (N,)."""
        p = np.asarray(p_optical, float).reshape(-1, 3)
        front = p[:, 2] > 1e-9
        z = np.where(front, p[:, 2], 1.0)
        xy = p[:, :2] / z[:, None]
        if self._distorted():
            import cv2

            uv, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3), np.zeros(3),
                                      np.asarray(self.K, float), np.asarray(self.D, float).reshape(-1))
            return uv.reshape(-1, 2), front
        K = np.asarray(self.K, float)
        return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]]), front

    def inside(self, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N,) True where pixels lie in the image (pixel-centre convention: [-0.5, W - 0.5))."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        m = margin_px - 0.5
        return ((uv[:, 0] >= m) & (uv[:, 0] <= self.width_px - 0.5 - margin_px)
                & (uv[:, 1] >= m) & (uv[:, 1] <= self.height_px - 0.5 - margin_px))


# =============================================================================================
# Surfaces


@dataclass(frozen=True)
class SurfaceHits:
    """First surface hit per ray: distance ``t`` (N,) along the unit ray (inf: none) and unit ``normal``
    (N, 3) facing the ray origin (nan where none)."""

    t: np.ndarray
    normal: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


class Surface(Protocol):
    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> SurfaceHits: ...


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, float).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass(frozen=True)
class PlaneSurface:
    """An infinite plane through ``point`` with ``normal`` (3,) (analytic tests)."""

    point: np.ndarray
    normal: np.ndarray

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> SurfaceHits:
        d = _unit(dirs)
        o = np.broadcast_to(np.asarray(origins, float).reshape(-1, 3), d.shape)
        n = np.asarray(self.normal, float) / np.linalg.norm(self.normal)
        den = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((np.asarray(self.point, float) - o) @ n) / den
        t = np.where((np.abs(den) > 1e-12) & (t > 0), t, np.inf)
        nn = np.where((den > 0)[:, None], -n, n)
        nn = np.where(np.isfinite(t)[:, None], nn, np.nan)
        return SurfaceHits(t, nn)


@dataclass(frozen=True)
class ModelSurface:
    """The tunnel model (``geometry.tunnel.Tunnel``), ray cast with Open3D."""

    tunnel: Any

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> SurfaceHits:
        d = _unit(dirs)
        o = np.broadcast_to(np.asarray(origins, float).reshape(-1, 3), d.shape)
        h = self.tunnel.cast(o, d, want_su=False)
        # Open3D casts in float32: refine t on the hit triangle's plane in float64
        t = np.asarray(h.t, float)
        ok = np.isfinite(t)
        nrm = np.where(ok[:, None], h.normal, np.nan)
        if ok.any():
            tri = self.tunnel.mesh.triangles[h.primitive[ok]]
            v0 = self.tunnel.mesh.vertices[tri[:, 0]]
            n = nrm[ok]
            den = np.einsum("ij,ij->i", d[ok], n)
            t2 = np.einsum("ij,ij->i", v0 - o[ok], n) / np.where(np.abs(den) > 1e-12, den, np.nan)
            t[ok] = np.where(np.isfinite(t2) & (np.abs(t2 - t[ok]) < 1e-3), t2, t[ok])
        return SurfaceHits(t, nrm)


@dataclass(frozen=True)
class FitParams:
    """Local plane fit of :class:`MappedSurface`.

    radius_m : points within this distance of the coarse hit fit the plane (0.3 m: a few depth pixels at
        2-3 m, yet the sagitta of a 3.5 m arch radius stays below 1.3 cm).
    min_points : fewer points around the hit: no hit.
    inlier_m : after the first fit, points farther than this from the plane are dropped (edges, clutter).
    iterations : re-centre the neighbourhood on the refined hit this many times.
    max_dist_m : longest ray.
    """

    radius_m: float = 0.3
    min_points: int = 12
    inlier_m: float = 0.05
    iterations: int = 2
    max_dist_m: float = 20.0


class MappedSurface:
    """The mapped surface: voxel-map ray cast for the coarse hit, local plane fit of raw depth points.

    Parameters
    ----------
    vmap : ``mapping.VoxelMap`` built from the same clouds (first occupied voxel along a ray).
    points_map : (N, 3) depth points in the map frame (the clouds moved with the same poses).
    params : :class:`FitParams`.
    """

    def __init__(self, vmap: Any, points_map: np.ndarray, params: FitParams | None = None) -> None:
        from scipy.spatial import cKDTree

        self.vmap = vmap
        self.points = np.ascontiguousarray(np.asarray(points_map, float).reshape(-1, 3))
        self.params = params or FitParams()
        self._tree = cKDTree(self.points) if len(self.points) else None

    def _plane(self, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        p = self.params
        if self._tree is None:
            return None
        idx = self._tree.query_ball_point(centre, p.radius_m)
        if len(idx) < p.min_points:
            return None
        P = self.points[idx]
        c = P.mean(axis=0)
        n = np.linalg.svd(P - c, full_matrices=False)[2][2]
        r = np.abs((P - c) @ n)
        keep = r <= p.inlier_m
        if keep.sum() >= p.min_points and not keep.all():
            P = P[keep]
            c = P.mean(axis=0)
            n = np.linalg.svd(P - c, full_matrices=False)[2][2]
        return c, n

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> SurfaceHits:
        from tunnelreport.mapping.voxel_map import raycast

        d = _unit(dirs)
        o = np.ascontiguousarray(np.broadcast_to(np.asarray(origins, float).reshape(-1, 3), d.shape))
        rc = raycast(self.vmap, o, d, self.params.max_dist_m)
        t = np.full(len(d), np.inf)
        nrm = np.full((len(d), 3), np.nan)
        half = 0.5 * self.vmap.voxel_size_m
        for i in np.flatnonzero(rc.hit):
            ti = float(rc.distance_m[i]) + half  # inside the hit voxel
            for _ in range(max(1, self.params.iterations)):
                pl = self._plane(o[i] + ti * d[i])
                if pl is None:
                    ti = math.inf
                    break
                c, n = pl
                den = float(d[i] @ n)
                if abs(den) < 1e-6:
                    ti = math.inf
                    break
                ti = float((c - o[i]) @ n) / den
                if ti <= 0:
                    ti = math.inf
                    break
            if math.isfinite(ti):
                t[i] = ti
                nrm[i] = -n if float(d[i] @ n) > 0 else n
        return SurfaceHits(t, nrm)


# =============================================================================================
# Measurement


@dataclass(frozen=True)
class Measurement:
    """One Table 6 row: both methods for one element in one image.

    Lengths in m, GSD in mm per pixel, angles in degrees, errors in % of ``reference_m`` (signed:
    measured - reference). ``gsd_mm`` is Equation 1 for the native-resolution image (comparable with the
    paper's 1.084 mm at 2.52 m); ``gsd_image_mm`` for the image as logged.
    """

    camera: str
    stamp_ns: int
    uv_px: np.ndarray  # (2, 2) end pixels as given (logged image)
    pixel_length_px: float  # in the logged (undistorted) image
    d_sensed_m: float  # along the optical axis, estimated camera pose to the surface
    incidence_axis_deg: float  # incidence of the optical axis on the surface
    gsd_mm: float
    gsd_image_mm: float
    length_gsd_m: float
    length_3d_m: float
    ends_map: np.ndarray  # (2, 3) back-projected end points (nan if a ray missed)
    end_distance_m: np.ndarray  # (2,) ray length to each end
    end_incidence_deg: np.ndarray  # (2,)
    reference_m: float | None = None

    @property
    def error_gsd_pct(self) -> float | None:
        return _err(self.length_gsd_m, self.reference_m)

    @property
    def error_3d_pct(self) -> float | None:
        return _err(self.length_3d_m, self.reference_m)

    def to_dict(self) -> dict[str, Any]:
        """The ``measure --json`` keys (issue 4) plus diagnostics."""

        def r(x: float | None, n: int = 6) -> float | None:
            return None if x is None or not math.isfinite(x) else round(float(x), n)

        return {
            "camera": self.camera, "stamp_ns": int(self.stamp_ns), "d_sensed_m": r(self.d_sensed_m, 4),
            "gsd_mm": r(self.gsd_mm, 4), "length_gsd_m": r(self.length_gsd_m, 5),
            "length_3d_m": r(self.length_3d_m, 5), "reference_m": r(self.reference_m, 5),
            "error_gsd_pct": r(self.error_gsd_pct, 3), "error_3d_pct": r(self.error_3d_pct, 3),
            "gsd_image_mm": r(self.gsd_image_mm, 4), "pixel_length_px": r(self.pixel_length_px, 3),
            "incidence_axis_deg": r(self.incidence_axis_deg, 3),
            "end_pixels": np.round(np.asarray(self.uv_px, float), 3).tolist(),
            "end_distance_m": [r(x, 4) for x in self.end_distance_m],
            "end_incidence_deg": [r(x, 3) for x in self.end_incidence_deg],
            "ends_map": [[r(v, 4) for v in row] for row in np.asarray(self.ends_map, float)],
        }


def _err(x: float, ref: float | None) -> float | None:
    if ref is None or not math.isfinite(x) or ref <= 0:
        return None
    return 100.0 * (x - ref) / ref


def _incidence_deg(d: np.ndarray, n: np.ndarray) -> np.ndarray:
    c = np.abs(np.einsum("ij,ij->i", _unit(d), np.asarray(n, float).reshape(-1, 3)))
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


def measure_element(uv_px: np.ndarray, camera: PinholeCamera, T_map_from_optical: np.ndarray, surface: Surface,
                    reference_m: float | None = None, camera_name: str = "", stamp_ns: int = 0) -> Measurement:
    """Measure the element between two end pixels with both methods.

    Parameters
    ----------
    uv_px : (2, 2) end pixels (u, v) in the logged image.
    camera : the logged calibration.
    T_map_from_optical : (4, 4) estimated pose of the camera's optical frame in the map frame.
    surface : where rays end (:class:`MappedSurface`, :class:`ModelSurface`, :class:`PlaneSurface`).
    reference_m : true length, for the errors.

    Raises :class:`BadInput` when a pixel lies outside the image or the optical axis misses the surface.
    The 3D length is nan when an end ray misses the surface.
    """
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    if uv.shape != (2, 2) or not np.isfinite(uv).all():
        raise BadInput(f"an element needs two finite end pixels, got {np.asarray(uv_px).tolist()}")
    out = ~camera.inside(uv)
    if out.any():
        bad = uv[np.flatnonzero(out)[0]]
        raise BadInput(f"pixel ({bad[0]:g}, {bad[1]:g}) is outside the {camera.width_px}x{camera.height_px} "
                       f"image{' of ' + camera_name if camera_name else ''}")
    T = np.asarray(T_map_from_optical, float)
    R, o = T[:3, :3], T[:3, 3]
    # Paper's method: the optical axis (through the principal point) to the surface, Equation 1
    axis = R[:, 2]
    ha = surface.cast(o[None], axis[None])
    if not ha.hit[0]:
        raise BadInput(f"the optical axis of {camera_name or 'the camera'} at {stamp_ns} ns hits no surface "
                       f"({type(surface).__name__}; on a map, no depth cloud saw that part: try the model)")
    d_sensed = float(ha.t[0])
    K = np.asarray(camera.K, float)
    w = camera.width_px
    # Equation 1 from the calibration: S_w / f = I_w / f_x (px), so GSD = d / f_x per logged pixel
    g_img = float(gsd_mm(d_sensed, sensor_width_mm=w, width_px=w, focal_length_mm=K[0, 0]))
    g_native = g_img / camera.scale_to_native
    uvu = camera.undistort_px(uv)
    px_len = float(np.linalg.norm(uvu[1] - uvu[0]))
    length_gsd = px_len * g_img / 1000.0
    # 3D method: both end rays to the surface
    dirs = camera.rays_optical(uv) @ R.T
    he = surface.cast(np.broadcast_to(o, (2, 3)), dirs)
    ends = np.where(he.hit[:, None], o + he.t[:, None] * dirs, np.nan)
    length_3d = float(np.linalg.norm(ends[1] - ends[0])) if he.hit.all() else math.nan
    return Measurement(
        camera=camera_name, stamp_ns=int(stamp_ns), uv_px=uv, pixel_length_px=px_len, d_sensed_m=d_sensed,
        incidence_axis_deg=float(_incidence_deg(axis[None], ha.normal)[0]), gsd_mm=g_native,
        gsd_image_mm=g_img, length_gsd_m=length_gsd, length_3d_m=length_3d, ends_map=ends,
        end_distance_m=he.t.copy(), end_incidence_deg=np.where(he.hit, _incidence_deg(dirs, he.normal), np.nan),
        reference_m=None if reference_m is None else float(reference_m))


# =============================================================================================
# Helpers for the CLI and benchmarks


def parse_element(text: str) -> np.ndarray:
    """``"u1,v1 u2,v2"`` -> (2, 2) float pixels; :class:`BadInput` otherwise."""
    parts = text.replace(";", " ").split()
    try:
        if len(parts) != 2:
            raise ValueError
        uv = np.array([[float(x) for x in p.split(",")] for p in parts], float)
        if uv.shape != (2, 2) or not np.isfinite(uv).all():
            raise ValueError
    except ValueError:
        raise BadInput(f"--element {text!r}: expected two pixels 'u1,v1 u2,v2' (or a reference name)") from None
    return uv


def parse_image_ref(text: str) -> tuple[str, int | float]:
    """``CAMERA@STAMP`` -> (camera, stamp): an integer is nanoseconds, a decimal (or ``...s``) is seconds."""
    cam, sep, st = text.partition("@")
    if not sep or not cam or not st:
        raise BadInput(f"--image {text!r}: expected CAMERA@STAMP (STAMP in ns, or seconds like 31.2s)")
    st = st.strip()
    try:
        if st.endswith("s") or "." in st or "e" in st.lower():
            v = float(st.removesuffix("s"))
            if not math.isfinite(v):
                raise ValueError
            return cam, v
        return cam, int(st)
    except ValueError:
        raise BadInput(f"--image {text!r}: stamp {st!r} is not a number") from None


def project_ends(points_map: np.ndarray, camera: PinholeCamera, T_map_from_optical: np.ndarray,
                 margin_px: float = 0.0) -> tuple[np.ndarray, bool, np.ndarray]:
    """Project map points (N, 3) with a pose -> pixels (N, 2), all-visible flag, depths (N,) along z."""
    T = np.asarray(T_map_from_optical, float)
    p_opt = (np.asarray(points_map, float).reshape(-1, 3) - T[:3, 3]) @ T[:3, :3]
    uv, front = camera.project(p_opt)
    ok = bool(front.all() and camera.inside(uv, margin_px).all())
    return uv, ok, p_opt[:, 2]
