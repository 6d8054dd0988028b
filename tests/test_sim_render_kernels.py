"""Renderer kernels against their numpy references, and the hybrid ray caster against Open3D."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport.geometry.tunnel import Region, Tunnel
from tunnelreport.rig import load_rig
from tunnelreport.sim import kernels as K
from tunnelreport.sim.defects import place_defects
from tunnelreport.sim.render import RenderSettings, cast_image, scene_for
from tunnelreport.sim.texture import albedo

coord = st.floats(-50.0, 200.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(x=coord, y=coord, salt=st.integers(0, 2**40))
def test_value_noise_matches_reference(x, y, salt):
    ref = K.value_noise_ref(np.array([x]), np.array([y]), salt)[0]
    assert K.value_noise(x, y, np.uint64(salt)) == pytest.approx(ref, abs=1e-12)
    assert 0.0 <= ref <= 1.0


@settings(max_examples=40, deadline=None)
@given(x=coord, y=coord, fp=st.floats(0.0, 0.2), salt=st.integers(0, 2**30))
def test_fbm_matches_reference(x, y, fp, salt):
    ref = K.fbm_ref(np.array([x]), np.array([y]), np.array([fp]), salt, 0.045, 4, 2.8, 0.85)[0]
    assert K.fbm(x, y, fp, np.uint64(salt), 0.045, 4, 2.8, 0.85) == pytest.approx(ref, abs=1e-9)


def test_fbm_fades_to_mean_for_coarse_footprints():
    x = np.linspace(0, 10, 1000)
    v = K.fbm_ref(x, 0.3 * x, np.full_like(x, 1.0), 7, 0.045, 4, 2.8, 0.85)
    assert np.allclose(v, 0.5)  # every octave (<= 6 cm) is below one 1 m footprint


@settings(max_examples=80, deadline=None)
@given(d=st.floats(-0.02, 0.02), hw=st.floats(0.0, 0.01), fp=st.floats(0.0, 0.01))
def test_box_coverage_matches_reference(d, hw, fp):
    assert K.box_coverage(d, hw, fp) == pytest.approx(float(K.box_coverage_ref(d, hw, fp)), abs=1e-12)


def test_box_coverage_is_the_width_fraction_for_thin_bands():
    # a 0.3 mm crack under a 1 mm footprint covers 30 % of it; a 3 mm one covers all of it
    assert K.box_coverage(0.0, 0.00015, 0.001) == pytest.approx(0.3)
    assert K.box_coverage(0.0, 0.0015, 0.001) == pytest.approx(1.0)


@settings(max_examples=40, deadline=None)
@given(p=st.tuples(coord, coord), a=st.tuples(coord, coord), b=st.tuples(coord, coord))
def test_seg_distance_matches_reference(p, a, b):
    d_ref, t_ref = K.seg_distance_ref(np.array([p]), np.array([a]), np.array([b]))
    d, t = K.seg_distance(*p, *a, *b)
    assert d == pytest.approx(d_ref[0, 0], abs=1e-9)


def test_binned_strokes_equal_brute_force():
    """Grid binning must not lose a segment: binned coverage == coverage over all segments."""
    tunnel = Tunnel.from_preset("italy-real")
    ds = place_defects(tunnel, seed=3, cracks_per_100m2=20.0)
    pk = ds.packed
    rng = np.random.default_rng(0)
    crack = ds.cracks[0]
    near = crack.polyline_su[rng.integers(0, len(crack.polyline_su), 300)] + rng.normal(0, 0.003, (300, 2))
    fp = 0.0012
    for s, u in near:
        core, halo, tape = K.strokes_px(s, u, fp, pk.grid, pk.seg_cell_start, pk.seg_cell_items, pk.seg, pk.seg_hw,
                                        pk.seg_kind)
        d, t = K.seg_distance_ref(np.array([[s, u]]), pk.seg[:, :2], pk.seg[:, 2:])
        hw = pk.seg_hw[:, 0] + t[0] * (pk.seg_hw[:, 1] - pk.seg_hw[:, 0])
        is_crack = pk.seg_kind == K.KIND_CRACK
        ref = K.box_coverage_ref(d[0][is_crack], hw[is_crack], fp).max()
        assert core == pytest.approx(ref, abs=1e-12)


def test_albedo_is_deterministic_and_bounded():
    tunnel = Tunnel.from_preset("italy-real")
    s = np.linspace(1, 30, 5000)
    u = np.linspace(0.1, 5, 5000)
    a1 = albedo(s, u, 0.001, Region.WALL, tunnel=tunnel)
    a2 = albedo(s, u, 0.001, Region.WALL, tunnel=tunnel)
    assert a1.dtype == np.float32 and np.array_equal(a1, a2)
    assert a1.min() >= 0 and a1.max() <= 1 and a1.std() > 0.03
    # coarse footprints average the fine detail out: less variance, about the same mean
    a_coarse = albedo(s, u, 0.05, Region.WALL, tunnel=tunnel)
    assert a_coarse.std() < a1.std()
    assert abs(a_coarse.mean() - a1.mean()) < 0.05


@pytest.mark.parametrize("pose", [((10.0, 0.0, 2.0), "front"), ((22.0, 1.5, 4.0), "right"), ((30.0, -1.0, 5.0), "up"),
                                  ((14.0, 0.5, 3.0), "left")])
def test_hybrid_cast_equals_open3d(pose):
    (x, y, z), cam_name = pose
    tunnel = Tunnel.from_preset("italy-real")  # bench, catenary, AprilTags, uneven floor
    cam = load_rig().camera(cam_name)
    T_base = np.eye(4)
    T_base[:3, 3] = (x, y, z)
    T = T_base @ cam.mount.T_base_from_optical()
    scale = 0.25
    hits = cast_image(tunnel, cam, T, scale, RenderSettings(), scene_for(tunnel, None))
    Km = cam.K(scale)
    w, h = cam.scaled_size(scale)
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d = np.stack([(uu - Km[0, 2]) / Km[0, 0], (vv - Km[1, 2]) / Km[1, 1], np.ones_like(uu)], -1).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True) @ T[:3, :3].T
    ref = tunnel.cast(np.broadcast_to(T[:3, 3], d.shape), d)
    reg = hits["region"].ravel()
    assert np.mean(reg == ref.region) > 0.998  # a few pixels on region edges may differ (float32 in Open3D)
    same = (reg == ref.region) & np.isfinite(ref.s)
    assert np.quantile(np.abs(hits["s"].ravel()[same] - ref.s[same]), 0.999) < 1e-3
    assert np.quantile(np.abs(hits["u"].ravel()[same] - ref.u[same]), 0.999) < 1e-3
    ok = np.isfinite(ref.t) & (reg == ref.region)
    rel = np.abs(hits["t"].ravel()[ok] - ref.t[ok]) / ref.t[ok]
    # exact but for rare grazing self-occlusions (bench edge, floor bumps) that no grid ray saw
    assert np.mean(rel < 1e-5) > 0.9995


def test_cached_noise_equals_uncached_along_a_pixel_row():
    """The per-octave lattice cache of the renderer must not change a single value."""
    cache = K.new_cache()
    s = 10.0 + np.arange(3000) * 0.0007
    u = 2.0 + np.arange(3000) * 0.0002
    for x, y in zip(s, u, strict=True):
        a = K._fbm_c(x, y, 0.001, np.uint64(99), 0.045, 4, 2.8, 0.85, cache, 2)
        assert a == K.fbm(x, y, 0.001, np.uint64(99), 0.045, 4, 2.8, 0.85)


def test_finish_visual_matches_reference():
    rng = np.random.default_rng(0)
    sig = rng.uniform(0, 12000, 5000).astype(np.float32)
    noise = rng.standard_normal(5000).astype(np.float32)
    out = np.empty(5000, np.uint8)
    K.finish_visual(sig, noise, 0.7, 6.25, 255.0 / 10500.0, out)
    ref = K.finish_visual_ref(sig, noise, 0.7, 6.25, 255.0 / 10500.0)
    assert np.mean(out == ref) > 0.999 and np.abs(out.astype(int) - ref).max() <= 1  # float32 vs float64 rounding
