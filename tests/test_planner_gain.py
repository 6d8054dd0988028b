"""Gains on a known wall: the inspection gain (Eq. 4-6) by hand count, and the reconstruction gain
(impact factor, frontier / new voxel weights, kernel against its plain reference, decrease with weight)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tunnelreport.mapping import VoxelMap, integrate_cloud, to_arrays
from tunnelreport.planner.gain import InspectionGain, RayBundle
from tunnelreport.planner.reconstruction import (
    ReconstructionGain,
    ReconstructionParams,
    impact_factor,
    recon_gain_reference,
    section_rays,
)

VS = 0.2
WALL_X = 2.05  # points on x = 2.05: the wall is the voxel column i = 10, x in [2.0, 2.2)


def wall_map(n_frames: int = 1, origin=(0.1, 0.1, 1.1)) -> VoxelMap:
    yy, zz = np.meshgrid(np.arange(-3.0, 5.0, 0.05), np.arange(-2.0, 4.0, 0.05))
    pts = np.column_stack([np.full(yy.size, WALL_X), yy.ravel() + 0.01, zz.ravel() + 0.01])
    vm = VoxelMap()
    for _ in range(n_frames):
        integrate_cloud(vm, pts, np.asarray(origin, float), 6.0)
    return vm


def fan(n: int = 9, half_deg: float = 30.0) -> np.ndarray:
    a = np.radians(np.linspace(-half_deg, half_deg, n))
    az, el = np.meshgrid(a, a)
    d = np.column_stack([np.ones(az.size), np.tan(az.ravel()), np.tan(el.ravel())])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def hand_count(o: np.ndarray, dirs: np.ndarray, d_sensed: float) -> int:
    """Distinct wall voxels (j, k) where the rays enter the wall face x = 2.0 within d_sensed."""
    t = (2.0 - o[0]) / dirs[:, 0]
    hit = o + t[:, None] * dirs
    ok = t <= d_sensed
    assert np.all(np.abs(t - d_sensed) > 0.01)  # no ray decided by rounding
    return len({(int(math.floor(y / VS)), int(math.floor(z / VS))) for y, z in hit[ok, 1:]})


def test_inspection_gain_hand_count_on_a_wall():
    vm = wall_map()
    dirs = fan()
    bundle = RayBundle(np.zeros_like(dirs), dirs, np.zeros(len(dirs), np.int64), ("test",))
    p = np.array([0.1, 0.1, 1.1])
    for d_sensed in (1.95, 2.13, 2.35):
        g = InspectionGain(bundle, d_sensed)
        want = hand_count(p, dirs, d_sensed)
        assert want > 0
        assert g.viewpoint(vm, p, 0.0) == want
    # facing away from the wall: nothing; after marking, the same view gives nothing new (sensed before)
    g = InspectionGain(bundle, 2.35)
    assert g.viewpoint(vm, p, math.pi) == 0
    T = np.eye(4)
    T[:3, 3] = p
    assert g.mark(vm, T) == hand_count(p, dirs, 2.35)
    assert g.viewpoint(vm, p, 0.0) == 0
    # Eq. 4: the trajectory gain sums viewpoints at n points after a up to b
    g2 = InspectionGain(bundle, 2.35)
    vm2 = wall_map()
    a, b = np.array([-0.3, 0.1, 1.1]), p
    want = sum(g2.viewpoint(vm2, a + (b - a) * k / 2, 0.0) for k in (1, 2))
    assert g2.trajectory(vm2, a, b, 0.0, 2) == want


def test_impact_factor_formula():
    p = ReconstructionParams()
    z = 2.0
    a = 2 * math.atan(VS / (2 * z))
    w_new = a * a / (p.ray_angle_x * p.ray_angle_y) / z**2
    assert impact_factor(z, 0.0, VS, p.ray_angle_x, p.ray_angle_y) == 1.0
    assert math.isclose(impact_factor(z, w_new, VS, p.ray_angle_x, p.ray_angle_y), 0.5)
    assert math.isclose(impact_factor(z, 99 * w_new, VS, p.ray_angle_x, p.ray_angle_y), 0.01)
    # closer views add more weight, so they still pay on a well-observed voxel
    assert impact_factor(1.0, 5.0, VS, p.ray_angle_x, p.ray_angle_y) > impact_factor(3.0, 5.0, VS, p.ray_angle_x,
                                                                                          p.ray_angle_y)


def test_single_ray_through_unknown_counts_new_voxels():
    vm = VoxelMap()
    g = ReconstructionGain(dataclasses.replace(ReconstructionParams(), n_directions=1, rays_x=1, rays_y=1,
                                               ray_length_m=1.0))
    # one ray along +x from a voxel centre through 1 m of unknown space: voxels i = 0..5, 1.5 each
    out = g.sections(vm, np.array([0.1, 0.1, 0.1]))
    assert out.tolist() == [6 * 1.5]


def test_reconstruction_gain_decreases_with_tsdf_weight():
    p = np.array([0.1, 0.1, 1.1])
    gains, weights = [], []
    for n in (1, 2, 4, 8, 16, 300):
        vm = wall_map(n)
        g = ReconstructionGain()
        sec = g.sections(vm, p)
        gains.append(float(sec[0]))  # section 0 looks along +x at the wall through mapped free space
        a = to_arrays(vm)
        weights.append(float(a["weight"][a["state"] == 2].mean()))
    assert all(w1 > w0 for w0, w1 in zip(weights, weights[1:], strict=False))
    assert all(g1 < g0 for g0, g1 in zip(gains, gains[1:], strict=False)), gains
    assert gains[-1] == 0.0  # every wall voxel below the minimum impact factor: "done"
    # one frame: each hit voxel's impact factor is about 1 / (1 + pixels it got / pixels a view would give)
    assert 0.05 < gains[0] / 100 < 10


def test_bounding_volume_zeroes_voxels_outside():
    vm = VoxelMap()
    g = ReconstructionGain(dataclasses.replace(ReconstructionParams(), n_directions=1, rays_x=1, rays_y=1,
                                               ray_length_m=1.0))
    g.set_bounds(np.zeros(3), np.array([1.0, 0.0, 0.0]), -1.0, 0.5)  # voxel centres x <= 0.5 count
    assert g.sections(vm, np.array([0.1, 0.1, 0.1])).tolist() == [3 * 1.5]


def test_yaw_window_and_tie_rule():
    g = ReconstructionGain()
    sec = np.zeros(12)
    sec[3], sec[4] = 5.0, 7.0
    gain, yaw = g.best_window(sec)
    assert gain == 12.0 and math.isclose(yaw, math.radians(3 * 30 + 15))
    assert g.best_window(np.zeros(12), travel_yaw=0.4) == (0.0, 0.4)


@st.composite
def random_scene(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    n = draw(st.integers(20, 400))
    # a rough box room plus clutter, integrated from a few origins
    pts = rng.uniform(-3, 3, (n, 3))
    face = rng.integers(0, 3, n)
    pts[np.arange(n), face] = np.where(rng.random(n) < 0.5, -3.0, 3.0) + rng.normal(0, 0.05, n)
    origins = rng.uniform(-1.5, 1.5, (draw(st.integers(1, 3)), 3))
    view = rng.uniform(-2, 2, 3)
    return pts, origins, view, draw(st.booleans())


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_scene())
def test_kernel_matches_reference(scene):
    pts, origins, view, accurate = scene
    vm = VoxelMap()
    for o in origins:
        integrate_cloud(vm, pts, o, 6.0)
    params = dataclasses.replace(ReconstructionParams(), rays_x=3, rays_y=4, ray_length_m=3.0,
                                 accurate_frontiers=accurate)
    g = ReconstructionGain(params)
    bounds = (np.array([0.3, -0.2, 0.0]), np.array([0.6, 0.8, 0.0]), -2.0, 1.5)
    g.set_bounds(*bounds)
    dirs, grp = section_rays(params)
    got = g.sections(vm, view)
    want = recon_gain_reference(to_arrays(vm), view, dirs, grp, params.n_directions, params.ray_length_m, params,
                                bounds)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    # the scratch cube is reused across calls: a second call gives the same answer
    np.testing.assert_allclose(g.sections(vm, view), got)


def test_rig_near_limit_reaches_every_inspection_ray_user(tmp_path):
    """The rig's ``inspection_near_m`` is what the simulator's marking, the tree planner's gain and the replay's
    marking use (a rig TOML can change it), and a bundle's near limit reaches both kernels: on the known wall,
    only rays entering it at >= the limit count."""
    from pathlib import Path

    from tunnelreport.rig import load_rig
    from tunnelreport.sim.world import SimConfig, build_world

    assert load_rig("paper").inspection_near_m == 0.3
    world = build_world(SimConfig(tunnel="rome-sim", planner="ours", duration_s=1.0, images=False))
    assert world.inspection_gain.bundle.near_m == 0.3 and world.inspection_gain.marks.near_m == 0.3
    assert world.planner.bundle.near_m == 0.3
    src = (Path(__file__).parents[1] / "tunnelreport" / "presets" / "rig" / "paper.toml").read_text()
    assert "inspection_near_m = 0.3\n" in src
    (tmp_path / "rig.toml").write_text(src.replace("inspection_near_m = 0.3\n", "inspection_near_m = 0.5\n"))
    assert load_rig(tmp_path / "rig.toml").inspection_near_m == 0.5

    vm = wall_map()
    dirs = fan()
    p = np.array([0.1, 0.1, 1.1])
    near = 2.1
    t = (2.0 - p[0]) / dirs[:, 0]  # where each ray enters the wall face x = 2.0
    hit = p + t[:, None] * dirs
    ok = (t >= near) & (t <= 2.35)
    assert np.all(np.abs(t - near) > 0.01) and 0 < ok.sum() < len(t)
    want = len({(int(math.floor(y / VS)), int(math.floor(z / VS))) for y, z in hit[ok, 1:]})
    bundle = RayBundle(np.zeros_like(dirs), dirs, np.zeros(len(dirs), np.int64), ("test",), near_m=near)
    g = InspectionGain(bundle, 2.35)
    assert g.viewpoint(vm, p, 0.0) == want < hand_count(p, dirs, 2.35)
    T = np.eye(4)
    T[:3, 3] = p
    assert g.mark(vm, T) == want
    d = g.marks.distance_m
    assert np.array_equal(np.isfinite(d), t >= near)  # nearer rays pass the one-voxel wall: no hit behind it
