"""Numba kernels of the control package, each paired with a plain-numpy reference.

The references (``*_ref``) are deliberately written as straightforward loops/array expressions so a
hypothesis test (``tests/test_control_kernels.py``) can compare them with the compiled kernels.

Vehicle state layout (world frame ``map``/``odom``, ENU, REP 103), float64 (10,):
``[x, y, z, vx, vy, vz, roll, pitch, yaw, yaw_rate]``; command (4,):
``[roll_ref, pitch_ref, yaw_rate_ref, vz_ref]`` (rad, rad, rad/s, m/s).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# ----------------------------------------------------------------------------------------------------
# Plant: four identified first-order loops (PAPER.md Table 2) + tilt-driven translation.


@njit(cache=True)
def _deriv(s, cmd, k, tau, drag, g, dist, out):
    roll, pitch, yaw = s[6], s[7], s[8]
    # Heading-frame acceleration from tilt (positive pitch = nose down = +x forward, positive roll =
    # right side down = -y); hover thrust balancing gravity, so a = g*tan(angle).
    ax_h = g * math.tan(pitch)
    ay_h = -g * math.tan(roll)
    c, sn = math.cos(yaw), math.sin(yaw)
    out[0] = s[3]
    out[1] = s[4]
    out[2] = s[5]
    out[3] = c * ax_h - sn * ay_h - drag[0] * s[3] + dist[0]
    out[4] = sn * ax_h + c * ay_h - drag[1] * s[4] + dist[1]
    out[5] = (k[3] * cmd[3] - s[5]) / tau[3] - drag[2] * s[5] + dist[2]
    out[6] = (k[0] * cmd[0] - roll) / tau[0]
    out[7] = (k[1] * cmd[1] - pitch) / tau[1]
    out[8] = s[9]
    out[9] = (k[2] * cmd[2] - s[9]) / tau[2]


@njit(cache=True)
def vehicle_step_kernel(state, cmd, dt, n_sub, k, tau, drag, g, dist):
    """Integrate the plant over ``dt`` with ``n_sub`` classical RK4 substeps (command held, ZOH)."""
    h = dt / n_sub
    s = state.copy()
    k1 = np.empty(10)
    k2 = np.empty(10)
    k3 = np.empty(10)
    k4 = np.empty(10)
    tmp = np.empty(10)
    for _ in range(n_sub):
        _deriv(s, cmd, k, tau, drag, g, dist, k1)
        for i in range(10):
            tmp[i] = s[i] + 0.5 * h * k1[i]
        _deriv(tmp, cmd, k, tau, drag, g, dist, k2)
        for i in range(10):
            tmp[i] = s[i] + 0.5 * h * k2[i]
        _deriv(tmp, cmd, k, tau, drag, g, dist, k3)
        for i in range(10):
            tmp[i] = s[i] + h * k3[i]
        _deriv(tmp, cmd, k, tau, drag, g, dist, k4)
        for i in range(10):
            s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return s


@njit(cache=True)
def integrate_many_kernel(states, cmds, dt, n_sub, k, tau, drag, g, dists):
    """Batched :func:`vehicle_step_kernel`: (M, 10) states, (M, 4) commands, (M, 3) disturbances."""
    out = np.empty_like(states)
    for m in range(states.shape[0]):
        out[m] = vehicle_step_kernel(states[m], cmds[m], dt, n_sub, k, tau, drag, g, dists[m])
    return out


@njit(cache=True)
def integrate_trajectory_kernel(state, cmd, dt_out, n_out, n_sub, k, tau, drag, g, dist):
    """``n_out`` consecutive :func:`vehicle_step_kernel` steps of ``dt_out`` under one held command.

    Returns (n_out, 10): the state after each output step (e.g. the 200 Hz odometry samples of one
    50 Hz control tick), in one call instead of ``n_out``.
    """
    out = np.empty((n_out, 10))
    s = state.copy()
    for i in range(n_out):
        s = vehicle_step_kernel(s, cmd, dt_out, n_sub, k, tau, drag, g, dist)
        out[i] = s
    return out


def integrate_trajectory_ref(state, cmd, dt_out, n_out, n_sub, k, tau, drag, g, dist):
    """Numpy reference of :func:`integrate_trajectory_kernel`."""
    out = np.empty((n_out, 10))
    s = np.array(state, dtype=float)
    for i in range(n_out):
        s = vehicle_step_ref(s, cmd, dt_out, n_sub, k, tau, drag, g, dist)
        out[i] = s
    return out


def _deriv_ref(s, cmd, k, tau, drag, g, dist):
    roll, pitch, yaw = s[6], s[7], s[8]
    a_h = np.array([g * np.tan(pitch), -g * np.tan(roll)])
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    a_xy = R @ a_h - np.asarray(drag)[:2] * s[3:5] + np.asarray(dist)[:2]
    az = (k[3] * cmd[3] - s[5]) / tau[3] - drag[2] * s[5] + dist[2]
    att = (np.asarray(k)[:3] * np.asarray(cmd)[:3] - np.array([s[6], s[7], s[9]])) / np.asarray(tau)[:3]
    return np.array([s[3], s[4], s[5], a_xy[0], a_xy[1], az, att[0], att[1], s[9], att[2]])


def vehicle_step_ref(state, cmd, dt, n_sub, k, tau, drag, g, dist):
    """Numpy reference of :func:`vehicle_step_kernel`."""
    h = dt / n_sub
    s = np.array(state, dtype=float)
    for _ in range(n_sub):
        k1 = _deriv_ref(s, cmd, k, tau, drag, g, dist)
        k2 = _deriv_ref(s + 0.5 * h * k1, cmd, k, tau, drag, g, dist)
        k3 = _deriv_ref(s + 0.5 * h * k2, cmd, k, tau, drag, g, dist)
        k4 = _deriv_ref(s + h * k3, cmd, k, tau, drag, g, dist)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


# ----------------------------------------------------------------------------------------------------
# Steady-state Kalman disturbance observer: x = [p(3), v(3), d(3)] in the world frame.


@njit(cache=True)
def kf_step_kernel(xhat, F, G, K, a_known, z):
    """One predict + update of a steady-state KF with measurement ``z = [p, v]`` (H = [I6 0]).

    ``x_pred = F xhat + G a_known``; ``x = x_pred + K (z - H x_pred)``. Shapes: xhat (9,), F (9, 9),
    G (9, 3), K (9, 6), a_known (3,), z (6,). Returns the new (9,) estimate.
    """
    xp = np.empty(9)
    for i in range(9):
        acc = 0.0
        for j in range(9):
            acc += F[i, j] * xhat[j]
        for j in range(3):
            acc += G[i, j] * a_known[j]
        xp[i] = acc
    innov = np.empty(6)
    for i in range(6):
        innov[i] = z[i] - xp[i]
    out = np.empty(9)
    for i in range(9):
        acc = xp[i]
        for j in range(6):
            acc += K[i, j] * innov[j]
        out[i] = acc
    return out


def kf_step_ref(xhat, F, G, K, a_known, z):
    """Numpy reference of :func:`kf_step_kernel`."""
    xp = F @ xhat + G @ a_known
    return xp + K @ (z - xp[:6])


# ----------------------------------------------------------------------------------------------------
# MPC glue: steady-state targets and the OSQP vectors q, l, u (sparse formulation).


@njit(cache=True)
def mpc_vectors_kernel(x0, d, r, u_prev, Mr, Md, Qd, P, Rd, Rdelta, Bd, q, l, u):
    """Fill the OSQP linear cost ``q`` and the equality part of ``l``/``u`` in place.

    Decision vector ``z = [x_0 .. x_N (N+1)*8, u_0 .. u_{N-1} N*3]``; constraint rows start with
    ``x_0 = x0`` (8) and ``x_{k+1} - A x_k - B u_k = Bd d`` (N*8). Steady-state targets per node
    ``[x_ss; u_ss]_k = Mr r_k + Md d`` (rw ``steady_state_calculation.cpp``, pinv form).

    Shapes: x0 (8,), d (3,), r (N+1, 6) = [p_ref, v_ref] per node, u_prev (3,), Mr (11, 6), Md (11, 3),
    Qd (8,) stage state weights (diagonal), P (8, 8) terminal weight, Rd (3,), Rdelta (3,), Bd (8, 3),
    q (n,), l (m,), u (m,). Returns the (3,) steady-state input of node 0 (for the LQR backup).
    """
    n1 = r.shape[0]
    N = n1 - 1
    nx = 8
    nu = 3
    off_u = n1 * nx
    ss = np.empty(11)
    uss0 = np.empty(3)
    xssN = np.empty(8)
    for kk in range(n1):
        for i in range(11):
            acc = 0.0
            for j in range(6):
                acc += Mr[i, j] * r[kk, j]
            for j in range(3):
                acc += Md[i, j] * d[j]
            ss[i] = acc
        if kk < N:
            for i in range(nx):
                q[kk * nx + i] = -Qd[i] * ss[i]
            for i in range(nu):
                q[off_u + kk * nu + i] = -Rd[i] * ss[nx + i]
        else:
            for i in range(nx):
                xssN[i] = ss[i]
        if kk == 0:
            for i in range(nu):
                uss0[i] = ss[nx + i]
    for i in range(nx):
        acc = 0.0
        for j in range(nx):
            acc += P[i, j] * xssN[j]
        q[N * nx + i] = -acc
    for i in range(nu):
        q[off_u + i] -= Rdelta[i] * u_prev[i]
    for i in range(nx):
        l[i] = x0[i]
        u[i] = x0[i]
    bdd = np.empty(nx)
    for i in range(nx):
        acc = 0.0
        for j in range(3):
            acc += Bd[i, j] * d[j]
        bdd[i] = acc
    for kk in range(N):
        for i in range(nx):
            l[nx + kk * nx + i] = bdd[i]
            u[nx + kk * nx + i] = bdd[i]
    return uss0


def mpc_vectors_ref(x0, d, r, u_prev, Mr, Md, Qd, P, Rd, Rdelta, Bd, q, l, u):
    """Numpy reference of :func:`mpc_vectors_kernel` (same in-place contract)."""
    N = r.shape[0] - 1
    ss = r @ Mr.T + Md @ d  # (N+1, 11)
    xss, uss = ss[:, :8], ss[:, 8:]
    q[: N * 8] = (-(xss[:N] * Qd)).ravel()
    q[N * 8 : (N + 1) * 8] = -P @ xss[N]
    qu = -(uss[:N] * Rd)
    qu[0] -= Rdelta * u_prev
    q[(N + 1) * 8 :] = qu.ravel()
    beq = np.concatenate([x0, np.tile(Bd @ d, N)])
    l[: beq.size] = beq
    u[: beq.size] = beq
    return uss[0].copy()


@njit(cache=True)
def mpc_prepare_kernel(
    xhat,
    att_prev,
    u_prev,
    F,
    G,
    Kkf,
    z,
    roll,
    pitch,
    yaw,
    use_obs,
    dmax,
    g,
    a_vz,
    ref_p,
    ref_v,
    Mr,
    Md,
    Qd,
    P,
    Rd,
    Rdelta,
    Bd,
    v_bound,
    q,
    l,
    u,
    x0,
    d_h,
    aux,
):
    """Everything of one MPC tick before the QP solve, in one call (saves ~20 µs of numpy glue).

    1. Observer: ``a_known`` from the previous tick's attitude ``att_prev = (roll, pitch, yaw)`` and
       ``u_prev[2]`` (vz_ref), then :func:`kf_step_kernel` on ``z = [p, v]`` (world); the disturbance
       estimate is clamped to ``+-dmax``. ``xhat`` (9,) is updated in place. Without the observer
       (``use_obs`` False) ``xhat[:6] = z`` and d = 0.
    2. Rotation into the heading frame (by -yaw): ``x0 = [p_h, v_h, roll, pitch]`` and ``d_h``.
    3. References ``ref_p``/``ref_v`` ((1, 3) set-point or (N+1, 3) preview, world) rotated likewise,
       then :func:`mpc_vectors_kernel` fills q, l, u.
    4. ``att_prev`` := current attitude. ``aux = [u_ss0 (3), v0 outside the limits]``; ``v_bound`` (4,) =
       the box (3) and the octagon's facet limit (apothem; inf for boxes), normals at 22.5 + j 45 deg.
    """
    if use_obs:
        ax_h = g * math.tan(att_prev[1])
        ay_h = -g * math.tan(att_prev[0])
        cp, sp = math.cos(att_prev[2]), math.sin(att_prev[2])
        a_known = np.empty(3)
        a_known[0] = cp * ax_h - sp * ay_h
        a_known[1] = sp * ax_h + cp * ay_h
        a_known[2] = a_vz * u_prev[2]
        xn = kf_step_kernel(xhat, F, G, Kkf, a_known, z)
        for i in range(9):
            xhat[i] = xn[i]
        for i in range(3):
            if xhat[6 + i] > dmax[i]:
                xhat[6 + i] = dmax[i]
            elif xhat[6 + i] < -dmax[i]:
                xhat[6 + i] = -dmax[i]
    else:
        for i in range(6):
            xhat[i] = z[i]
        for i in range(3):
            xhat[6 + i] = 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    x0[0] = c * xhat[0] + s * xhat[1]
    x0[1] = -s * xhat[0] + c * xhat[1]
    x0[2] = xhat[2]
    x0[3] = c * xhat[3] + s * xhat[4]
    x0[4] = -s * xhat[3] + c * xhat[4]
    x0[5] = xhat[5]
    x0[6] = roll
    x0[7] = pitch
    d_h[0] = c * xhat[6] + s * xhat[7]
    d_h[1] = -s * xhat[6] + c * xhat[7]
    d_h[2] = xhat[8]
    n1 = (q.shape[0] + 3) // 11  # (N+1)*8 + N*3 = 11 N + 8  ->  N + 1 = (n + 3) / 11
    r = np.empty((n1, 6))
    for kk in range(n1):
        ip = kk if ref_p.shape[0] > 1 else 0
        iv = kk if ref_v.shape[0] > 1 else 0
        r[kk, 0] = c * ref_p[ip, 0] + s * ref_p[ip, 1]
        r[kk, 1] = -s * ref_p[ip, 0] + c * ref_p[ip, 1]
        r[kk, 2] = ref_p[ip, 2]
        r[kk, 3] = c * ref_v[iv, 0] + s * ref_v[iv, 1]
        r[kk, 4] = -s * ref_v[iv, 0] + c * ref_v[iv, 1]
        r[kk, 5] = ref_v[iv, 2]
    uss0 = mpc_vectors_kernel(x0, d_h, r, u_prev, Mr, Md, Qd, P, Rd, Rdelta, Bd, q, l, u)
    att_prev[0] = roll
    att_prev[1] = pitch
    att_prev[2] = yaw
    for i in range(3):
        aux[i] = uss0[i]
    excess = 0.0
    for i in range(3):
        if abs(x0[3 + i]) > v_bound[i]:
            excess = 1.0
    # Octagon facets (normals at 22.5 + j 45 deg, apothem v_bound[3]; inf for boxes).
    for j in range(4):
        ang = math.pi / 8.0 + j * math.pi / 4.0
        if abs(math.cos(ang) * x0[3] + math.sin(ang) * x0[4]) > v_bound[3]:
            excess = 1.0
    aux[3] = excess


def mpc_prepare_ref(
    xhat,
    att_prev,
    u_prev,
    F,
    G,
    Kkf,
    z,
    roll,
    pitch,
    yaw,
    use_obs,
    dmax,
    g,
    a_vz,
    ref_p,
    ref_v,
    Mr,
    Md,
    Qd,
    P,
    Rd,
    Rdelta,
    Bd,
    v_bound,
    q,
    l,
    u,
    x0,
    d_h,
    aux,
):
    """Numpy reference of :func:`mpc_prepare_kernel` (same in-place contract)."""
    if use_obs:
        a_h = np.array([g * np.tan(att_prev[1]), -g * np.tan(att_prev[0])])
        Rz = np.array([[np.cos(att_prev[2]), -np.sin(att_prev[2])], [np.sin(att_prev[2]), np.cos(att_prev[2])]])
        a_known = np.r_[Rz @ a_h, a_vz * u_prev[2]]
        xhat[:] = kf_step_ref(xhat, F, G, Kkf, a_known, z)
        xhat[6:9] = np.clip(xhat[6:9], -dmax, dmax)
    else:
        xhat[:6] = z
        xhat[6:9] = 0.0
    Rt = np.array([[np.cos(yaw), np.sin(yaw), 0], [-np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
    x0[:] = np.r_[Rt @ xhat[:3], Rt @ xhat[3:6], roll, pitch]
    d_h[:] = Rt @ xhat[6:9]
    n1 = (q.shape[0] + 3) // 11
    rp = np.broadcast_to(ref_p, (n1, 3)) @ Rt.T
    rv = np.broadcast_to(ref_v, (n1, 3)) @ Rt.T
    uss0 = mpc_vectors_ref(x0, d_h, np.hstack([rp, rv]), u_prev, Mr, Md, Qd, P, Rd, Rdelta, Bd, q, l, u)
    att_prev[:] = (roll, pitch, yaw)
    aux[:3] = uss0
    ang = np.pi / 8 + np.arange(4) * np.pi / 4
    facets = np.abs(np.cos(ang) * x0[3] + np.sin(ang) * x0[4])
    aux[3] = float(np.any(np.abs(x0[3:6]) > v_bound[:3]) or np.any(facets > v_bound[3]))


@njit(cache=True)
def mpc_finish_kernel(sol, off, fin, x0, dz, octagon, dpsi, yaw_rate, u_prev, cmd):
    """After the QP: project the applied input onto its node-0 constraints, map it to the body.

    ``u = sol[off:off+3]`` (frame ``[roll_ref, pitch_ref, vz_ref]``) is clipped to the input boxes
    ``fin[0:3]``; ``vz_ref`` to the vz-loop band ``k u in vz0 fin[3] - dz tau +- fin[4]`` (``fin[4]`` =
    a_max tau, ``fin[5]`` = k_vz, ``fin[9]`` = tau_vz, ``dz`` the z disturbance: the total acceleration
    is bounded); with ``octagon`` the tilt acceleration ``(g k_p u_p, -g k_r u_r)`` (``fin[6]`` = g k_r,
    ``fin[7]`` = g k_p) is scaled into the octagon of apothem ``fin[8]``. An ADMM iterate cut at
    max_iter can violate these by a few percent (measured 1.085 m/s^2 on a z step).
    ``u_prev`` := the projected frame input. The tilt acceleration is then rotated by ``-dpsi`` into
    the body frame and divided by each axis' own gain (steady state exact although k_roll != k_pitch),
    clipped again. ``cmd`` (4,) := ``[roll_ref, pitch_ref, yaw_rate, vz_ref]`` (body).
    """
    u_r = min(max(sol[off], -fin[0]), fin[0])
    u_p = min(max(sol[off + 1], -fin[1]), fin[1])
    vz0 = x0[5] * fin[3] - dz * fin[9]
    u_z = min(max(sol[off + 2], -fin[2], (vz0 - fin[4]) / fin[5]), fin[2], (vz0 + fin[4]) / fin[5])
    if octagon:
        ax_h = fin[7] * u_p
        ay_h = -fin[6] * u_r
        worst = 0.0
        for j in range(4):
            ang = math.pi / 8.0 + j * math.pi / 4.0
            worst = max(worst, abs(math.cos(ang) * ax_h + math.sin(ang) * ay_h) / fin[8])
        if worst > 1.0:
            u_r /= worst
            u_p /= worst
    u_prev[0] = u_r
    u_prev[1] = u_p
    u_prev[2] = u_z
    c_r, c_p = u_r, u_p
    if dpsi != 0.0:
        cd, sd = math.cos(dpsi), math.sin(dpsi)
        ax_h = fin[7] * u_p
        ay_h = -fin[6] * u_r
        c_p = min(max((cd * ax_h + sd * ay_h) / fin[7], -fin[1]), fin[1])
        c_r = min(max(-(-sd * ax_h + cd * ay_h) / fin[6], -fin[0]), fin[0])
    cmd[0] = c_r
    cmd[1] = c_p
    cmd[2] = yaw_rate
    cmd[3] = u_z


def mpc_finish_ref(sol, off, fin, x0, dz, octagon, dpsi, yaw_rate, u_prev, cmd):
    """Numpy reference of :func:`mpc_finish_kernel` (same in-place contract)."""
    u = np.clip(np.asarray(sol[off : off + 3], dtype=float), -fin[:3], fin[:3])
    vz0 = x0[5] * fin[3] - dz * fin[9]
    u[2] = np.clip(u[2], max(-fin[2], (vz0 - fin[4]) / fin[5]), min(fin[2], (vz0 + fin[4]) / fin[5]))
    a = np.array([fin[7] * u[1], -fin[6] * u[0]])
    if octagon:
        ang = np.pi / 8 + np.arange(4) * np.pi / 4
        worst = np.max(np.abs(np.cos(ang) * a[0] + np.sin(ang) * a[1])) / fin[8]
        if worst > 1.0:
            u[:2] /= worst
            a /= worst
    u_prev[:] = u
    R = np.array([[np.cos(dpsi), np.sin(dpsi)], [-np.sin(dpsi), np.cos(dpsi)]])
    a_b = R @ a
    body = u[:2].copy() if dpsi == 0.0 else np.array([-a_b[1] / fin[6], a_b[0] / fin[7]])
    if dpsi != 0.0:
        body = np.clip(body, -fin[:2], fin[:2])
    cmd[:] = (body[0], body[1], yaw_rate, u[2])
