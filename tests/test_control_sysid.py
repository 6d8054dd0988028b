"""System identification: schedules, first-order fits, end-to-end recovery of Table 2."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelreport.control import sysid, vehicle
from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import rpy_to_quat_xyzw

P = vehicle.VehicleParams()
TABLE2 = {
    "roll": (1.097, 0.144),
    "pitch": (0.715, 0.088),
    "yaw_rate": (0.988, 0.172),
    "vertical_velocity": (0.756, 0.184),
}


@pytest.mark.parametrize("axis", sysid.AXES)
def test_schedule_excites_one_axis_and_returns_to_rest(axis):
    t, cmd = sysid.excitation_schedule(axis, rate_hz=50.0)
    i = sysid.AXIS_INDEX[axis]
    assert cmd.shape == (t.size, 4)
    assert np.count_nonzero(cmd[:, [j for j in range(4) if j != i]]) == 0
    assert np.ptp(cmd[:, i]) > 0
    # As a double integrator input the pattern ends at rest where it started.
    dt = 1 / 50.0
    v = np.cumsum(cmd[:, i]) * dt
    x = np.cumsum(v) * dt
    assert abs(v[-1]) < 1e-9 and abs(x[-1]) < 1e-9
    with pytest.raises(BadInput):
        sysid.excitation_schedule("thrust")


def test_fit_first_order_with_noise_and_initial_value():
    rng = np.random.default_rng(11)
    dt = 0.01
    t = np.arange(1500) * dt
    u = np.where((t % 3.0) < 1.5, 0.2, -0.1)
    k, tau, y0 = 0.8, 0.25, 0.3
    y = sysid._simulate_first_order(u, k, tau, y0, dt)
    y_noisy = y + rng.normal(0, 0.01, y.size)
    k_f, tau_f, rmse = sysid.fit_first_order(t, u, y_noisy)
    assert k_f == pytest.approx(k, rel=0.01)
    assert tau_f == pytest.approx(tau, rel=0.03)
    assert rmse == pytest.approx(0.01, rel=0.2)
    with pytest.raises(BadInput):
        sysid.fit_first_order(t, np.zeros_like(t), y)


def test_identification_flight_recovers_table2():
    """Simulated identification flight on our plant, odometry at 100 Hz with sensor-like noise."""
    rng = np.random.default_rng(5)
    t_cmd, cmd, labels = sysid.identification_schedule(rate_hz=50.0)
    odo_hz, n_sub = 100, 2
    s = vehicle.hover_state((0.0, 0.0, 2.0))
    M = t_cmd.size * n_sub
    T = np.empty(M)
    Q = np.empty((M, 4))
    VB = np.empty((M, 3))
    WB = np.empty((M, 3))
    C = np.empty((M, 4))
    L = np.empty(M, dtype=int)
    j = 0
    for i in range(t_cmd.size):
        for k in range(n_sub):
            T[j] = t_cmd[i] + k / odo_hz
            rpy = s[6:9] + rng.normal(0.0, 0.005, 3)  # ~0.3 deg attitude noise
            Q[j] = rpy_to_quat_xyzw(*rpy)
            VB[j] = vehicle.body_velocity(s) + rng.normal(0.0, 0.02, 3)
            WB[j] = vehicle.body_rates(s, cmd[i], P) + rng.normal(0.0, 0.01, 3)
            C[j], L[j] = cmd[i], labels[i]
            s = vehicle.step(s, cmd[i], 1.0 / odo_hz, P)
            j += 1
    resp = sysid.responses_from_odometry(Q, VB, WB)
    for split in (sysid.split_identification_log(T, C, L, resp), sysid.split_by_command(T, C, resp)):
        fits = sysid.fit_all(split)
        assert set(fits) == set(sysid.AXES)
        for axis, (k, tau) in fits.items():
            k_true, tau_true = TABLE2[axis]
            assert k == pytest.approx(k_true, rel=0.05), axis
            assert tau == pytest.approx(tau_true, rel=0.05), axis
    # The open-loop flight stays near its start (the schedule is drift-free up to lag effects).
    assert np.linalg.norm(s[:3] - [0.0, 0.0, 2.0]) < 1.0


def test_command_schedule_plays_the_identification_flight():
    f = sysid.command_schedule(rate_hz=50.0, t0_s=2.0)
    t_s, cmds, _ = sysid.identification_schedule(rate_hz=50.0)
    assert f(1.9) is None and f(2.0 + f.duration_s + 0.01) is None
    np.testing.assert_array_equal(f(2.0 + t_s[100] + 0.001), cmds[100])
