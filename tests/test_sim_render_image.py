"""Rendered images against analytic answers: a fronto-parallel wall seen by a known camera."""

import dataclasses

import cv2
import numpy as np
import pytest

from tunnelreport.errors import BadInput
from tunnelreport.geometry.tunnel import AprilTagSpec, ProfileSpec, SegmentSpec, Tunnel, TunnelSpec
from tunnelreport.gsd.equation import gsd_mm
from tunnelreport.rig import load_rig
from tunnelreport.sim.defects import Crack, DefectSet, WaterInlet, place_defects
from tunnelreport.sim.render import ExposureSpec, RenderSettings, render_image
from tunnelreport.sim.thermal import temperature_k

HALF_W = 3.5  # the right wall of a 7 m wide horseshoe tunnel is the plane y = -3.5


@pytest.fixture(scope="module")
def tunnel():
    spec = TunnelSpec(name="wall", centreline=(SegmentSpec("straight", 30.0),),
                      profile=ProfileSpec("horseshoe", 7.0, 9.0), seed=5,
                      apriltags=AprilTagSpec(spacing_m=5.0, start_m=3.0, size_m=0.4, lateral_m=0.0))
    return Tunnel(spec)


@pytest.fixture(scope="module")
def rig():
    return load_rig()


def T_right_wall(s_cam: float, z_cam: float, d: float) -> np.ndarray:
    """Optical frame at distance d from the right wall, looking at it (-y), image x = -s, image y = down."""
    T = np.eye(4)
    T[:3, 0] = (-1.0, 0.0, 0.0)
    T[:3, 1] = (0.0, 0.0, -1.0)
    T[:3, 2] = (0.0, -1.0, 0.0)
    T[:3, 3] = (s_cam, -HALF_W + d, z_cam)
    return T


def project(Km, s_cam, z_cam, d, s, z):
    """Pixel (x, y) of the right-wall point at chainage s, height z."""
    return Km[0, 0] * (-(s - s_cam)) / d + Km[0, 2], Km[1, 1] * (-(z - z_cam)) / d + Km[1, 2]


FIXED = RenderSettings(exposure=ExposureSpec(mode="fixed", gain=0.3))


def empty(tunnel):
    return DefectSet("wall", 0, (0.0, tunnel.length), tunnel.profile.perimeter)


def _peaks(profile: np.ndarray, n: int) -> list[float]:
    """Centroids of the n brightest separated bumps of a 1D profile (background removed)."""
    p = profile - np.median(profile)
    p = np.clip(p, 0, None)
    thr = 0.5 * p.max()
    lab = (p > thr).astype(np.uint8)
    n_lab, labels = cv2.connectedComponents(lab[None, :])
    out = []
    for k in range(1, n_lab):
        idx = np.flatnonzero(labels[0] == k)
        lo, hi = max(idx[0] - 3, 0), min(idx[-1] + 4, len(p))
        x = np.arange(lo, hi)
        out.append((p[lo:hi].sum(), float((x * p[lo:hi]).sum() / p[lo:hi].sum())))
    out.sort(reverse=True)
    return sorted(c for _, c in out[:n])


def _rows(img, y):
    y = int(round(y))
    return img[y - 2:y + 3].mean(axis=0)


def test_reference_elements_span_length_over_gsd(tunnel, rig):
    cam = rig.camera("front")  # IDS UI-3251LE
    ds = place_defects(tunnel, seed=1, cracks_per_100m2=0, inlets_per_100m=0, reference_s_m=10.0,
                       reference_heights_m=(1.8, 2.5))
    e1, e2 = ds.references
    scale, d, s_cam, z_cam = 0.5, 1.5, 11.0, 2.1
    img = render_image(tunnel, ds, cam, T_right_wall(s_cam, z_cam, d), scale, settings=FIXED, return_signal=True)
    Km = cam.K(scale)
    gsd_m = gsd_mm(d, cam.sensor_width_mm, cam.width_px * scale, cam.focal_length_mm) / 1000.0
    # element 1 (horizontal): its end ticks stick out above the bar; profile across columns
    z1 = e1.a_su[1]  # right wall is vertical from the floor: u == height
    _, y_tick = project(Km, s_cam, z_cam, d, 0.0, z1 + 0.04)
    _, y_bg = project(Km, s_cam, z_cam, d, 0.0, z1 + 0.1)  # above the ticks: same LED falloff, no tape
    ticks = _peaks(_rows(img, y_tick) / _rows(img, y_bg), 2)
    assert len(ticks) == 2
    assert abs((ticks[1] - ticks[0]) - 1.5 / gsd_m) < 1.0
    x_a, _ = project(Km, s_cam, z_cam, d, e1.a_su[0], z1)
    assert min(abs(t - x_a) for t in ticks) < 1.0
    # element 2 (vertical): ticks stick out beside the bar; profile across rows
    x_tick, _ = project(Km, s_cam, z_cam, d, e2.a_su[0] + 0.04, 0.0)
    x_bg, _ = project(Km, s_cam, z_cam, d, e2.a_su[0] + 0.1, 0.0)
    ticks = _peaks(_rows(img.T, x_tick) / _rows(img.T, x_bg), 2)
    assert len(ticks) == 2
    assert abs((ticks[1] - ticks[0]) - 0.8 / gsd_m) < 1.0


def test_crack_renders_on_its_projected_polyline(tunnel, rig):
    cam = rig.camera("front")
    s_cam, z_cam, d, scale = 12.0, 2.0, 1.0, 0.5
    u = np.linspace(1.75, 2.25, 60)
    s = 12.0 + 0.05 * np.sin(u * 12.0)  # a wavy, mostly vertical crack
    crack = Crack(0, np.column_stack([s, u]), np.full(60, 3.0), "wall")
    ds = dataclasses.replace(empty(tunnel), cracks=(crack,))
    T = T_right_wall(s_cam, z_cam, d)
    a = render_image(tunnel, ds, cam, T, scale, settings=FIXED, return_signal=True)
    b = render_image(tunnel, empty(tunnel), cam, T, scale, settings=FIXED, return_signal=True)
    dark = (b - a) / np.maximum(b, 1e-6)  # relative darkening by the crack
    Km = cam.K(scale)
    for uu in np.linspace(1.85, 2.15, 7):
        ss = 12.0 + 0.05 * np.sin(uu * 12.0)
        x, y = project(Km, s_cam, z_cam, d, ss, uu)
        row = dark[int(round(y))]
        lo = int(x) - 10
        seg = row[lo:lo + 21]
        xc = lo + float((np.arange(21) * seg).sum() / seg.sum())
        assert abs(xc - x) < 1.0
        assert seg.max() > 0.5  # a 3 mm crack at 2.25 mm GSD is a solid dark line


def test_thin_crack_is_faint_and_wide_crack_is_solid(tunnel, rig):
    cam = rig.camera("front")
    T = T_right_wall(12.003, 2.0, 1.125)  # GSD 2.53 mm at scale 0.5; crack off the pixel boundaries
    contrast = {}
    for w_mm in (0.5, 5.0):
        crack = Crack(0, np.array([[12.0, 1.5], [12.0, 2.5]]), np.array([w_mm, w_mm]), "wall")
        ds = dataclasses.replace(empty(tunnel), cracks=(crack,))
        a = render_image(tunnel, ds, cam, T, 0.5, settings=FIXED, return_signal=True)
        b = render_image(tunnel, empty(tunnel), cam, T, 0.5, settings=FIXED, return_signal=True)
        contrast[w_mm] = float(((b - a) / np.maximum(b, 1e-6))[250:350].max(axis=1).mean())
    assert 0.1 < contrast[0.5] < 0.3  # 0.5 mm of a 2.5 mm footprint: ~18 % darker
    assert contrast[5.0] > 0.7


def test_determinism_and_seed_dependence(tunnel, rig):
    cam = rig.camera("front")
    ds = place_defects(tunnel, seed=2)
    T = T_right_wall(8.0, 2.5, 2.0)
    kw = dict(velocity_map=np.array([1.5, 0.0, 0.0]), exposure_s=0.003)
    a = render_image(tunnel, ds, cam, T, 0.25, rng=np.random.default_rng(7), **kw)
    b = render_image(tunnel, ds, cam, T, 0.25, rng=np.random.default_rng(7), **kw)
    assert a.dtype == np.uint8 and a.shape == (300, 400)
    assert a.tobytes() == b.tobytes()
    other = Tunnel(dataclasses.replace(tunnel.spec, seed=6))
    c = render_image(other, ds, cam, T, 0.25, rng=np.random.default_rng(7), **kw)
    assert np.mean(np.abs(a.astype(int) - c.astype(int))) > 3


def test_full_resolution_ids(tunnel, rig):
    cam = rig.camera("front")
    img = render_image(tunnel, place_defects(tunnel, seed=1), cam, T_right_wall(8.0, 2.5, 2.0), 1.0,
                       rng=np.random.default_rng(0))
    assert img.shape == (1200, 1600) and img.dtype == np.uint8
    assert 40 < img.mean() < 220


def test_thermal_inlet_is_colder_by_its_offset(tunnel, rig):
    cam = rig.camera("thermal")
    s_c, u_c, off = 15.0, 2.0, -2.0
    inlet = WaterInlet(0, (s_c, u_c), (0.3, 0.25), np.zeros((4, 2)), 0.4, -1.0, 1.0, 0.08, (0.0, 0.5, 0.0), off, "wall")
    ds = dataclasses.replace(empty(tunnel), inlets=(inlet,))
    d = 2.0
    img = render_image(tunnel, ds, cam, T_right_wall(s_c, u_c, d), 1.0, rng=np.random.default_rng(3))
    assert img.dtype == np.uint16 and img.shape == (480, 640)
    Km = cam.K(1.0)
    x, y = project(Km, s_c, u_c, d, s_c, u_c)
    t_centre = img[int(y) - 2:int(y) + 3, int(x) - 2:int(x) + 3].mean() / 100.0
    t_dry = float(temperature_k(tunnel, s_c, u_c))
    assert t_centre - t_dry == pytest.approx(off, abs=0.2)
    # away from the inlet (beside it, not in the streak below) the lining is at the dry field
    xo, yo = project(Km, s_c, u_c, d, s_c + 0.5, u_c + 0.3)
    t_out = img[int(yo) - 2:int(yo) + 3, int(xo) - 2:int(xo) + 3].mean() / 100.0
    assert t_out == pytest.approx(float(temperature_k(tunnel, s_c + 0.5, u_c + 0.3)), abs=0.1)


def test_led_falloff_far_wall_is_darker(tunnel, rig):
    cam = rig.camera("front")
    near = render_image(tunnel, None, cam, T_right_wall(10.0, 2.5, 1.5), 0.25, settings=FIXED, return_signal=True)
    far = render_image(tunnel, None, cam, T_right_wall(10.0, 2.5, 3.0), 0.25, settings=FIXED, return_signal=True)
    c = (slice(120, 180), slice(170, 230))
    ratio = far[c].mean() / near[c].mean()
    assert ratio == pytest.approx(0.25, abs=0.06)  # 1/d^2 on axis, same texture statistics


def test_motion_blur_matches_averaged_sub_exposures(tunnel, rig):
    cam = rig.camera("front")
    v, t_exp, s_cam = 2.0, 0.004, 10.0  # 8 mm during the exposure = 3.6 px at 2.25 mm GSD
    kw = dict(settings=FIXED, return_signal=True, exposure_s=t_exp)
    still = render_image(tunnel, None, cam, T_right_wall(s_cam, 2.5, 1.0), 0.5, **kw)
    moving = render_image(tunnel, None, cam, T_right_wall(s_cam, 2.5, 1.0), 0.5, velocity_map=np.array([v, 0.0, 0.0]),
                          **kw)
    # reference: the camera really moving, sampled at 8 instants of the exposure
    n = 8
    ref = np.mean([render_image(tunnel, None, cam, T_right_wall(s_cam + v * t_exp * ((k + 0.5) / n - 0.5), 2.5, 1.0),
                                0.5, **kw) for k in range(n)], axis=0)
    c = (slice(20, -20), slice(20, -20))
    assert np.abs(moving - ref)[c].mean() < 0.3 * np.abs(still - ref)[c].mean()


def test_apriltag_is_detected_on_the_floor(tunnel, rig):
    cam = rig.camera("front")
    tag = tunnel.tag_poses()[1]
    T = np.eye(4)
    T[:3, 0] = (0.0, -1.0, 0.0)  # looking straight down, image x = -y (right), image y = -x
    T[:3, 1] = (-1.0, 0.0, 0.0)
    T[:3, 2] = (0.0, 0.0, -1.0)
    T[:3, 3] = tag["centre"] + np.array([0.0, 0.0, 1.5])
    img = render_image(tunnel, None, cam, T, 0.5, rng=np.random.default_rng(0))
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and tag["id"] in ids.ravel()


@pytest.mark.parametrize("scale", [0.0, -0.5, 1.5, float("nan"), 1e9])
def test_bad_scale_is_bad_input(tunnel, rig, scale):
    with pytest.raises(BadInput):
        render_image(tunnel, None, rig.camera("front"), T_right_wall(10.0, 2.5, 2.0), scale)
