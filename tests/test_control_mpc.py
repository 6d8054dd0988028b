"""Linear MPC: model, unconstrained optimum, step response, limits, disturbance rejection."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg as sla

from tunnelreport.control import closed_loop as cl
from tunnelreport.control.mpc import LinearMPC, MPCParams, build_model, load_mpc_params
from tunnelreport.control.vehicle import IPITCH, IROLL, IYAWRATE, VehicleParams, hover_state
from tunnelreport.errors import BadInput, ConfigError

VP = VehicleParams()
# Constraints far away, tight solver: the QP must return the unconstrained optimum.
LOOSE = MPCParams(
    v_max_m_s=100.0,
    a_max_m_s2=100.0,
    roll_max_rad=10.0,
    pitch_max_rad=10.0,
    eps=1e-9,
    max_iter=200000,
    check_termination=1,
    use_observer=False,
    constraint_shape="box",
)


def test_model_is_exact_zoh_and_targets_are_the_set_point():
    m = build_model(MPCParams(), VP)
    M = np.zeros((11, 11))
    M[:8, :8], M[:8, 8:] = m.Ac, m.Bc
    E = sla.expm(M * 0.1)
    np.testing.assert_allclose(m.A, E[:8, :8], atol=1e-12)
    np.testing.assert_allclose(m.B, E[:8, 8:], atol=1e-12)
    # DC gain of the vz loop: vz = k_vz * vz_ref.
    assert np.linalg.solve(np.eye(1) - m.A[5:6, 5:6], m.B[5:6, 2:3])[0, 0] == pytest.approx(VP.k_vz, rel=1e-9)
    # A hover set-point is an exact steady state: x_ss = [p_ref, 0...], u_ss = 0.
    ss = m.Mr @ np.r_[1.0, -2.0, 3.0, 0, 0, 0]
    np.testing.assert_allclose(ss, [1, -2, 3, 0, 0, 0, 0, 0, 0, 0, 0], atol=1e-9)
    # A constant disturbance is cancelled by a tilt: g * pitch_ss = -d_x.
    ss = m.Md @ np.array([0.5, 0.0, 0.0])
    assert VP.g_m_s2 * ss[7] == pytest.approx(-0.5, rel=1e-6)


def _condensed_optimum(mp: MPCParams, x0, xss, uss, u_prev):
    """Unconstrained optimum of the rw cost by explicit condensing (independent of build_qp)."""
    m = build_model(mp, VP)
    N, nx, nu = mp.horizon_steps, 8, 3
    # x_k = Phi_k x0 + sum_j Gam_kj u_j
    Phi = [np.linalg.matrix_power(m.A, k) for k in range(N + 1)]
    Gam = np.zeros((N + 1, nx, N * nu))
    for k in range(1, N + 1):
        for j in range(k):
            Gam[k, :, j * nu : (j + 1) * nu] = Phi[k - 1 - j] @ m.B
    H = np.zeros((N * nu, N * nu))
    f = np.zeros(N * nu)
    for k in range(N + 1):
        W = m.P if k == N else m.Q
        e0 = Phi[k] @ x0 - xss
        H += Gam[k].T @ W @ Gam[k]
        f += Gam[k].T @ W @ e0
    for k in range(N):
        S = np.zeros((nu, N * nu))
        S[:, k * nu : (k + 1) * nu] = np.eye(nu)
        H += S.T @ m.R @ S
        f -= S.T @ m.R @ uss
        D = S.copy()
        if k > 0:
            D[:, (k - 1) * nu : k * nu] = -np.eye(nu)
            H += D.T @ m.Rdelta @ D
        else:
            H += S.T @ m.Rdelta @ S
            f -= S.T @ m.Rdelta @ u_prev
    U = np.linalg.solve(H, -f)
    return U[:nu], m


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_unconstrained_qp_equals_condensed_optimum(yaw):
    mpc = LinearMPC(LOOSE, VP)
    s = hover_state((0.0, 0.0, 1.0), yaw=yaw)
    mpc.reset(s)
    ref = np.array([0.3, -0.2, 1.1])
    cmd = mpc.step(s[:3], s[3:6], 0.0, 0.0, yaw, ref, None, yaw)
    c, sn = np.cos(yaw), np.sin(yaw)
    ref_h = np.array([c * ref[0] + sn * ref[1], -sn * ref[0] + c * ref[1], ref[2]])
    x0 = np.r_[c * s[0] + sn * s[1], -sn * s[0] + c * s[1], s[2], 0, 0, 0, 0, 0]
    u0, _ = _condensed_optimum(LOOSE, x0, np.r_[ref_h, np.zeros(5)], np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(cmd[[0, 1, 3]], u0, atol=1e-6)
    assert mpc.stats.n_fallbacks == 0


def test_unconstrained_qp_without_rate_penalty_equals_lqr():
    # DARE terminal cost: the finite-horizon optimum is the infinite-horizon LQR when R_delta = 0.
    mp = dataclasses.replace(LOOSE, r_delta=(0.0, 0.0, 0.0))
    mpc = LinearMPC(mp, VP)
    s = hover_state((0.1, -0.05, 1.0))
    s[3:6] = [0.05, 0.02, -0.03]
    s[IROLL], s[IPITCH] = 0.01, -0.02
    mpc.reset(s)
    ref = np.array([0.2, 0.1, 1.2])
    cmd = mpc.step(s[:3], s[3:6], s[IROLL], s[IPITCH], 0.0, ref)
    x = np.r_[s[:6], s[IROLL], s[IPITCH]]
    u_lqr = mpc.model.K_lqr @ (np.r_[ref, np.zeros(5)] - x)
    np.testing.assert_allclose(cmd[[0, 1, 3]], u_lqr, atol=1e-6)


def _note_run(mp: MPCParams, hold_s: float) -> tuple[cl.ClosedLoopLog, LinearMPC]:
    mpc = LinearMPC(mp, VP)
    ref = cl.waypoint_reference(cl.NOTE_WAYPOINTS, cl.NOTE_YAWS, hold_s)
    return cl.simulate(mpc, hover_state((0, 0, 1)), hold_s * 5, ref), mpc


@pytest.fixture(scope="module")
def run_2():
    return _note_run(MPCParams(v_max_m_s=2.0), 10.0)


@pytest.fixture(scope="module")
def run_05():
    return _note_run(MPCParams(v_max_m_s=0.5), 25.0)


def test_step_response_6m(run_2):
    log, mpc = run_2
    sl = (log.t >= 10.0) & (log.t < 20.0 - 1e-9)  # leg (0,0,1) -> (6,0,1)
    m = cl.step_metrics(log.t[sl] - 10.0, log.state[sl, 0], 0.0, 6.0)
    assert m["overshoot_pct"] <= 0.5  # note: 0 %
    assert m["settle_s"] <= 5.0  # into max(5 cm, 2 %)
    assert abs(m["final_error"]) < 0.01
    # The z step (2 m) and the leg flown at yaw 90 deg behave alike.
    sl = (log.t >= 30.0) & (log.t < 40.0 - 1e-9)
    mz = cl.step_metrics(log.t[sl] - 30.0, log.state[sl, 2], 1.0, 3.0)
    assert mz["overshoot_pct"] <= 0.5 and mz["settle_s"] <= 5.0
    sl = (log.t >= 20.0) & (log.t < 30.0 - 1e-9)
    my = cl.step_metrics(log.t[sl] - 20.0, log.state[sl, 1], 0.0, 6.0)
    assert my["overshoot_pct"] <= 0.5 and my["settle_s"] <= 5.1
    assert mpc.stats.n_fallbacks == 0


def _check_limits(log: cl.ClosedLoopLog, mp: MPCParams) -> None:
    S = log.state
    speed = np.linalg.norm(S[:, 3:5], axis=1)
    assert speed.max() <= 1.03 * mp.v_max_m_s
    assert np.abs(S[:, 5]).max() <= 1.03 * mp.v_max_m_s
    assert np.linalg.norm(log.accel[:, :2], axis=1).max() <= 1.05 * mp.a_max_m_s2
    assert np.abs(log.accel[:, 2]).max() <= 1.05 * mp.a_max_m_s2
    assert np.abs(log.cmd[:, 2]).max() <= mp.yaw_rate_max_rad_s + 1e-12
    assert np.abs(S[:, IYAWRATE]).max() <= 1.01 * mp.yaw_rate_max_rad_s
    assert np.abs(S[:, IROLL]).max() <= mp.roll_max_rad and np.abs(S[:, IPITCH]).max() <= mp.pitch_max_rad
    # It did move at the limit (the check is not vacuous).
    assert speed.max() >= 0.95 * mp.v_max_m_s


def test_limits_hold_over_whole_run_2(run_2):
    _check_limits(run_2[0], run_2[1].params)
    assert run_2[1].stats.n_fallbacks == 0


def test_limits_hold_over_whole_run_tunnel_05(run_05):
    log, mpc = run_05
    _check_limits(log, mpc.params)
    assert mpc.stats.n_fallbacks == 0
    sl = (log.t >= 25.0) & (log.t < 50.0 - 1e-9)
    m = cl.step_metrics(log.t[sl] - 25.0, log.state[sl, 0], 0.0, 6.0)
    assert m["overshoot_pct"] <= 0.5 and m["settle_s"] <= 13.0  # note: 12.4 s


def test_box_limits_per_axis_without_yaw():
    mp = MPCParams(v_max_m_s=0.5, constraint_shape="box")
    mpc = LinearMPC(mp, VP)
    wp = np.array([[0, 0, 1], [3, 0, 1], [3, 3, 2]], dtype=float)
    log = cl.simulate(mpc, hover_state((0, 0, 1)), 30.0, cl.waypoint_reference(wp, np.zeros(3), 10.0))
    v = log.state[:, 3:6]
    assert np.abs(v).max() <= 1.03 * 0.5 and np.abs(v).max() >= 0.49
    assert np.abs(log.accel).max() <= 1.05


@pytest.mark.parametrize("use_observer", [True, False])
def test_disturbance_rejection(use_observer):
    mp = MPCParams(use_observer=use_observer)
    mpc = LinearMPC(mp, VP)
    d = np.array([0.5, -0.3, 0.0])
    p_ref = np.array([1.0, 2.0, 1.5])
    log = cl.simulate(
        mpc,
        hover_state(p_ref),
        20.0,
        lambda t: (p_ref, 0.0),
        VP,
        disturbance=lambda t: d if t >= 2.0 else np.zeros(3),
        pos_noise_m=0.005,
        vel_noise_m_s=0.005,
        seed=7,
    )
    tail = log.t >= 15.0
    offset = np.linalg.norm(log.state[tail, :2].mean(axis=0) - p_ref[:2])
    peak = np.linalg.norm(log.state[:, :2] - p_ref[:2], axis=1).max()
    if use_observer:
        assert offset < 0.01  # note: 1.6 mm
        assert peak < 0.15
        np.testing.assert_allclose(log.disturbance_est[tail].mean(axis=0)[:2], d[:2], atol=0.03)
    else:
        assert offset > 0.05  # note: a permanent 15 cm offset


def test_preview_reference_and_rate_100hz():
    mp = MPCParams(rate_hz=100.0)
    mpc = LinearMPC(mp, VP)
    N = mp.horizon_steps

    # A shaped (feasible) ramp at 1 m/s along x, previewed over the horizon.
    def ref(t):
        tk = t + np.arange(N + 1) * mp.prediction_dt_s
        x = np.clip(tk - 1.0, 0.0, 4.0)
        v = ((tk > 1.0) & (tk < 5.0)).astype(float)
        z = np.zeros(N + 1)
        return np.c_[x, z, z + 1.0], 0.0, np.c_[v, z, z]

    log = cl.simulate(mpc, hover_state((0, 0, 1)), 10.0, ref)
    err = np.abs(log.state[:, 0] - log.ref_p[:, 0])
    # Measured 0.13 m peak (the ramp starts with an infinite acceleration) and 2.8 cm RMS.
    assert err.max() < 0.2 and np.sqrt(np.mean(err**2)) < 0.04
    assert abs(log.state[-1, 0] - 4.0) < 0.01
    with pytest.raises(BadInput):
        mpc.step(np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0, np.zeros((5, 3)))


def test_params_preset_and_validation():
    assert load_mpc_params("mpc") == MPCParams()
    with pytest.raises(ConfigError):
        load_mpc_params("no-such-preset")
    with pytest.raises(BadInput):
        MPCParams(constraint_shape="circle")  # type: ignore[arg-type]
    with pytest.raises(BadInput):
        MPCParams(v_max_m_s=0.0)


@pytest.mark.parametrize("gain_factor", [0.8, 1.2])
def test_robust_to_20pct_gain_mismatch(gain_factor):
    """Plant gains +-20 % off the model (note 3: robustness sweeps). +20 % once ran away in z."""
    pp = dataclasses.replace(
        VP,
        k_roll=VP.k_roll * gain_factor,
        k_pitch=VP.k_pitch * gain_factor,
        k_vz=VP.k_vz * gain_factor,
        k_yaw_rate=VP.k_yaw_rate * gain_factor,
    )
    mpc = LinearMPC(MPCParams(), VP)
    log = cl.simulate(
        mpc, hover_state((0, 0, 1)), 50.0, cl.waypoint_reference(cl.NOTE_WAYPOINTS, cl.NOTE_YAWS, 10.0), plant_params=pp
    )
    assert mpc.stats.n_fallbacks == 0
    assert np.linalg.norm(log.state[-1, :3] - cl.NOTE_WAYPOINTS[-1]) < 0.01
    sl = (log.t >= 10.0) & (log.t < 20.0 - 1e-9)
    m = cl.step_metrics(log.t[sl] - 10.0, log.state[sl, 0], 0.0, 6.0)
    assert m["overshoot_pct"] <= 8.0 and m["settle_s"] <= 7.5  # measured 5.6 % / 6.8 s at 0.8
    assert np.linalg.norm(log.state[:, 3:5], axis=1).max() <= 1.03 * 2.0
    assert np.abs(log.state[:, 5]).max() <= 1.03 * 2.0


def test_lqr_backup_when_infeasible():
    mpc = LinearMPC(MPCParams(use_observer=False), VP)
    s = hover_state((0.0, 0.0, 1.0))
    mpc.reset(s)
    mpc._solve = lambda: (3, 0, np.zeros(mpc.qp["n"]))  # OSQP_PRIMAL_INFEASIBLE
    ref = np.array([0.02, -0.01, 1.01])  # small: the LQR law stays inside the input bounds
    cmd = mpc.step(s[:3], s[3:6], 0.0, 0.0, 0.0, ref)
    x0 = np.r_[s[:6], 0.0, 0.0]
    u = mpc.model.K_lqr @ (np.r_[ref, np.zeros(5)] - x0)
    np.testing.assert_allclose(cmd[[0, 1, 3]], u, atol=1e-9)
    assert mpc.stats.n_fallbacks == 1


def test_deterministic():
    """Same inputs, same commands bit for bit (adaptive rho is iteration-based, not time-based)."""
    runs = []
    for _ in range(2):
        mpc = LinearMPC(MPCParams(), VP)
        ref = cl.waypoint_reference(cl.NOTE_WAYPOINTS, cl.NOTE_YAWS, 3.0)
        runs.append(cl.simulate(mpc, hover_state((0, 0, 1)), 8.0, ref, pos_noise_m=0.005, seed=3).cmd)
    np.testing.assert_array_equal(runs[0], runs[1])
