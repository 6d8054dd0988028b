"""Scan-to-map matching (localization/mapmatch.py): the map's local planes against a brute-force twin,
a known wall, and the matcher recovering a known offset of a cloud in a mapped straight tunnel."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tunnelreport import mapping as M
from tunnelreport.errors import BadInput
from tunnelreport.localization.mapmatch import MapMatcher, MapMatchParams
from tunnelreport.mapping import reference as ref


def _random_map(seed: int, vs: float) -> tuple[np.random.Generator, M.VoxelMap]:
    rng = np.random.default_rng(seed)
    vmap = M.VoxelMap(M.MapParams(voxel_size_m=vs, initial_blocks=1))
    for _ in range(3):  # a noisy wall plus scattered returns, seen from a few origins
        o = rng.uniform(-1.0, 1.0, 3)
        uv = rng.uniform(-2.0, 2.0, (300, 2))
        wall = np.column_stack([uv[:, 0], np.full(len(uv), 1.5) + rng.normal(0, 0.03, len(uv)), uv[:, 1]])
        junk = rng.uniform(-2.5, 2.5, (int(rng.integers(0, 60)), 3))
        M.integrate_cloud(vmap, np.vstack([wall, junk]), o, 4.0)
    return rng, vmap


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), vs=st.sampled_from([0.1, 0.2]), half=st.sampled_from([1, 2]),
       min_hits=st.sampled_from([1, 2, 3]))
def test_surface_planes_match_reference(seed, vs, half, min_hits):
    rng, vmap = _random_map(seed, vs)
    a = M.to_arrays(vmap)
    pts = np.vstack([rng.uniform(-2.5, 2.5, (30, 3)), np.column_stack([rng.uniform(-2, 2, 30), np.full(30, 1.4),
                                                                       rng.uniform(-2, 2, 30)])])
    f, c, n = M.surface_planes(vmap, pts, half, min_hits, 0.3)
    fr, cr, nr = ref.surface_planes_ref(a["ijk"], a["state"] == 2, a["hits"], pts, half, min_hits, 0.3, vs)
    # voxel sets give rational eigenvalue ratios: one that sits on the 0.3 threshold (to rounding) may go either
    # way; such points are those whose answer flips under a 1e-9 change of the threshold
    lo = ref.surface_planes_ref(a["ijk"], a["state"] == 2, a["hits"], pts, half, min_hits, 0.3 - 1e-9, vs)[0]
    hi = ref.surface_planes_ref(a["ijk"], a["state"] == 2, a["hits"], pts, half, min_hits, 0.3 + 1e-9, vs)[0]
    sure = lo == hi
    assert sure.mean() > 0.9
    np.testing.assert_array_equal(f[sure], fr[sure])
    f, fr = f & sure, fr & sure
    np.testing.assert_allclose(c[f], cr[f], atol=1e-9)
    np.testing.assert_allclose(n[f], nr[f], atol=1e-6)


def test_surface_planes_on_a_known_wall():
    """A wall at y = 1.5 (voxel layer 1.4-1.6 at 0.2 m): the plane has normal -y towards the sensor side and
    passes through the layer's centre; non-finite points and empty space are not found."""
    vmap = M.VoxelMap(M.MapParams())
    u, w = np.meshgrid(np.linspace(-2, 2, 81), np.linspace(-1, 2, 61))
    wall = np.column_stack([u.ravel(), np.full(u.size, 1.5), w.ravel()])
    for _ in range(3):
        M.integrate_cloud(vmap, wall, np.zeros(3), 5.0)
    f, c, n = M.surface_planes(vmap, np.array([[0.3, 1.3, 0.5], [0.0, 0.0, 0.0], [np.nan, 1.3, 0.5]]))
    assert f.tolist() == [True, False, False]
    np.testing.assert_allclose(n[0], [0.0, -1.0, 0.0], atol=1e-9)
    assert c[0, 1] == pytest.approx(1.5, abs=1e-9)  # the centre of the occupied layer [1.4, 1.6)
    # min_hits: the wall has 3 hits per voxel
    assert not M.surface_planes(vmap, np.array([[0.3, 1.3, 0.5]]), min_hits=4)[0][0]
    with pytest.raises(BadInput):
        M.surface_planes(vmap, np.zeros((1, 3)), half=0)


def _corridor_map():
    """A 3 m wide corridor along x (walls at y = +-1.5, floor z = 0), mapped from its axis."""
    vmap = M.VoxelMap(M.MapParams())
    xs, zs = np.meshgrid(np.arange(-2.0, 12.0, 0.05), np.arange(0.0, 3.0, 0.05))
    left = np.column_stack([xs.ravel(), np.full(xs.size, 1.53), zs.ravel()])
    right = np.column_stack([xs.ravel(), np.full(xs.size, -1.47), zs.ravel()])
    fx, fy = np.meshgrid(np.arange(-2.0, 12.0, 0.05), np.arange(-1.4, 1.45, 0.05))
    floor = np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)])
    pts = np.vstack([left, right, floor])
    for x in np.arange(0.0, 10.0, 0.5):
        o = np.array([x, 0.0, 1.2])
        near = pts[np.linalg.norm(pts - o, axis=1) <= 6.0]
        M.integrate_cloud(vmap, near, o, 6.0)
    return vmap, pts


def test_matcher_recovers_a_lateral_offset_and_leaves_the_axis_alone():
    vmap, pts = _corridor_map()
    o_true = np.array([5.0, 0.4, 1.2])
    sel = np.linalg.norm(pts - o_true, axis=1) <= 5.0
    cloud_world = pts[sel]
    for offset in ([0.0, 0.12, 0.0], [0.0, -0.09, 0.0], [0.35, 0.08, 0.0]):
        mm = MapMatcher()
        T_est = np.eye(4)
        T_est[:3, 3] = o_true + offset  # the estimate is off by `offset`; the cloud is what the sensor saw
        cloud_sensor = cloud_world - o_true
        for _ in range(15):
            st_ = mm.update(vmap, cloud_sensor, mm.correct(T_est))
            assert not st_.skipped
        got = mm.correct(T_est)[:3, 3]
        # across the corridor: recovered up to the map's quantisation. Both walls' voxel layers are centred
        # 3 cm to -y of the walls (1.53 -> 1.5, -1.47 -> -1.5), so the estimate settles 3 cm to -y
        assert got[1] == pytest.approx(o_true[1] - 0.03, abs=0.01), (offset, got)
        assert got[0] == pytest.approx(o_true[0] + offset[0], abs=1e-9)  # along it: unobservable, untouched
        assert got[2] == pytest.approx(o_true[2], abs=1e-12)  # z is left to the rangefinder


def test_matcher_steps_are_clipped_and_need_wall_pairs():
    vmap, pts = _corridor_map()
    o_true = np.array([5.0, 0.0, 1.2])
    cloud = pts[np.linalg.norm(pts - o_true, axis=1) <= 5.0] - o_true
    T = np.eye(4)
    T[:3, 3] = o_true + (0.0, 0.2, 0.0)
    mm = MapMatcher(MapMatchParams(max_step_m=0.03))
    st_ = mm.update(vmap, cloud, T)
    assert math.hypot(*st_.step[:2]) == pytest.approx(0.03, abs=1e-12) and st_.step[1] < 0
    # an empty map, or a cloud of floor only, gives no step and no change
    mm2 = MapMatcher()
    assert mm2.update(M.VoxelMap(M.MapParams()), cloud, T).skipped == "too few wall pairs"
    floor_only = cloud[np.abs(cloud[:, 2] + 1.2) < 1e-9]
    assert mm2.update(vmap, floor_only, T).skipped
    np.testing.assert_array_equal(mm2.T, np.eye(4))
    assert mm2.stats()["updates"] == 0 and mm2.stats()["skipped"] == 2


def test_params_are_checked():
    for kw in ({"radius_m": 0.0}, {"max_range_m": 0.1}, {"min_pairs": 1}, {"degenerate_ratio": 1.0},
               {"huber_m": math.nan}):
        with pytest.raises(BadInput):
            MapMatchParams(**kw)


def test_online_matching_keeps_the_estimate_across_the_tunnel():
    """Closed loop, drifting odometry (ours at 1.5 m, seed 8, 150 s): the estimate the onboard stack uses stays
    on the walls, the odometry's own position drifts across the tunnel."""
    from tunnelreport.evaluate.runner import NullSink, _load_planners
    from tunnelreport.sim.closed_loop import run_flight
    from tunnelreport.sim.world import SimConfig, build_world

    _load_planners()
    cfg = SimConfig(planner="ours", d_sensed_m=1.5, duration_s=150.0, seed=8, images=False, map_matching="on")
    world = build_world(cfg)
    res = run_flight(cfg, world, NullSink())
    assert res.collisions == 0
    tt = res.trigger_T_true[:, :3, 3]
    s, _, _ = world.tunnel.centreline.project(tt)
    _, tv, nv = world.tunnel.centreline.frame(s)
    lat_c = np.einsum("ij,ij->i", res.trigger_T_est[:, :3, 3] - tt, nv)
    lat_r = np.einsum("ij,ij->i", res.trigger_p_raw - tt, nv)
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(lat_r) > 0.15  # the odometry drifted across the tunnel
    assert rms(lat_c) < 0.4 * rms(lat_r)
    ax_c = np.einsum("ij,ij->i", res.trigger_T_est[:, :3, 3] - tt, tv)
    ax_r = np.einsum("ij,ij->i", res.trigger_p_raw - tt, tv)
    # along the tunnel the walls say nothing: the error there stays the odometry's, up to what the yaw
    # correction re-projects (a few tenths of a degree of yaw over the metres flown)
    assert rms(ax_c) < rms(ax_r) + 0.25
    assert res.stats["map_matching"]["updates"] > 1000


def test_matcher_recovers_a_yaw_error_from_both_walls():
    """Seen along the corridor (both walls, metres of lever), a 1.5 deg yaw error of the estimate is taken out
    a fifth at a time (yaw_gain 0.2); with yaw off it stays."""
    from tunnelreport.geometry.se3 import rot_z

    vmap, pts = _corridor_map()
    o_true = np.array([4.0, 0.0, 1.2])
    sel = (np.linalg.norm(pts - o_true, axis=1) <= 5.5) & (pts[:, 0] > o_true[0] + 0.3)
    cloud_sensor = pts[sel] - o_true  # the sensor frame is level and along +x
    T_est = np.eye(4)
    T_est[:3, :3] = rot_z(math.radians(1.5))
    T_est[:3, 3] = o_true
    for yaw_on, expect in ((True, 0.0), (False, 1.5)):
        mm = MapMatcher(MapMatchParams(estimate_yaw=yaw_on))
        steps = [mm.update(vmap, cloud_sensor, mm.correct(T_est)).step[2] for _ in range(40)]
        Tc = mm.correct(T_est)
        yaw = math.degrees(math.atan2(Tc[1, 0], Tc[0, 0]))
        assert yaw == pytest.approx(expect, abs=0.15), (yaw_on, yaw)
        if yaw_on:
            assert abs(math.degrees(steps[0])) <= 0.3 + 1e-12 and steps[0] < 0  # one clipped, low-passed step
            assert abs(Tc[1, 3] - o_true[1]) < 0.05  # and the position stays on the walls
