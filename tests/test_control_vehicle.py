"""Plant: Table 2 gains and time constants, tilt-driven translation, odometry helpers."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelreport.control import vehicle
from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import rpy_to_matrix

P = vehicle.VehicleParams()
TABLE2 = {  # command index -> (state index, k, tau), PAPER.md Table 2
    0: (vehicle.IROLL, 1.097, 0.144),
    1: (vehicle.IPITCH, 0.715, 0.088),
    2: (vehicle.IYAWRATE, 0.988, 0.172),
    3: (vehicle.IVZ, 0.756, 0.184),
}


@pytest.mark.parametrize("i_cmd", [0, 1, 2, 3])
def test_first_order_loops_match_table2(i_cmd):
    i_state, k, tau = TABLE2[i_cmd]
    u = 0.1
    cmd = np.zeros(4)
    cmd[i_cmd] = u
    s = vehicle.hover_state((0, 0, 5))
    s_tau = vehicle.step(s, cmd, tau, P)  # one time constant: 1 - 1/e of the final value
    assert s_tau[i_state] == pytest.approx(k * u * (1 - np.exp(-1)), rel=1e-6)
    s_end = vehicle.step(s, cmd, 12 * tau, P)  # DC gain
    assert s_end[i_state] == pytest.approx(k * u, rel=1e-5)


def test_tilt_accelerates_along_heading_rotated_by_yaw():
    # Pitch held at theta (nose down) with yaw 90 deg: acceleration g tan(theta) along world +y.
    theta = 0.1
    s = vehicle.hover_state((0, 0, 1), yaw=np.pi / 2)
    s[vehicle.IPITCH] = theta
    cmd = np.array([0.0, theta / P.k_pitch, 0.0, 0.0])  # holds pitch at theta
    params = vehicle.VehicleParams(drag_per_s=(0.0, 0.0, 0.0))
    dt = 0.5
    s1 = vehicle.step(s, cmd, dt, params)
    a = P.g_m_s2 * np.tan(theta)
    assert s1[vehicle.IVY] == pytest.approx(a * dt, rel=1e-6)
    assert s1[vehicle.IY] == pytest.approx(0.5 * a * dt**2, rel=1e-6)
    assert abs(s1[vehicle.IVX]) < 1e-9
    # Roll right-side-down (positive) accelerates towards -y in the heading frame (REP 103).
    s = vehicle.hover_state()
    s[vehicle.IROLL] = theta
    s1 = vehicle.step(s, np.array([theta / P.k_roll, 0, 0, 0]), dt, params)
    assert s1[vehicle.IVY] == pytest.approx(-a * dt, rel=1e-6)


def test_linear_drag_and_disturbance():
    s = vehicle.hover_state()
    s[vehicle.IVX] = 1.0
    s1 = vehicle.step(s, np.zeros(4), 2.0, P)
    assert s1[vehicle.IVX] == pytest.approx(np.exp(-0.01 * 2.0), rel=1e-9)
    s2 = vehicle.step(vehicle.hover_state(), np.zeros(4), 1.0, P, accel_disturbance=(0.5, 0.0, 0.0))
    assert s2[vehicle.IVX] == pytest.approx((0.5 / 0.01) * (1 - np.exp(-0.01)), rel=1e-9)


def test_integrate_many_equals_step():
    rng = np.random.default_rng(3)
    S = rng.normal(0, 0.2, (5, 10))
    C = rng.normal(0, 0.1, (5, 4))
    D = rng.normal(0, 0.3, (5, 3))
    out = vehicle.integrate_many(S, C, 0.02, P, D)
    for m in range(5):
        np.testing.assert_allclose(out[m], vehicle.step(S[m], C[m], 0.02, P, D[m]), rtol=0, atol=1e-14)


def test_step_samples_equals_repeated_step():
    s = vehicle.hover_state((1, 2, 3), yaw=0.3)
    cmd = np.array([0.05, -0.04, 0.3, 0.2])
    out = vehicle.step_samples(s, cmd, 0.005, 4, P, (0.1, 0.0, -0.1))
    ref = s
    for i in range(4):
        ref = vehicle.step(ref, cmd, 0.005, P, (0.1, 0.0, -0.1))
        np.testing.assert_array_equal(out[i], ref)


def test_body_velocity_and_rates():
    rng = np.random.default_rng(4)
    s = vehicle.hover_state()
    s[3:6] = rng.normal(size=3)
    s[6:10] = [0.1, -0.2, 2.0, 0.7]
    R = rpy_to_matrix(0.1, -0.2, 2.0)
    np.testing.assert_allclose(R @ vehicle.body_velocity(s), s[3:6], atol=1e-12)
    # Level attitude: body z rate is the yaw rate.
    lvl = vehicle.hover_state(yaw=1.0)
    lvl[vehicle.IYAWRATE] = 0.5
    np.testing.assert_allclose(vehicle.body_rates(lvl), [0, 0, 0.5], atol=1e-12)
    # Against the finite-difference skew of R^T dR/dt.
    cmd = np.array([0.2, 0.1, 0.3, 0.0])
    h = 1e-6
    s2 = vehicle.step(s, cmd, h, P)
    R2 = rpy_to_matrix(*s2[6:9])
    W = R.T @ (R2 - R) / h
    w_fd = np.array([W[2, 1], W[0, 2], W[1, 0]])
    np.testing.assert_allclose(vehicle.body_rates(s, cmd, P), w_fd, atol=1e-4)


def test_bad_input():
    with pytest.raises(BadInput):
        vehicle.step(vehicle.hover_state(), np.zeros(4), 0.0, P)
    with pytest.raises(BadInput):
        vehicle.VehicleParams(substep_s=0.01)
    with pytest.raises(BadInput):
        vehicle.VehicleParams(tau_roll_s=0.0)
