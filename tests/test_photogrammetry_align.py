"""Pure maths of the photogrammetry stage: similarity alignment, pose interpolation, pairs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tunnelreport.geometry.se3 import make_T, matrix_to_quat_xyzw, rpy_to_matrix
from tunnelreport.photogrammetry.align import (
    RandomWalkWhitener,
    Sim3,
    align_poses,
    gravity_align,
    position_errors,
    rms,
    rotation_errors_deg,
    select_pairs,
    tilt_to_z,
    umeyama,
)
from tunnelreport.photogrammetry.frames import interpolate_poses, select_keyframes, slerp_xyzw


def _random_sim(rng: np.random.Generator) -> Sim3:
    R = rpy_to_matrix(*rng.uniform(-np.pi, np.pi, 3))
    return Sim3(float(rng.uniform(0.3, 3.0)), R, rng.normal(0, 5, 3))


def _straight_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """Poses along a straight line (x axis) with small attitude jitter: the roll-ambiguous case."""
    T = np.empty((n, 4, 4))
    for i in range(n):
        T[i] = make_T(rpy_to_matrix(*rng.normal(0, 0.03, 3)), np.array([0.3 * i, 0.0, 2.0]) + rng.normal(0, 0.01, 3))
    return T


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_known_similarity(seed):
    rng = np.random.default_rng(seed)
    sim = _random_sim(rng)
    src = rng.normal(0, 2, (50, 3))
    est = umeyama(src, sim.apply(src))
    assert est.scale == pytest.approx(sim.scale, rel=1e-9)
    np.testing.assert_allclose(est.R, sim.R, atol=1e-9)
    np.testing.assert_allclose(est.t, sim.t, atol=1e-8)


@pytest.mark.parametrize("seed", range(5))
def test_align_poses_recovers_similarity_along_a_straight_line(seed):
    """Centres almost on a line leave the roll about it free; attitude (virtual axis points) pins it."""
    rng = np.random.default_rng(seed)
    sim = _random_sim(rng)
    T_dst = _straight_poses(30, rng)
    inv = Sim3(1.0 / sim.scale, sim.R.T, -(sim.R.T @ sim.t) / sim.scale)  # src = sim^-1(dst)
    T_src = inv.apply_pose(T_dst)
    est = align_poses(T_src, T_dst, arm_m=2.0)
    assert est.scale == pytest.approx(sim.scale, rel=1e-6)
    np.testing.assert_allclose(est.R, sim.R, atol=1e-6)
    np.testing.assert_allclose(est.apply_pose(T_src), T_dst, atol=1e-6)
    # with noisy destination positions the attitude still holds the roll to well under a degree
    noisy = T_dst.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.05, (30, 3))
    est2 = align_poses(T_src, noisy, arm_m=2.0)
    ang = np.degrees(np.arccos(np.clip((np.trace(est2.R.T @ sim.R) - 1) / 2, -1, 1)))
    assert ang < 1.0


def test_align_poses_rejects_an_outlier():
    rng = np.random.default_rng(3)
    T = _straight_poses(20, rng)
    bad = T.copy()
    bad[7, :3, 3] += [0.0, 3.0, 0.0]
    est = align_poses(T, bad, outlier_m=0.2)
    assert abs(est.scale - 1.0) < 1e-6
    assert np.median(position_errors(est.apply_pose(T), T)) < 1e-6


@settings(max_examples=30, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
def test_tilt_to_z_takes_a_vector_onto_up(x, y, z):
    v = np.array([x, y, z])
    assume(np.linalg.norm(v) > 1e-3)
    R = tilt_to_z(v)
    np.testing.assert_allclose(R @ (v / np.linalg.norm(v)), [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("with_scale", [False, True])
def test_gravity_align_recovers_a_known_transform_exactly(with_scale):
    rng = np.random.default_rng(4)
    sim = _random_sim(rng)
    if not with_scale:
        sim = Sim3(1.0, sim.R, sim.t)
    T_dst = _straight_poses(25, rng)
    inv = Sim3(1.0 / sim.scale, sim.R.T, -(sim.R.T @ sim.t) / sim.scale)
    est = gravity_align(inv.apply_pose(T_dst), T_dst, with_scale=with_scale)
    assert est.scale == pytest.approx(sim.scale, rel=1e-6)
    np.testing.assert_allclose(est.R, sim.R, atol=1e-6)
    np.testing.assert_allclose(est.apply_pose(inv.apply_pose(T_dst)), T_dst, atol=1e-5)


def _drifting(T_true: np.ndarray, seed: int) -> np.ndarray:
    """The simulator's odometry drift (sim/sensors.py) applied to a true trajectory; no vertical bias (the
    downward rangefinder's z correction removes it in flight)."""
    from tunnelreport.sim.sensors import DriftingOdometry, OdometryDrift

    drift = OdometryDrift(z_bias_sigma_m_per_m=0.0)
    rng = np.random.default_rng(seed)
    odo = DriftingOdometry(drift, rng)
    yaw = np.arctan2(T_true[:, 1, 0], T_true[:, 0, 0])
    p, y = odo.update(T_true[:, :3, 3], yaw)
    T = T_true.copy()
    T[:, :3, 3] = p
    for i in range(len(T)):  # the yaw drift, then the logged attitude's white noise (roll, pitch, yaw)
        T[i, :3, :3] = rpy_to_matrix(*rng.normal(0, drift.attitude_noise_rad, 3)) @ rpy_to_matrix(
            0.0, 0.0, y[i] - yaw[i]) @ T_true[i, :3, :3]
    return T


@pytest.mark.parametrize("seed", range(4))
def test_gravity_align_removes_most_of_a_random_walk_drift(seed):
    """A model with the true shape (in its own frame) aligned to odometry that drifts like the simulator's
    over 100 m: anchored at take-off, with the tilt from gravity, the delivered trajectory keeps well under
    half the raw drift, and less than an unweighted similarity keeps."""
    rng = np.random.default_rng(seed)
    n = 200
    T_true = np.empty((n, 4, 4))
    for i in range(n):  # 100 m along x, weaving 1 m across, level flight with small attitude jitter
        x = 0.5 * i
        T_true[i] = make_T(rpy_to_matrix(*rng.normal(0, 0.01, 2), 0.1 * np.cos(x / 8)),
                           np.array([x, np.sin(x / 8), 4.5]))
    T_odo = _drifting(T_true, seed)
    m = _random_sim(rng)
    T_src = Sim3(1.0, m.R, m.t).apply_pose(T_true)  # metric (the depth camera's scale), in its own frame
    raw = rms(position_errors(T_odo, T_true))
    ours = rms(position_errors(gravity_align(T_src, T_odo).apply_pose(T_src), T_true))
    plain = rms(position_errors(align_poses(T_src, T_odo, with_scale=False).apply_pose(T_src), T_true))
    assert raw > 0.05
    assert ours <= 0.5 * raw, (ours, raw)
    assert ours < plain


def test_interpolate_poses_linear_and_slerp():
    t = np.array([0, 1_000_000_000], np.int64)
    p = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    R1 = rpy_to_matrix(0, 0, np.pi / 2)
    q = np.stack([matrix_to_quat_xyzw(np.eye(3)), matrix_to_quat_xyzw(R1)])
    ok, T = interpolate_poses(np.array([500_000_000, 2_000_000_000, 1_000_000_000]), t, p, q, max_gap_s=2.0)
    assert ok.tolist() == [True, False, True]
    np.testing.assert_allclose(T[0, :3, 3], [1.0, 0, 0])
    np.testing.assert_allclose(T[0, :3, :3], rpy_to_matrix(0, 0, np.pi / 4), atol=1e-12)
    np.testing.assert_allclose(T[2, :3, :3], R1, atol=1e-12)
    ok_gap, _ = interpolate_poses(np.array([500_000_000]), t, p, q, max_gap_s=0.1)
    assert not ok_gap[0]
    qa = slerp_xyzw(q[:1], -q[1:], np.array([0.5]))  # antipodal input takes the short way
    np.testing.assert_allclose(np.abs(qa), np.abs(matrix_to_quat_xyzw(rpy_to_matrix(0, 0, np.pi / 4))[None]),
                               atol=1e-12)


def test_rotation_errors_and_keyframes():
    T = _straight_poses(10, np.random.default_rng(1))
    assert rotation_errors_deg(T, T).max() < 1e-5
    keep = select_keyframes(T, min_spacing_m=0.55, min_rotation_deg=90)
    assert keep.tolist() == [0, 2, 4, 6, 8]


def test_select_pairs_sequential_and_spatial():
    rng = np.random.default_rng(0)
    T = _straight_poses(6, rng)
    # two cameras per frame, the second looking the same way (spatial pairs across cameras)
    Tc = np.concatenate([T, T])
    fi = np.concatenate([np.arange(6), np.arange(6)])
    cam = np.repeat([0, 1], 6)
    pairs = select_pairs(fi, cam, Tc, overlap=2, max_distance_m=0.1, max_angle_deg=30, max_neighbors=1)
    s = {tuple(p) for p in pairs.tolist()}
    assert (0, 1) in s and (0, 2) in s and (0, 3) not in s  # sequential, overlap 2
    assert (0, 6) in s  # the other camera of the same frame (same centre and direction)
    assert all(i < j for i, j in s)


def test_surface_registration_recovers_a_similarity_on_a_tunnel():
    """Points on the lining of a curved tunnel, moved by a known small similarity: the ICP onto the design
    surface brings them back (to the surface: sub-mm; the scale and rotation: the known ones)."""
    import math

    from tunnelreport.geometry.tunnel import SegmentSpec, Tunnel, TunnelSpec
    from tunnelreport.photogrammetry.align import Sim3, register_to_surface

    spec = TunnelSpec(name="t", centreline=(SegmentSpec("straight", 10.0), SegmentSpec("arc", 20.0, radius_m=30.0)))
    tun = Tunnel(spec)
    rng = np.random.default_rng(2)
    s = rng.uniform(1.0, 29.0, 6000)
    u = rng.uniform(0.0, tun.profile.perimeter, 6000)
    P = tun.surface_point(s, u)
    a = math.radians(0.6)
    R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    known = Sim3(1.02, R, np.array([0.05, -0.08, 0.04]))
    S, info = register_to_surface(known.apply(P), tun.closest_points, iterations=40)
    back = S.apply(known.apply(P))
    # the mesh is piecewise linear (chords of ~1 mm sagitta here), so "on the surface" means a few mm
    assert np.median(tun.clearance(back)) < 3e-3
    assert S.scale * known.scale == pytest.approx(1.0, abs=3e-3)
    assert info["median_residual_before_m"] > 0.03 > 10 * info["median_residual_after_m"]


def test_sim3_then_composes_in_order():
    import math

    from tunnelreport.photogrammetry.align import Sim3

    a = math.radians(30)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    first, second = Sim3(2.0, Rz, np.array([1.0, 0.0, 0.0])), Sim3(0.5, Rz.T, np.array([0.0, 3.0, -1.0]))
    x = np.random.default_rng(0).normal(size=(20, 3))
    assert np.allclose(first.then(second).apply(x), second.apply(first.apply(x)))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 60), st.integers(0, 2**31 - 1), st.floats(1e-3, 0.5), st.floats(0.0, 0.3))
def test_random_walk_whitener_equals_the_dense_cholesky(n, seed, sigma0, rw):
    """O(n) innovations == L^-1 r with L = chol(sigma0^2 I + rw^2 min(d_i, d_j)), repeated d included."""
    from scipy.linalg import solve_triangular

    rng = np.random.default_rng(seed)
    steps = rng.exponential(1.0, n) * (rng.random(n) > 0.2)  # some zero steps (hovering)
    d = np.cumsum(steps) - steps[0] * rng.integers(0, 2)  # starts at 0 or beyond
    r = rng.normal(0, 1, (n, 3))
    L = np.linalg.cholesky(sigma0**2 * np.eye(n) + rw**2 * np.minimum.outer(d, d))
    W = RandomWalkWhitener(d, sigma0, rw)
    assert np.allclose(W(r), solve_triangular(L, r, lower=True), rtol=1e-9, atol=1e-9)
    assert np.allclose(W(r[:, 0]), solve_triangular(L, r[:, 0], lower=True), rtol=1e-9, atol=1e-9)


def test_random_walk_whitener_scales_to_a_long_flight():
    """3500 frames (1750 s at 2 Hz): no n x n matrix; a whitening takes well under a millisecond."""
    import time

    d = np.linspace(0.0, 1750.0, 3500)
    W = RandomWalkWhitener(d, 0.02, 0.01)
    rng = np.random.default_rng(0)
    # residuals drawn from the model itself: 2 cm white noise on a 1 cm/sqrt(m) random walk
    walk = np.cumsum(0.01 * np.sqrt(np.diff(d, prepend=0.0))[:, None] * rng.normal(0, 1, (3500, 3)), axis=0)
    r = 0.02 * rng.normal(0, 1, (3500, 3)) + walk
    W(r)
    t0 = time.perf_counter()
    for _ in range(20):
        w = W(r)
    assert (time.perf_counter() - t0) / 20 < 0.01
    assert abs(float(w.std()) - 1.0) < 0.05  # the model's residuals come out as unit white innovations
    lag1 = float(np.mean([np.corrcoef(w[:-1, c], w[1:, c])[0, 1] for c in range(3)]))
    assert abs(lag1) < 0.05 and float(np.abs(r).max()) > 0.3  # uncorrelated, though r wandered 30+ cm
    with pytest.raises(ValueError):
        RandomWalkWhitener(d[::-1], 0.02, 0.01)
