"""Mapping/localisation sensors against the mesh and the configured noise."""

import math

import numpy as np
import pytest

from tunnelreport.geometry.se3 import rot_z
from tunnelreport.geometry.tunnel import ProfileSpec, SegmentSpec, Tunnel, TunnelSpec
from tunnelreport.rig import DepthSpec, RangefinderSpec, load_rig
from tunnelreport.sim.sensors import DepthCamera, DriftingOdometry, OdometryDrift, Rangefinder


@pytest.fixture(scope="module")
def box_tunnel():
    return Tunnel(TunnelSpec(name="t", centreline=(SegmentSpec("straight", 40.0),),
                             profile=ProfileSpec("horseshoe", 7.0, 9.0)))


def _pose(p, yaw=0.0):
    T = np.eye(4)
    T[:3, :3] = rot_z(yaw)
    T[:3, 3] = p
    return T


def test_depth_points_lie_on_the_wall_within_the_noise_model(box_tunnel):
    spec = load_rig().depth
    cam = DepthCamera(spec, 160, 120)
    # face the right wall (yaw -90 deg) from 2 m away: the wall plane is y = -3.5
    T = _pose([10.0, -1.5, 3.0], -math.pi / 2)
    pts = cam.capture(box_tunnel, T, np.random.default_rng(0))
    pts = pts[pts[:, 2] < spec.max_range_m + 1.0]  # returns only (no-return pixels sit at the far clip)
    assert len(pts) > 0.5 * 160 * 120
    Tm = T @ cam.T_base_from_optical
    pw = pts.astype(float) @ Tm[:3, :3].T + Tm[:3, 3]
    on_wall = pw[:, 2] < 5.4  # below the spring line: the planar wall
    z = pts[on_wall, 2].astype(float)
    resid = pw[on_wall, 1] + 3.5
    sigma = spec.noise_a_per_m * z**2
    # normalised residuals are standard normal (depth noise along the optical axis ~ along -y here)
    zn = resid / sigma
    assert abs(zn.mean()) < 0.1 and 0.85 < zn.std() < 1.15
    assert pts[:, 2].max() <= spec.max_range_m + 1e-3


def test_depth_respects_max_range(box_tunnel):
    cam = DepthCamera(DepthSpec(), 64, 48)
    T = _pose([5.0, 0.0, 3.0], 0.0)  # looking down a 40 m tunnel: far points dropped
    pts = cam.capture(box_tunnel, T, np.random.default_rng(1))
    z = pts[:, 2]
    far = np.isclose(z, DepthSpec().far_clip_m)
    assert far.any()  # the open tunnel ahead: published at the far clip, so the map clears free space
    assert np.all(z[~far] <= 6.0 + 0.1)


def test_rangefinder_over_flat_floor(box_tunnel):
    rf = Rangefinder(RangefinderSpec())
    T = np.stack([_pose([x, 0.0, h]) for x, h in [(5, 2.0), (6, 3.0), (7, 4.0)]])
    r = rf.measure_many(box_tunnel, T, np.random.default_rng(2))
    np.testing.assert_allclose(r, [1.9, 2.9, 3.9], atol=0.1)  # mount 0.1 m below base_link
    T_hi = np.stack([_pose([5, 0, 8.0])])
    rf_short = Rangefinder(RangefinderSpec(max_range_m=5.0))
    assert np.isinf(rf_short.measure_many(box_tunnel, T_hi, np.random.default_rng(3))[0])


def test_odometry_drift_statistics_match_configuration():
    """Position random walk: the error variance grows as sigma^2 * distance (per axis)."""
    sigma = 0.05
    params = OdometryDrift(scale_sigma=0.0, position_rw_m_per_sqrt_m=sigma, yaw_rw_rad_per_sqrt_m=0.0,
                           z_bias_sigma_m_per_m=0.0)
    n_runs, n = 400, 200
    x = np.linspace(0, 100.0, n)  # 100 m straight at constant altitude
    p_true = np.column_stack([x, np.zeros(n), np.full(n, 2.0)])
    errs = []
    for k in range(n_runs):
        odo = DriftingOdometry(params, np.random.default_rng(k))
        est, _ = odo.update(p_true, np.zeros(n))
        errs.append(est[-1] - p_true[-1])
    errs = np.array(errs)
    expected = sigma * math.sqrt(100.0)
    assert errs.std(axis=0) == pytest.approx([expected] * 3, rel=0.12)
    assert np.all(np.abs(errs.mean(axis=0)) < 3 * expected / math.sqrt(n_runs))


def test_odometry_scale_and_yaw_drift():
    params = OdometryDrift(scale_sigma=0.01, position_rw_m_per_sqrt_m=0.0, yaw_rw_rad_per_sqrt_m=0.002,
                           z_bias_sigma_m_per_m=0.0)
    x = np.linspace(0, 50.0, 500)
    p = np.column_stack([x, np.zeros_like(x), np.ones_like(x)])
    finals, yaws, scales = [], [], []
    for k in range(300):
        odo = DriftingOdometry(params, np.random.default_rng(100 + k))
        est, yaw = odo.update(p, np.zeros_like(x))
        finals.append(est[-1])
        yaws.append(yaw[-1])
        scales.append(odo.scale)
    assert np.std(scales) == pytest.approx(0.01, rel=0.15)
    assert np.std(yaws) == pytest.approx(0.002 * math.sqrt(50), rel=0.15)
    # the default is of the order of the T265's ~1 % of distance travelled
    d = OdometryDrift()
    per_100m = math.hypot(d.scale_sigma * 100, d.position_rw_m_per_sqrt_m * 10, d.yaw_rw_rad_per_sqrt_m * 10 * 50)
    assert 0.3 < per_100m < 3.0


def test_odometry_without_drift_is_exact():
    odo = DriftingOdometry(OdometryDrift(enabled=False), np.random.default_rng(0))
    p = np.random.default_rng(1).normal(size=(50, 3)).cumsum(axis=0)
    est, yaw = odo.update(p, np.zeros(50))
    np.testing.assert_allclose(est, p, atol=1e-12)


def test_drift_kernel_matches_reference():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from tunnelreport.sim.kernels import drift_update_kernel, drift_update_ref

    @settings(max_examples=30, deadline=None)
    @given(seed=st.integers(0, 10_000), n=st.integers(1, 50))
    def check(seed, n):
        rng = np.random.default_rng(seed)
        p = rng.normal(size=(n, 3)).cumsum(axis=0)
        normals = rng.standard_normal((n, 4))
        last, est = rng.normal(size=3), rng.normal(size=3)
        args = (0.01, 0.003, 0.02, 0.0015)
        ref_est, ref_yaw = drift_update_ref(last.copy(), est.copy(), 0.1, p, normals, 1.0 + args[0], *args[1:])
        out_e, out_y = np.empty((n, 3)), np.empty(n)
        d = drift_update_kernel(last.copy(), est.copy(), 0.1, p, normals, 1.0 + args[0], *args[1:], out_e, out_y)
        np.testing.assert_allclose(out_e, ref_est, atol=1e-9)
        np.testing.assert_allclose(out_y, ref_yaw, atol=1e-12)
        assert d == pytest.approx(ref_yaw[-1])

    check()


def _capture_reference(cam, tunnel, T_map_from_base, rng):
    """The depth frame as the whole-mesh cast gives it (the capture's definition, without its shortcuts)."""
    T = T_map_from_base @ cam.T_base_from_optical
    dirs = cam.rays_optical @ T[:3, :3].T
    z = tunnel.cast_distance(T[:3, 3][None], dirs, nthreads=1) * cam.rays_optical[:, 2]
    s = cam.spec
    ok = np.isfinite(z) & (z >= s.min_range_m) & (z <= s.max_range_m)
    far = ~ok & ~(z < s.min_range_m)
    zr = z[ok]
    z_noisy = zr + rng.standard_normal(zr.size) * s.noise_a_per_m * zr * zr
    pts = cam.rays_optical[ok] / cam.rays_optical[ok, 2:3] * z_noisy[:, None]
    pts_far = cam.rays_optical[far] / cam.rays_optical[far, 2:3] * s.far_clip_m
    return np.vstack([pts, pts_far]).astype(np.float32)


def test_depth_capture_equals_the_whole_mesh_reference():
    """The capture casts on the mesh near the camera (Tunnel.cast_distance max_dist): the frames are those of
    the whole-mesh cast, bit for bit, in a curved tunnel with catenary, tags and an uneven floor."""
    tunnel = Tunnel.from_preset("italy-real")
    cam = DepthCamera(load_rig().depth, 64, 48)
    rng = np.random.default_rng(4)
    for _ in range(25):
        s = rng.uniform(0.0, 60.0)
        c, t, n = tunnel.centreline.frame(s)
        p = c[0] + rng.uniform(-2.0, 2.0) * n[0] + np.array([0.0, 0.0, rng.uniform(1.0, 5.0)])
        T = _pose(p, math.atan2(t[0, 1], t[0, 0]) + rng.uniform(-2.0, 2.0))
        a = _capture_reference(cam, tunnel, T, np.random.default_rng(7))
        b = cam.capture(tunnel, T, np.random.default_rng(7))
        assert a.dtype == b.dtype == np.float32
        np.testing.assert_array_equal(a, b)
