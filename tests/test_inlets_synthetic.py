"""Water inlets on a synthetic visual + thermal pair: thermal anomaly, fusion through the calibration, area."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from tunnelreport.defects.inlets import InletParams, detect_inlets, thermal_anomaly, warp_to_image
from tunnelreport.defects.locate import Detection, cast_pixels, image_geometry, merge_detections
from tunnelreport.gsd.measure import PinholeCamera


@dataclass
class _Hits:
    t: np.ndarray
    s: np.ndarray
    u: np.ndarray
    normal: np.ndarray


@dataclass
class WallPlane:
    """The plane z = z0 (map), seen from z < z0; chainage s = x, ring u = y (known answers)."""

    z0: float = 3.0

    def cast(self, origins, dirs):
        o, d = np.asarray(origins, float), np.asarray(dirs, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.z0 - o[:, 2]) / d[:, 2]
        t = np.where((d[:, 2] > 1e-9) & (t > 0), t, np.inf)
        p = o + d * np.where(np.isfinite(t), t, 0)[:, None]
        n = np.tile([0.0, 0.0, -1.0], (len(t), 1))
        return _Hits(t, np.where(np.isfinite(t), p[:, 0], np.nan), np.where(np.isfinite(t), p[:, 1], np.nan), n)


def _cam(w: int, h: int, f: float) -> PinholeCamera:
    return PinholeCamera(np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]]), w, h)


def _T(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def test_gsd_and_location_on_a_plane_are_analytic():
    cam = _cam(200, 150, 500.0)
    h = cast_pixels(WallPlane(3.0), cam, _T(0.25), np.array([[99.5, 74.5]]))
    assert h.t_m[0] == pytest.approx(3.0)
    assert h.gsd_mm[0] == pytest.approx(3000.0 / 500.0)  # t / f, fronto-parallel at the centre
    assert h.chainage_m[0] == pytest.approx(0.25) and h.ring_m[0] == pytest.approx(0.0)
    g = image_geometry(WallPlane(3.0), cam, _T(0.0), step_px=8)
    # off-axis: range grows as 1/cos a and the pixel is 1/cos a farther: gsd = z / (f cos^2 a) / sqrt(cos a)
    x = 0.0 - 99.5
    cos_a = 500.0 / math.hypot(500.0, x, 0.5)
    assert g.gsd_mm[74, 0] == pytest.approx(3000.0 / 500.0 / cos_a ** 2 / math.sqrt(cos_a), rel=2e-3)


def test_thermal_anomaly_finds_a_cold_disc_on_a_gradient():
    rng = np.random.default_rng(6)
    H, W = 120, 160
    yy, xx = np.mgrid[:H, :W]
    T = 285.0 + 0.01 * xx + rng.normal(0, 0.05, (H, W))  # 1.6 K gradient, 0.05 K NETD
    T[(xx - 80) ** 2 + (yy - 60) ** 2 <= 15 ** 2] -= 1.0
    delta, mask = thermal_anomaly(np.round(T * 100).astype(np.uint16))
    inside = (xx - 80) ** 2 + (yy - 60) ** 2 <= 12 ** 2
    outside = (xx - 80) ** 2 + (yy - 60) ** 2 >= 20 ** 2
    assert np.median(delta[inside]) == pytest.approx(-1.0, abs=0.15)
    assert mask[inside].mean() > 0.95 and mask[outside].mean() < 0.01


def test_inlet_area_from_fused_visual_and_thermal_pair():
    """A wet disc of radius 0.20 m on a wall 3 m away, seen by a visual and an offset thermal camera."""
    vis_cam, th_cam = _cam(320, 240, 400.0), _cam(160, 120, 200.0)  # thermal: half the resolution
    T_vis, T_th = _T(0.0), _T(0.05)  # thermal 5 cm beside the visual camera, same direction
    wall = WallPlane(3.0)
    r_m, c = 0.20, (0.10, 0.05)

    def render(cam, T, inside_val, outside_val):
        ys, xs = np.mgrid[:cam.height_px, :cam.width_px]
        h = cast_pixels(wall, cam, T, np.column_stack([xs.ravel(), ys.ravel()]))
        inside = ((h.chainage_m - c[0]) ** 2 + (h.ring_m - c[1]) ** 2 <= r_m ** 2).reshape(ys.shape)
        return np.where(inside, inside_val, outside_val)

    visual = render(vis_cam, T_vis, 90, 150).astype(np.uint8)
    thermal = render(th_cam, T_th, 28350 - 120, 28350).astype(np.uint16)  # 1.2 K colder
    geom = image_geometry(wall, vis_cam, T_vis)
    delta, _ = thermal_anomaly(thermal)
    delta_v = warp_to_image(delta, th_cam, T_th, vis_cam, geom.point_map)
    inlets = detect_inlets(visual, geom.gsd_mm, delta_v, InletParams())
    assert len(inlets) == 1
    a = inlets[0]
    assert a.thermal_confirmed
    assert a.area_m2 == pytest.approx(math.pi * r_m ** 2, rel=0.08)
    assert a.delta_t_k == pytest.approx(-1.2, abs=0.2)
    # located at the disc centre on the wall
    at = geom.at(np.array([a.centroid_px[0]]), np.array([a.centroid_px[1]]))
    assert at["chainage_m"][0] == pytest.approx(c[0], abs=0.01)
    assert at["ring_m"][0] == pytest.approx(c[1], abs=0.01)
    # visual only: the wet patch alone, same area
    vis_only = detect_inlets(visual, geom.gsd_mm, None)
    assert len(vis_only) == 1 and not vis_only[0].thermal_confirmed
    assert vis_only[0].area_m2 == pytest.approx(math.pi * r_m ** 2, rel=0.1)


def test_thin_dark_lines_are_not_wet_patches():
    img = np.full((100, 100), 150, np.uint8)
    img[50:52, 5:95] = 60  # a crack-like line
    assert detect_inlets(img, 2.0) == []


def test_floor_and_portal_beside_a_dry_wall_are_not_wet_patches():
    """A side camera at a portal: a lit dry wall (radial fall-off of the drone's light, texture), a dimmer
    floor below it and the black world beyond the portal on one side. The illumination is fitted to the
    lining only: no wet patch on the wall (fitted to the whole image, the floor and the black region bent
    the fit and up to half the plain wall read as wet). A real wet patch on that wall is still found."""
    rng = np.random.default_rng(3)
    H, W = 300, 400
    yy, xx = np.mgrid[:H, :W]
    light = 190 * np.exp(-(((xx - 180) / 330.0) ** 2 + ((yy - 110) / 260.0) ** 2))
    img = light * (1 + 0.06 * rng.standard_normal((H, W)))
    floor = yy >= 230
    outside = xx >= 340
    img[floor] *= 0.45
    img[outside] = 0
    img = np.clip(img, 0, 255).astype(np.uint8)
    gsd = np.where(floor | outside, np.nan, 4.0)  # the pipeline's lining mask: floor and off-lining are NaN
    lining = np.isfinite(gsd)
    from tunnelreport.defects.inlets import wet_mask

    assert wet_mask(img, InletParams())[1][lining].mean() > 0.05  # the whole-image fit: wall read as wet
    assert not wet_mask(img, InletParams(), lining)[1][lining].any()
    assert detect_inlets(img, gsd) == []
    wet = img.copy()
    disc = (xx - 150) ** 2 + (yy - 120) ** 2 <= 30 ** 2
    wet[disc] = (wet[disc] * 0.6).astype(np.uint8)
    found = detect_inlets(wet, gsd)
    assert len(found) == 1 and found[0].area_m2 == pytest.approx(np.pi * 30 ** 2 * 16e-6, rel=0.15)


def _det(kind, s0, u0, s1, u1, gsd, **kw):
    return Detection(kind=kind, camera="right", stamp_ns=int(gsd * 1e9), bbox_px=(0, 0, 1, 1),
                     chainage_m=(s0 + s1) / 2, ring_m=(u0 + u1) / 2, point_map=(0.0, 0.0, 0.0),
                     extent_m=(s0, u0, s1, u1), gsd_mm=gsd, **kw)


def test_merge_views_of_one_defect_keeps_the_sharpest_view():
    a = _det("crack", 1.0, 2.0, 1.5, 2.1, 1.2, length_mm=500.0, max_width_mm=1.1)
    b = _det("crack", 1.05, 2.0, 1.55, 2.12, 0.8, length_mm=490.0, max_width_mm=0.9)
    c = _det("crack", 5.0, 2.0, 5.2, 2.1, 1.0, length_mm=200.0, max_width_mm=0.5)
    w = _det("water_inlet", 1.0, 2.0, 1.4, 2.2, 1.0, area_m2=0.1, delta_t_k=-1.0)
    out = merge_detections([a, b, c, w])
    assert [d.kind for d in out].count("crack") == 2 and len(out) == 3
    m = next(d for d in out if d.kind == "crack" and len(d.views) == 2)
    assert m.best is b and m.max_width_mm == 0.9 and m.length_mm == 500.0
