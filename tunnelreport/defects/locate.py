"""From a detection in an image to the lining: per-pixel GSD, 3D points, chainage and ring position.

Pure: the caller passes the camera (``gsd.measure.PinholeCamera``, K at the logged scale), its
optical-frame pose in the map (``T_map_from_optical``, 4 x 4, from the estimated or corrected poses)
and a surface with ``cast(origins, dirs)`` returning t, s, u and normal (``geometry.tunnel.Tunnel``).

GSD of a pixel on the lining (mm/px): the footprint of one pixel at range ``t`` along a ray that
makes the angle ``a`` with the optical axis is ``t / (f * cos a)`` across the ray (a pixel of the
image plane at distance ``f / cos a`` from the centre of projection), stretched by ``1 / cos i``
on a surface seen at incidence ``i`` (Equation 1 of the paper, oblique form). We report the
geometric mean of the two directions, ``t / (f cos a) / sqrt(cos i)``, so that ``gsd**2`` is the
pixel's area on the lining (used for wet areas) and lengths are right on average over directions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class LiningHits:
    """Where pixels land on the lining (N rays).

    point_map : (N, 3) m, NaN for no hit. t_m : (N,) range, inf for no hit.
    chainage_m, ring_m : (N,) tunnel coordinates s, u (NaN for no hit).
    gsd_mm : (N,) mm per pixel (see the module docstring), NaN for no hit.
    incidence_deg : (N,).
    """

    point_map: np.ndarray
    t_m: np.ndarray
    chainage_m: np.ndarray
    ring_m: np.ndarray
    gsd_mm: np.ndarray
    incidence_deg: np.ndarray
    region: np.ndarray | None = None  # (N,) geometry.tunnel.Region codes (-1 no hit), None if the surface has none

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t_m)


def cast_pixels(surface: Any, camera: Any, T_map_from_optical: np.ndarray, uv_px: np.ndarray) -> LiningHits:
    """Cast the rays of pixels ``uv_px`` (N, 2) (x, y) on ``surface``; see :class:`LiningHits`."""
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    T = np.asarray(T_map_from_optical, float)
    d_opt = camera.rays_optical(uv)  # (N, 3) unit
    dirs = d_opt @ T[:3, :3].T
    origins = np.broadcast_to(T[:3, 3], dirs.shape)
    h = surface.cast(origins, dirs)
    t = np.asarray(h.t, float)
    hit = np.isfinite(t)
    pts = np.where(hit[:, None], origins + dirs * np.where(hit, t, 0.0)[:, None], np.nan)
    cos_i = np.abs(np.einsum("ij,ij->i", np.asarray(h.normal, float), dirs))
    cos_i = np.clip(cos_i, 0.05, 1.0)  # grazing views (> 87 deg) are capped, not infinite
    cos_a = d_opt[:, 2]
    f = math.sqrt(float(camera.K[0, 0]) * float(camera.K[1, 1]))
    gsd = np.where(hit, 1000.0 * t / (f * cos_a) / np.sqrt(cos_i), np.nan)
    s = np.where(hit, np.asarray(h.s, float), np.nan)
    u = np.where(hit, np.asarray(h.u, float), np.nan)
    reg = getattr(h, "region", None)
    return LiningHits(point_map=pts, t_m=np.where(hit, t, np.inf), chainage_m=s, ring_m=u, gsd_mm=gsd,
                      incidence_deg=np.degrees(np.arccos(cos_i)),
                      region=None if reg is None else np.asarray(reg, np.int64))


def pixel_grid(width: int, height: int, step_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres of a coarse grid covering the image: xs (nx,), ys (ny,), last row/column included."""
    xs = np.unique(np.append(np.arange(0, width, step_px), width - 1)).astype(float)
    ys = np.unique(np.append(np.arange(0, height, step_px), height - 1)).astype(float)
    return xs, ys


@dataclass(frozen=True)
class ImageGeometry:
    """Per-pixel lining geometry of one image, from a coarse ray grid interpolated bilinearly.

    gsd_mm : (H, W) mm/px (NaN off the lining). chainage_m, ring_m : (H, W). point_map : (H, W, 3).
    """

    gsd_mm: np.ndarray
    chainage_m: np.ndarray
    ring_m: np.ndarray
    point_map: np.ndarray
    region: np.ndarray | None = None  # (H, W) Region codes (nearest grid ray), None if unknown

    def at(self, x: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        xi = np.clip(np.round(x).astype(int), 0, self.gsd_mm.shape[1] - 1)
        yi = np.clip(np.round(y).astype(int), 0, self.gsd_mm.shape[0] - 1)
        return {"gsd_mm": self.gsd_mm[yi, xi], "chainage_m": self.chainage_m[yi, xi],
                "ring_m": self.ring_m[yi, xi], "point_map": self.point_map[yi, xi]}


def image_geometry(surface: Any, camera: Any, T_map_from_optical: np.ndarray, step_px: int = 8) -> ImageGeometry:
    """Per-pixel GSD, chainage, ring and 3D point of an image (rays every ``step_px``, then interpolated).

    The GSD varies smoothly over a tunnel image (range and incidence change over metres, a pixel is
    millimetres), so an 8 px grid loses nothing measurable and is ~64x cheaper than every pixel.
    """
    import cv2

    w, h = int(camera.width_px), int(camera.height_px)
    xs, ys = pixel_grid(w, h, max(1, int(step_px)))
    X, Y = np.meshgrid(xs, ys)
    hits = cast_pixels(surface, camera, T_map_from_optical, np.column_stack([X.ravel(), Y.ravel()]))
    # map the full-resolution pixel grid onto the coarse grid's fractional indices
    fx = np.interp(np.arange(w), xs, np.arange(len(xs))).astype(np.float32)
    fy = np.interp(np.arange(h), ys, np.arange(len(ys))).astype(np.float32)
    MX, MY = np.meshgrid(fx, fy)

    def up(a: np.ndarray) -> np.ndarray:
        g = a.reshape(len(ys), len(xs)).astype(np.float32)
        return cv2.remap(g, MX, MY, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(float)

    pts = np.stack([up(hits.point_map[:, k]) for k in range(3)], axis=-1)
    region = None
    if hits.region is not None:
        g = hits.region.reshape(len(ys), len(xs)).astype(np.float32)
        region = cv2.remap(g, MX, MY, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE).astype(np.int64)
    return ImageGeometry(gsd_mm=up(hits.gsd_mm), chainage_m=up(hits.chainage_m), ring_m=up(hits.ring_m),
                         point_map=pts, region=region)


# ---------------------------------------------------------------------------------------------- merging


@dataclass
class Detection:
    """One defect seen in one image, already located on the lining.

    kind : "crack" or "water_inlet". camera, stamp_ns : source image. bbox_px : (x0, y0, x1, y1).
    chainage_m, ring_m, point_map : centre on the lining. extent_m : (s0, u0, s1, u1) box in (s, u).
    length_mm, max_width_mm, mean_width_mm : cracks. area_m2, delta_t_k : water inlets.
    gsd_mm : median GSD over the detection (the sharper view wins when merging).
    """

    kind: str
    camera: str
    stamp_ns: int
    bbox_px: tuple[int, int, int, int]
    chainage_m: float
    ring_m: float
    point_map: tuple[float, float, float]
    extent_m: tuple[float, float, float, float]
    gsd_mm: float
    length_mm: float | None = None
    max_width_mm: float | None = None
    mean_width_mm: float | None = None
    area_m2: float | None = None
    delta_t_k: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Defect:
    """A defect merged over every image that saw it: the best (smallest-GSD) view gives the sizes."""

    kind: str
    chainage_m: float
    ring_m: float
    point_map: tuple[float, float, float]
    extent_m: tuple[float, float, float, float]
    best: Detection
    views: list[Detection]
    length_mm: float | None = None
    max_width_mm: float | None = None
    mean_width_mm: float | None = None
    area_m2: float | None = None
    delta_t_k: float | None = None


def _boxes_touch(a: tuple[float, ...], b: tuple[float, ...], gap_m: float) -> bool:
    return not (a[2] + gap_m < b[0] or b[2] + gap_m < a[0] or a[3] + gap_m < b[1] or b[3] + gap_m < a[1])


def merge_detections(dets: list[Detection], gap_m: float = 0.10) -> list[Defect]:
    """Group detections of the same kind whose (s, u) boxes overlap or come within ``gap_m``.

    Union-find over all pairs (a flight has hundreds of detections, not millions). A crack seen in
    overlapping images gives overlapping boxes on the lining; 0.10 m of slack absorbs pose drift
    between neighbouring images (VIO drift over a few seconds is centimetres).
    Sizes: the view with the smallest GSD (sharpest) sets length and widths; the largest wet area
    and the strongest cooling over the views are kept (a patch is often cut by the image edge).
    """
    n = len(dets)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if dets[i].kind == dets[j].kind and _boxes_touch(dets[i].extent_m, dets[j].extent_m, gap_m):
                parent[find(i)] = find(j)
    groups: dict[int, list[Detection]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(dets[i])
    out = []
    for views in groups.values():
        best = min(views, key=lambda d: d.gsd_mm if math.isfinite(d.gsd_mm) else 1e9)
        ext = (min(v.extent_m[0] for v in views), min(v.extent_m[1] for v in views),
               max(v.extent_m[2] for v in views), max(v.extent_m[3] for v in views))
        d = Defect(kind=best.kind, chainage_m=best.chainage_m, ring_m=best.ring_m, point_map=best.point_map,
                   extent_m=ext, best=best, views=sorted(views, key=lambda v: (v.stamp_ns, v.camera)))
        if best.kind == "crack":
            d.length_mm = max((v.length_mm or 0.0) for v in views)
            d.max_width_mm = best.max_width_mm
            d.mean_width_mm = best.mean_width_mm
        else:
            d.area_m2 = max((v.area_m2 or 0.0) for v in views)
            dts = [v.delta_t_k for v in views if v.delta_t_k is not None]
            d.delta_t_k = min(dts) if dts else None
        out.append(d)
    out.sort(key=lambda d: (d.chainage_m, d.ring_m))
    return out
