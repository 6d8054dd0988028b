"""Linear MPC after ethz-asl/mav_control_rw (``mav_linear_mpc``), solved with OSQP.

Design (shared/notes/mpc.md section 2, "the prototype"), with the deviations marked *:

- Prediction model, 8 states ``x = [p(3), v(3), roll, pitch]``, 3 inputs
  ``u = [roll_ref, pitch_ref, vz_ref]``, a disturbance ``d(3)`` entering as an acceleration::

      p' = v
      vx' = -c_x vx + g pitch + d_x          vy' = -c_y vy - g roll + d_y
      vz' = (-vz + k_z vz_ref)/tau_z - c_z vz + d_z
      roll' = (-roll + k_roll roll_ref)/tau_roll   pitch' likewise   (PAPER.md Table 2)

  expressed in a yaw-rotated frame. The note used the current heading (body tilts map 1:1; rw's
  world frame is not exact because k_roll != k_pitch). *Default here: the frame of the reference
  heading* (``MPCParams.frame``), which stays fixed during a yaw turn; body tilts are rotated into
  it and the output rotated back with each axis' own gain. In the current-heading frame a turn
  rotates the frame under the moving vehicle and the speed limit was overrun by 6 % at 0.5 m/s.
- Exact ZOH (augmented expm) at ``prediction_dt_s`` = 0.1 s, ``horizon_steps`` N = 20 moves (2 s).
- Cost as rw's CVXGEN problem: stage ``Q``/``R`` around per-node steady-state targets (pinv, rw
  ``steady_state_calculation.cpp``), input-rate term ``R_delta`` including ``u_0 - u_prev``, DARE
  terminal cost.
- Sparse OSQP problem, variables ``z = [x_0..x_N, u_0..u_{N-1}]`` (n = 228), warm started; per step
  only ``q``, ``l``, ``u`` change (glue in numba: ``kernels.mpc_prepare_kernel`` /
  ``mpc_finish_kernel``). Constraints per node: input boxes (which bound the steady-state tilt
  acceleration by ``a_max``), velocity boxes (k = 1..N), a mixed row bounding the vz-loop
  acceleration *including the disturbance estimate*, and (*default*) an inscribed octagon, vertices
  on the axes, on the horizontal velocity and tilt acceleration, so the norms are limited.
- *Velocity-envelope relaxation* when the current velocity is already outside (see
  ``LinearMPC._relax_velocity_bounds``) so the QP stays feasible without ratcheting the speed up,
  and *projection of the applied input* onto its node-0 constraints after the solve.
- Yaw is outside the QP: ``yaw_rate = clip(K_yaw wrap(psi_ref - psi) + psi_dot_ref, +-yaw_rate_max)``;
  *the tilt command is rotated by the yaw turned during the attitude lag* (``yaw_lead_s``).
- Offset-free tracking through a steady-state Kalman disturbance observer over ``[p, v, d]`` in the
  world frame (rw ``KF_disturbance_observer`` noise values), with the measured attitude driving it.
- The rw LQR backup (``u_ss + K (x_ss - x)``) is used when OSQP reports the problem infeasible
  (rw never actually falls back, see the note section 1.5); a max-iteration iterate is used as is.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

from tunnelreport.control import kernels
from tunnelreport.control.vehicle import VehicleParams
from tunnelreport.errors import BadInput

NX, NU, ND = 8, 3, 3
_OCT = math.cos(math.pi / 8.0)  # apothem/radius of the inscribed octagon (norm limit variant)
_INF = 1e30  # OSQP_INFTY
_REFREEZE_M_S = 0.02  # hysteresis of the velocity-envelope relaxation (see _relax_velocity_bounds)
# Facet normals of the vertex-on-axis octagon (22.5 + k 45 deg), see build_qp.
OCT_NORMALS = tuple(
    (math.cos(math.pi / 8 + j * math.pi / 4), math.sin(math.pi / 8 + j * math.pi / 4)) for j in range(4)
)


@dataclass(frozen=True)
class MPCParams:
    """Parameters of :class:`LinearMPC`. Defaults: the note's prototype (rw yaml weights, Table 3 limits).

    Attributes
    ----------
    rate_hz: controller rate (Hz), 50..100; rw runs at 100 Hz, 50 Hz tracks the same (note 2.5).
    prediction_dt_s, horizon_steps: rw ``prediction_sampling_time`` 0.1 s and 20 nodes (2 s).
    q_pos, q_vel, q_att, r, r_delta: rw ``linear_mpc_firefly.yaml`` weights. ``r[2]``/``r_delta[2]``
        were rw's thrust weights; here they weigh ``vz_ref`` (m/s). Kept: the z step is overshoot-free
        with them (tests), so no retune was needed.
    v_max_m_s, a_max_m_s2, yaw_rate_max_rad_s: Table 3 (2 m/s, 1 m/s^2, 1.6 rad/s); the real-tunnel
        test uses v_max 0.5 m/s (PAPER.md section 4). ``vz_max_m_s`` None = ``v_max_m_s``.
    roll_max_rad, pitch_max_rad: rw ``roll_max``/``pitch_max`` = 25 deg; a_max is tighter here.
    K_yaw: rw yaml yaw gain 1.8.
    frame: prediction frame of the QP. "heading" (the note's prototype): the current heading, so the
        body tilts map 1:1 onto the model, but during a yaw turn the frame rotates under the moving
        vehicle, the plan's tilt lands rotated and the constraint polygon turns (speed overrun at
        v_max 0.5: 6 %). "reference" (default): the frame of the reference heading, fixed during a
        turn; body tilts are rotated into it (rw's phi_I/theta_I) and the output back with each
        axis' gain, so only the roll/pitch time-constant difference is unmodelled while turning.
        Identical to "heading" once the heading has converged.
    yaw_lead_s: the roll/pitch command is rotated by ``yaw_rate_cmd * yaw_lead_s`` so the tilt lands
        where planned although the body yaws during the attitude lag; default = the mean of the roll
        and pitch time constants (Table 2: (0.144 + 0.088) / 2). 0 disables it.
    constraint_shape: "octagon" (default: inscribed octagon, vertices on the heading axes, on the
        horizontal velocity and steady-state acceleration; limits the norms, 8 more rows per node) or
        "box" (per heading-frame axis, the note's first variant: norms reach sqrt(2) x the limit, and
        yaw turns while cruising rotate corner velocities out of the box -- measured 0.67 m/s on an
        axis at v_max 0.5; use it only without simultaneous yaw).
    use_observer: offset-free tracking with the KF disturbance estimate; False sets d = 0.
    kf_*: rw ``disturbance_observer_firefly.yaml`` per-step process/measurement noise (variances).
    disturbance_max_m_s2: rw KF force limits (m/s^2), clamp of the estimate.
    eps, check_termination, adaptive_rho_interval: OSQP settings from the note's sweep.
    max_iter: 100, not the note's 50: iterates cut at 50 during yaw turns at the speed limit overran
        v_max 0.5 by 5.4 % (2.4 % at 100); the mean (9.3 iterations) is unchanged.
    osqp_scaling, osqp_alpha: OSQP Ruiz scaling iterations and relaxation. Not in the note: on the
        planner-like flight of ``benchmarks/mpc_speed.py`` (new 1-4 m goal every 5 s) OSQP's defaults
        (10, 1.6) needed 20.4 iterations per solve on average (38 capped per 5000); (0, 1.2) needs
        11.8 (2 capped), with the same tracking and limits.
    """

    rate_hz: float = 50.0
    prediction_dt_s: float = 0.1
    horizon_steps: int = 20
    q_pos: tuple[float, float, float] = (40.0, 40.0, 60.0)
    q_vel: tuple[float, float, float] = (20.0, 20.0, 25.0)
    q_att: tuple[float, float] = (20.0, 20.0)
    r: tuple[float, float, float] = (35.0, 35.0, 2.0)
    r_delta: tuple[float, float, float] = (0.3, 0.3, 0.0025)
    v_max_m_s: float = 2.0
    vz_max_m_s: float | None = None
    a_max_m_s2: float = 1.0
    yaw_rate_max_rad_s: float = 1.6
    roll_max_rad: float = 0.4363323129985824  # deg(25)
    pitch_max_rad: float = 0.4363323129985824
    K_yaw: float = 1.8
    yaw_lead_s: float = 0.116
    frame: Literal["reference", "heading"] = "reference"
    constraint_shape: Literal["box", "octagon"] = "octagon"
    use_observer: bool = True
    kf_q_pos: float = 0.01
    kf_q_vel: float = 0.025
    kf_q_dist: float = 0.1
    kf_r_pos: float = 0.001
    kf_r_vel: float = 0.0012
    disturbance_max_m_s2: tuple[float, float, float] = (5.0, 5.0, 3.0)
    eps: float = 1e-3
    max_iter: int = 100
    check_termination: int = 5
    adaptive_rho_interval: int = 25
    osqp_scaling: int = 0
    osqp_alpha: float = 1.2

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise BadInput(f"MPCParams.rate_hz must be in [1, 1000] Hz, got {self.rate_hz}")
        if self.horizon_steps < 2:
            raise BadInput(f"MPCParams.horizon_steps must be >= 2, got {self.horizon_steps}")
        for name in ("prediction_dt_s", "v_max_m_s", "a_max_m_s2", "yaw_rate_max_rad_s", "eps"):
            if not getattr(self, name) > 0:
                raise BadInput(f"MPCParams.{name} must be > 0, got {getattr(self, name)}")
        if self.frame not in ("reference", "heading"):
            raise BadInput(f"MPCParams.frame must be 'reference' or 'heading', got {self.frame!r}")
        if self.constraint_shape not in ("box", "octagon"):
            raise BadInput(f"MPCParams.constraint_shape must be 'box' or 'octagon', got {self.constraint_shape!r}")

    @property
    def dt_s(self) -> float:
        """Controller period (s)."""
        return 1.0 / self.rate_hz


def load_mpc_params(preset: str = "mpc") -> MPCParams:
    """MPCParams from a sim preset name (``presets/sim/<name>.toml``, table ``[mpc]``) or a TOML path."""
    from tunnelreport.config import load_dataclass, read_toml

    data, where = read_toml(preset, "sim")
    return load_dataclass(MPCParams, data.get("mpc", data), where)


# ----------------------------------------------------------------------------------------------------
# Model


@dataclass(frozen=True)
class MPCModel:
    """Discrete heading-frame model and its derived matrices (all float64).

    A (8, 8), B (8, 3), Bd (8, 3): exact ZOH at ``prediction_dt_s``. Ac, Bc, Bdc: continuous.
    P (8, 8): DARE terminal cost; K_lqr (3, 8): ``u = u_ss + K_lqr (x_ss - x)``. Mr (11, 6), Md (11, 3):
    steady-state targets ``[x_ss; u_ss] = Mr [p_ref; v_ref] + Md d``.
    """

    Ac: np.ndarray
    Bc: np.ndarray
    Bdc: np.ndarray
    A: np.ndarray
    B: np.ndarray
    Bd: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Rdelta: np.ndarray
    P: np.ndarray
    K_lqr: np.ndarray
    Mr: np.ndarray
    Md: np.ndarray


def continuous_model(vp: VehicleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ac (8, 8), Bc (8, 3), Bdc (8, 3)) of the heading-frame prediction model (module docstring)."""
    g = vp.g_m_s2
    cx, cy, cz = vp.drag_per_s
    Ac = np.zeros((NX, NX))
    Bc = np.zeros((NX, NU))
    Bdc = np.zeros((NX, ND))
    Ac[0:3, 3:6] = np.eye(3)
    Ac[3, 3], Ac[3, 7] = -cx, g
    Ac[4, 4], Ac[4, 6] = -cy, -g
    Ac[5, 5] = -1.0 / vp.tau_vz_s - cz
    Bc[5, 2] = vp.k_vz / vp.tau_vz_s
    Ac[6, 6], Bc[6, 0] = -1.0 / vp.tau_roll_s, vp.k_roll / vp.tau_roll_s
    Ac[7, 7], Bc[7, 1] = -1.0 / vp.tau_pitch_s, vp.k_pitch / vp.tau_pitch_s
    Bdc[3:6, :] = np.eye(3)
    return Ac, Bc, Bdc


def zoh(Ac: np.ndarray, Bc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the augmented matrix exponential."""
    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = Ac
    M[:n, n:] = Bc
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def build_model(mp: MPCParams, vp: VehicleParams) -> MPCModel:
    """Discretise the model and compute the DARE terminal cost, LQR gain and target maps."""
    Ac, Bc, Bdc = continuous_model(vp)
    A, BB = zoh(Ac, np.hstack([Bc, Bdc]), mp.prediction_dt_s)
    B, Bd = BB[:, :NU], BB[:, NU:]
    Q = np.diag(np.r_[mp.q_pos, mp.q_vel, mp.q_att]).astype(float)
    R = np.diag(mp.r).astype(float)
    Rdelta = np.diag(mp.r_delta).astype(float)
    P = sla.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    C = np.hstack([np.eye(6), np.zeros((6, 2))])
    S = np.block([[A - np.eye(NX), B], [C, np.zeros((6, NU))]])  # (14, 11)
    Mpinv = np.linalg.pinv(S)  # (11, 14)
    Mr = Mpinv[:, NX:]
    Md = Mpinv[:, :NX] @ (-Bd)
    return MPCModel(Ac, Bc, Bdc, A, B, Bd, Q, R, Rdelta, P, K, np.ascontiguousarray(Mr), np.ascontiguousarray(Md))


def input_bounds(mp: MPCParams, vp: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """(3,) symmetric bound on ``[roll_ref, pitch_ref, vz_ref]`` and (3,) on the state velocity.

    The tilt references are bounded so that the steady-state acceleration ``g k angle`` is at most
    ``a_max`` (note 2.2), and by the rw attitude limits. ``vz_ref`` beyond ``(vz_max + tau a_max)/k``
    would break the velocity or the acceleration row anyway.
    """
    g, a = vp.g_m_s2, mp.a_max_m_s2
    # The octagon has its vertices on the heading axes, so the per-axis limits stay the full ones
    # (redundant there) and only the facet rows bound the norm.
    shrink = 1.0
    vz_max = mp.v_max_m_s if mp.vz_max_m_s is None else mp.vz_max_m_s
    u_b = np.array(
        [
            min(mp.roll_max_rad, shrink * a / (g * vp.k_roll)),
            min(mp.pitch_max_rad, shrink * a / (g * vp.k_pitch)),
            (vz_max + vp.tau_vz_s * a) / vp.k_vz,
        ]
    )
    v_b = np.array([shrink * mp.v_max_m_s, shrink * mp.v_max_m_s, vz_max])
    return u_b, v_b


def build_qp(mp: MPCParams, vp: VehicleParams, model: MPCModel) -> dict:
    """The constant parts of the sparse QP: P (upper CSC), A (CSC), l/u templates and row offsets."""
    N = mp.horizon_steps
    n_x = (N + 1) * NX
    n = n_x + N * NU
    off_u = n_x
    # Hessian: stage Q (k < N), terminal P, R + input-rate tridiagonal blocks.
    H = sp.lil_matrix((n, n))
    for k in range(N):
        H[k * NX : (k + 1) * NX, k * NX : (k + 1) * NX] = model.Q
    H[N * NX : n_x, N * NX : n_x] = model.P
    Rd = model.Rdelta
    for k in range(N):
        sl = slice(off_u + k * NU, off_u + (k + 1) * NU)
        n_diff = 2 if k < N - 1 else 1  # u_k appears in (u_k - u_{k-1}) and (u_{k+1} - u_k); u_0 in (u_0 - u_prev)
        H[sl, sl] = model.R + n_diff * Rd
        if k < N - 1:
            sl2 = slice(off_u + (k + 1) * NU, off_u + (k + 2) * NU)
            H[sl, sl2] = -Rd
            H[sl2, sl] = -Rd
    P_qp = sp.triu(H.tocsc(), format="csc")

    u_b, v_b = input_bounds(mp, vp)
    rows: list[sp.spmatrix] = []
    lo: list[np.ndarray] = []
    hi: list[np.ndarray] = []
    # x_0 = x0 and dynamics x_{k+1} - A x_k - B u_k = Bd d (right-hand side filled per step).
    Aeq = sp.lil_matrix(((N + 1) * NX, n))
    Aeq[0:NX, 0:NX] = np.eye(NX)
    for k in range(N):
        r0 = NX + k * NX
        Aeq[r0 : r0 + NX, (k + 1) * NX : (k + 2) * NX] = np.eye(NX)
        Aeq[r0 : r0 + NX, k * NX : (k + 1) * NX] = -model.A
        Aeq[r0 : r0 + NX, off_u + k * NU : off_u + (k + 1) * NU] = -model.B
    rows.append(Aeq.tocsr())
    lo.append(np.zeros((N + 1) * NX))
    hi.append(np.zeros((N + 1) * NX))
    # Input boxes.
    rows.append(sp.hstack([sp.csr_matrix((N * NU, n_x)), sp.eye(N * NU)]).tocsr())
    lo.append(np.tile(-u_b, N))
    hi.append(np.tile(u_b, N))
    # Velocity boxes on nodes 1..N.
    Av = sp.lil_matrix((N * 3, n))
    for k in range(1, N + 1):
        for i in range(3):
            Av[(k - 1) * 3 + i, k * NX + 3 + i] = 1.0
    row_v = sum(r.shape[0] for r in rows)
    rows.append(Av.tocsr())
    lo.append(np.tile(-v_b, N))
    hi.append(np.tile(v_b, N))
    # Mixed vz-loop acceleration row, nodes 0..N-1: Ac[5,5] vz_k + Bc[5,2] vz_ref_k + d_z within
    # +-a_max; the bounds are shifted by -d_z every step (LinearMPC.step). Bounding the model part
    # alone runs away under a gain mismatch: with the plant's k_vz 20 % high the observer's d_z grows
    # with vz_ref, the unshifted lower bound (vz - a_max tau)/k forces vz_ref up, and the vehicle
    # climbed away (measured).
    row_z = sum(r.shape[0] for r in rows)
    Az = sp.lil_matrix((N, n))
    for k in range(N):
        Az[k, k * NX + 5] = model.Ac[5, 5]
        Az[k, off_u + k * NU + 2] = model.Bc[5, 2]
    rows.append(Az.tocsr())
    lo.append(np.full(N, -mp.a_max_m_s2))
    hi.append(np.full(N, mp.a_max_m_s2))
    if mp.constraint_shape == "octagon":
        # Inscribed octagon with vertices on the heading axes (full v_max / a_max forward, sideways
        # and diagonally; 0.924 of it at 22.5 deg): facet normals at 22.5, 67.5, 112.5, 157.5 deg,
        # apothem limit * cos(pi/8). Rows per node: 4 velocity facets (node k+1), 4 acceleration
        # facets on the steady-state tilt acceleration of u_k (a_x = g k_p pitch_ref,
        # a_y = -g k_r roll_ref).
        Ao = sp.lil_matrix((8 * N, n))
        gk_r = vp.g_m_s2 * vp.k_roll
        gk_p = vp.g_m_s2 * vp.k_pitch
        for k in range(N):
            for j, (cj, sj) in enumerate(OCT_NORMALS):
                Ao[8 * k + j, (k + 1) * NX + 3] = cj
                Ao[8 * k + j, (k + 1) * NX + 4] = sj
                Ao[8 * k + 4 + j, off_u + k * NU + 1] = cj * gk_p
                Ao[8 * k + 4 + j, off_u + k * NU + 0] = -sj * gk_r
        row_oct = sum(r.shape[0] for r in rows)
        rows.append(Ao.tocsr())
        lim = np.tile([_OCT * mp.v_max_m_s] * 4 + [_OCT * mp.a_max_m_s2] * 4, N)
        lo.append(-lim)
        hi.append(lim)
    else:
        row_oct = None
    A_qp = sp.vstack(rows, format="csc")
    return {
        "row_oct": row_oct,
        "P": P_qp,
        "A": A_qp,
        "l": np.concatenate(lo),
        "u": np.concatenate(hi),
        "n": n,
        "off_u": off_u,
        "row_v": row_v,
        "row_z": row_z,
        "u_bound": u_b,
        "v_bound": v_b,
    }


# ----------------------------------------------------------------------------------------------------
# Observer


def build_observer(mp: MPCParams, vp: VehicleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steady-state KF over world-frame ``[p, v, d]``: returns (F (9, 9), G (9, 3), K (9, 6)).

    ``v' = -C v + a_known + d`` with ``C = diag(c_x, c_y, 1/tau_z + c_z)``; ``a_known`` is the tilt
    acceleration from the measured attitude (x, y) and ``k_z vz_ref / tau_z`` (z). Discretised by
    exact ZOH at the controller period; the gain is the steady-state Kalman gain (DARE on the dual).
    """
    cx, cy, cz = vp.drag_per_s
    Fc = np.zeros((9, 9))
    Fc[0:3, 3:6] = np.eye(3)
    Fc[3:6, 3:6] = -np.diag([cx, cy, 1.0 / vp.tau_vz_s + cz])
    Fc[3:6, 6:9] = np.eye(3)
    Gc = np.zeros((9, 3))
    Gc[3:6, :] = np.eye(3)
    F, G = zoh(Fc, Gc, mp.dt_s)
    H = np.hstack([np.eye(6), np.zeros((6, 3))])
    Qn = np.diag([mp.kf_q_pos] * 3 + [mp.kf_q_vel] * 3 + [mp.kf_q_dist] * 3)
    Rn = np.diag([mp.kf_r_pos] * 3 + [mp.kf_r_vel] * 3)
    Pp = sla.solve_discrete_are(F.T, H.T, Qn, Rn)  # prior covariance
    K = Pp @ H.T @ np.linalg.inv(H @ Pp @ H.T + Rn)
    return np.ascontiguousarray(F), np.ascontiguousarray(G), np.ascontiguousarray(K)


# ----------------------------------------------------------------------------------------------------
# Controller


@dataclass
class MPCStats:
    """Counters and (optional) per-step records of :class:`LinearMPC`.

    ``iterations``/``status`` are recorded every step; ``step_cpu_s``/``solve_cpu_s`` (time.thread_time)
    only when the controller was built with ``record_timing=True``.
    """

    n_steps: int = 0
    n_fallbacks: int = 0
    n_max_iter: int = 0
    iterations: list[int] = field(default_factory=list)
    status: list[int] = field(default_factory=list)
    step_cpu_s: list[float] = field(default_factory=list)
    solve_cpu_s: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        """Median/p99 figures (µs, iterations) as plain data."""
        out: dict = {"n_steps": self.n_steps, "n_fallbacks": self.n_fallbacks, "n_max_iter": self.n_max_iter}
        if self.iterations:
            it = np.asarray(self.iterations)
            out.update(iter_median=float(np.median(it)), iter_p99=float(np.percentile(it, 99)), iter_max=int(it.max()))
        for name in ("step_cpu_s", "solve_cpu_s"):
            v = getattr(self, name)
            if v:
                a = np.asarray(v) * 1e6
                out[name.replace("_s", "_us_median")] = float(np.median(a))
                out[name.replace("_s", "_us_p99")] = float(np.percentile(a, 99))
        return out


_OK_STATUS = (1, 2, 7, 8)  # solved, solved inaccurate, max iter, time limit: use the iterate


class LinearMPC:
    """The outer-loop MPC: odometry + reference in, ``[roll_ref, pitch_ref, yaw_rate_ref, vz_ref]`` out.

    Parameters
    ----------
    params : MPCParams
    vehicle_params : VehicleParams of the *model* (the identified loops); the plant may differ.
    record_timing : record per-step CPU time (``time.thread_time``) into ``stats``.

    Call :meth:`reset` once, then :meth:`step` at ``params.rate_hz``.
    """

    def __init__(
        self, params: MPCParams | None = None, vehicle_params: VehicleParams | None = None, record_timing: bool = False
    ) -> None:
        self.params = mp = params or MPCParams()
        self.vehicle_params = vp = vehicle_params or VehicleParams()
        self.model = build_model(mp, vp)
        self.qp = build_qp(mp, vp, self.model)
        self.F, self.G, self.K_kf = build_observer(mp, vp)
        self.record_timing = record_timing
        N = mp.horizon_steps
        self._N = N
        self._q = np.zeros(self.qp["n"])
        self._l = self.qp["l"].copy()
        self._u = self.qp["u"].copy()
        self._v_lo = self.qp["l"][self.qp["row_v"] : self.qp["row_v"] + 3 * N].copy()
        self._v_relaxed = False
        self._envelope: dict | None = None
        ro = self.qp["row_oct"]
        self._octagon = ro is not None
        self._oct_lo = None if ro is None else self.qp["l"][ro : ro + 8 * N].copy()
        self._Qd = np.ascontiguousarray(np.diag(self.model.Q))
        self._Rd = np.ascontiguousarray(np.diag(self.model.R))
        self._Rdelta = np.ascontiguousarray(np.diag(self.model.Rdelta))
        self._P = np.ascontiguousarray(self.model.P)
        self._Bd = np.ascontiguousarray(self.model.Bd)
        self._r = np.zeros((N + 1, 6))
        self._x0 = np.zeros(NX)
        self._dmax = np.asarray(mp.disturbance_max_m_s2, dtype=float)
        self._g = vp.g_m_s2
        self._a_vz = vp.k_vz / vp.tau_vz_s
        self._u_b = self.qp["u_bound"]
        oct_apothem = _OCT * mp.v_max_m_s + 1e-9 if mp.constraint_shape == "octagon" else _INF
        self._v_b = np.r_[self.qp["v_bound"], oct_apothem]
        self._off_u = int(self.qp["off_u"])
        self._row_z = int(self.qp["row_z"])
        self._dz_rows = 0.0
        self._z = np.zeros(6)
        self._d_h = np.zeros(3)
        self._aux = np.zeros(4)
        self._zero_ref = np.zeros((1, 3))
        self._gk_r = vp.g_m_s2 * vp.k_roll
        self._gk_p = vp.g_m_s2 * vp.k_pitch
        self._yaw_lead_s = mp.yaw_lead_s
        self._ref_frame = mp.frame == "reference"
        self._k_vz = vp.k_vz
        # |(k u - vz)/tau - c vz| <= a_max  <=>  k u in vz (1 + c tau) +- a_max tau (rw: c_z = 0).
        self._vz_acc_band = mp.a_max_m_s2 * vp.tau_vz_s
        self._vz_drag_fac = 1.0 + vp.drag_per_s[2] * vp.tau_vz_s
        self._a_facet = _OCT * mp.a_max_m_s2
        self._fin = np.array(
            [
                *self._u_b,
                self._vz_drag_fac,
                self._vz_acc_band,
                self._k_vz,
                self._gk_r,
                self._gk_p,
                self._a_facet,
                vp.tau_vz_s,
            ]
        )
        self._solver = osqp.OSQP()
        self._solver.setup(
            P=self.qp["P"],
            q=self._q,
            A=self.qp["A"],
            l=self._l,
            u=self._u,
            warm_starting=True,
            polishing=False,
            verbose=False,
            eps_abs=mp.eps,
            eps_rel=mp.eps,
            max_iter=mp.max_iter,
            check_termination=mp.check_termination,
            adaptive_rho=True,
            adaptive_rho_interval=mp.adaptive_rho_interval,
            scaling=mp.osqp_scaling,
            alpha=mp.osqp_alpha,
        )
        # The public wrapper rebuilds an info namespace and clips l/u on every call (tens of µs);
        # the compiled solver object is used directly when present (OSQP 1.x).
        self._raw = getattr(self._solver, "_solver", None)
        self.stats = MPCStats()
        self.reset(np.zeros(10))

    # -- state ------------------------------------------------------------------------------------
    def reset(self, state: np.ndarray) -> None:
        """Start from a (10,) vehicle state (layout of :mod:`tunnelreport.control.vehicle`), d = 0."""
        state = np.asarray(state, dtype=float)
        self.xhat = np.zeros(9)
        self.xhat[:6] = state[:6]
        self.u_prev = np.zeros(NU)
        self._att_prev = np.array([state[6], state[7], state[8]], dtype=float)
        self._psi_f_prev = float(state[8])
        self._envelope = None
        self._v_relaxed = False
        n_eq = (self._N + 1) * NX
        self._l[n_eq:] = self.qp["l"][n_eq:]
        self._dz_rows = 0.0
        self._u[n_eq:] = self.qp["u"][n_eq:]
        self.stats = MPCStats()

    # -- control ----------------------------------------------------------------------------------
    def step(
        self,
        measured_p: np.ndarray,
        measured_v: np.ndarray,
        roll: float,
        pitch: float,
        yaw: float,
        ref_p: np.ndarray,
        ref_v: np.ndarray | None = None,
        ref_yaw: float | None = None,
        ref_yaw_rate: float = 0.0,
    ) -> np.ndarray:
        """One control tick.

        Parameters
        ----------
        measured_p, measured_v : (3,) position (m) and velocity (m/s) in the world frame (odom).
        roll, pitch, yaw : measured attitude (rad), ROS RPY of base_link in odom.
        ref_p : (3,) set-point or (N+1, 3) preview sampled every ``prediction_dt_s`` from now (world).
        ref_v : like ``ref_p`` (m/s) or None (zero).
        ref_yaw : heading set-point (rad); None keeps the current heading. ``ref_yaw_rate``: feed-forward.

        Returns
        -------
        (4,) ``[roll_ref, pitch_ref, yaw_rate_ref, vz_ref]`` (rad, rad, rad/s, m/s).
        """
        rec = self.record_timing
        t0 = time.thread_time() if rec else 0.0
        mp = self.params
        z = self._z
        z[0], z[1], z[2] = measured_p[0], measured_p[1], measured_p[2]
        z[3], z[4], z[5] = measured_v[0], measured_v[1], measured_v[2]
        rp = self._as_ref(ref_p, "ref_p")
        rv = self._zero_ref if ref_v is None else self._as_ref(ref_v, "ref_v")
        x0, d_h, aux = self._x0, self._d_h, self._aux
        yaw = float(yaw)
        # Prediction frame: the reference heading (default) or the current heading (the note's).
        psi_f = yaw if (ref_yaw is None or not self._ref_frame) else float(ref_yaw)
        delta = yaw - psi_f
        roll_f, pitch_f = float(roll), float(pitch)
        if delta != 0.0:
            # Body tilt as tilt of the frame: rw's phi_I/theta_I rotation by the heading offset.
            cd, sd = math.cos(delta), math.sin(delta)
            roll_f, pitch_f = cd * roll_f - sd * pitch_f, cd * pitch_f + sd * roll_f
        if psi_f != self._psi_f_prev:
            self._rotate_u_prev(psi_f - self._psi_f_prev)
            self._psi_f_prev = psi_f
        kernels.mpc_prepare_kernel(
            self.xhat,
            self._att_prev,
            self.u_prev,
            self.F,
            self.G,
            self.K_kf,
            z,
            roll_f,
            pitch_f,
            psi_f,
            mp.use_observer,
            self._dmax,
            self._g,
            self._a_vz,
            rp,
            rv,
            self.model.Mr,
            self.model.Md,
            self._Qd,
            self._P,
            self._Rd,
            self._Rdelta,
            self._Bd,
            self._v_b,
            self._q,
            self._l,
            self._u,
            x0,
            d_h,
            aux,
        )
        dz = float(d_h[2])
        if dz != self._dz_rows:
            rz = self._row_z
            self._l[rz : rz + self._N] = -mp.a_max_m_s2 - dz
            self._u[rz : rz + self._N] = mp.a_max_m_s2 - dz
            self._dz_rows = dz
        if aux[3] != 0.0 or self._v_relaxed:
            self._relax_velocity_bounds(x0)
        ts = time.thread_time() if rec else 0.0
        status, iters, sol = self._solve()
        if rec:
            self.stats.solve_cpu_s.append(time.thread_time() - ts)
        stats = self.stats
        off = self._off_u
        if status in _OK_STATUS:
            u_src = sol
            if status > 2:
                stats.n_max_iter += 1
        else:
            # rw LQR backup around the node-0 target.
            r0 = np.r_[self._heading(rp[0], psi_f), self._heading(rv[0], psi_f)]
            ss0 = self.model.Mr @ r0 + self.model.Md @ d_h
            u_src = aux[:3] + self.model.K_lqr @ (ss0[:NX] - x0)
            off = 0
            stats.n_fallbacks += 1
        stats.n_steps += 1
        stats.iterations.append(iters)
        stats.status.append(status)
        # Yaw outside the QP (rw linear_mpc.cpp): P control with wrap and feed-forward, clipped.
        if ref_yaw is None:
            yaw_rate = ref_yaw_rate
        else:
            e = (ref_yaw - yaw + math.pi) % (2.0 * math.pi) - math.pi
            yaw_rate = mp.K_yaw * e + ref_yaw_rate
        yr_max = mp.yaw_rate_max_rad_s
        yaw_rate = min(max(yaw_rate, -yr_max), yr_max)
        # Projection onto the node-0 constraints, frame -> body tilt (kernels.mpc_finish_kernel). The
        # body frame is the one expected once the tilt is realised: heading offset now plus the yaw
        # turned during the attitude lag (yaw_rate * yaw_lead_s).
        cmd = np.empty(4)
        kernels.mpc_finish_kernel(
            u_src,
            off,
            self._fin,
            x0,
            dz,
            self._octagon,
            delta + yaw_rate * self._yaw_lead_s,
            yaw_rate,
            self.u_prev,
            cmd,
        )
        if rec:
            stats.step_cpu_s.append(time.thread_time() - t0)
        return cmd

    def _rotate_u_prev(self, dpsi: float) -> None:
        """Express the previous tilt input in a frame turned by ``dpsi`` (for the input-rate cost)."""
        ax, ay = self._gk_p * self.u_prev[1], -self._gk_r * self.u_prev[0]
        c, s = math.cos(dpsi), math.sin(dpsi)
        self.u_prev[1] = (c * ax + s * ay) / self._gk_p
        self.u_prev[0] = -(-s * ax + c * ay) / self._gk_r

    @property
    def disturbance(self) -> np.ndarray:
        """(3,) current disturbance estimate (m/s^2, world frame); zeros without the observer."""
        return self.xhat[6:9].copy()

    @staticmethod
    def _heading(v: np.ndarray, yaw: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])

    def _as_ref(self, ref: np.ndarray, name: str) -> np.ndarray:
        a = ref if isinstance(ref, np.ndarray) and ref.dtype == np.float64 else np.asarray(ref, dtype=np.float64)
        if a.ndim == 1 and a.shape[0] == 3:
            return a.reshape(1, 3) if a.flags.c_contiguous else np.ascontiguousarray(a).reshape(1, 3)
        if a.shape != (self._N + 1, 3):
            raise BadInput(f"LinearMPC.step: {name} must be (3,) or ({self._N + 1}, 3), got {a.shape}")
        return np.ascontiguousarray(a)

    def _relax_velocity_bounds(self, x0: np.ndarray) -> None:
        """Keep the QP feasible, without ratcheting the speed up, when ``v_0`` is already outside.

        That happens when the heading frame rotates under a moving vehicle (a yaw turn rotates a
        velocity at a polygon corner out of it), when the observer's velocity is a hair over the
        limit, after a gust, or after v_max was lowered. Freeing rows, even only on the first nodes,
        lets the plan accelerate past the limit every tick (measured: 0.65 m/s at v_max 0.5), so
        instead an *envelope* is frozen when the excess first appears and only decays afterwards:
        ``e(t) = v_0 + gain(a_out) - a_max * max(0, t - t_0 - 0.2 s)``, where ``a_out`` is the outward
        tilt acceleration, ``gain`` the speed still gained while braking through the attitude lag, and
        0.2 s covers that lag (tau <= 0.184 s, Table 2). A new excess above ``e`` re-freezes it.

        - Octagon mode, horizontal: the envelope is on the speed ``|v_xy|``, which a rotation of the
          frame does not change. Node 1 may reach ``e`` on every facet, later nodes ``e cos(pi/8)``
          (an octagon whose corners stay inside the circle of radius ``e``).
        - Box mode, and z: the envelope is per axis and node k is bounded by ``max(v_lim, e(t_k))``.
        """
        mp = self.params
        vb = self.qp["v_bound"]
        row = self.qp["row_v"]
        oct_row = self.qp["row_oct"]
        N = self._N
        l, u = self._l, self._u
        t_now = self.stats.n_steps * mp.dt_s
        t_k = np.arange(1, N + 1) * mp.prediction_dt_s
        a0 = np.array([self._g * x0[7], -self._g * x0[6], self.model.Ac[5, 5] * x0[5] + self._a_vz * self.u_prev[2]])
        v0 = x0[3:6]
        box = (-self._v_lo).reshape(N, 3).copy()  # (N, 3) base box limits
        any_active = False
        envs = self._envelope if self._envelope is not None else {}
        new_envs: dict[str, tuple[np.ndarray, float]] = {}

        def envelope(key: str, speed: np.ndarray, a_out: np.ndarray, base: np.ndarray, tau: float) -> np.ndarray:
            start, t0 = envs.get(key, (np.full(speed.shape, -np.inf), t_now))
            e_now = start - mp.a_max_m_s2 * max(0.0, t_now - t0 - 0.2)
            # Re-freeze only on a clear excess: refreezing on every hair resets the decay and pins
            # the speed above the limit (measured 0.527 at v_max 0.5).
            refreeze = speed > np.maximum(base, e_now + _REFREEZE_M_S)
            if refreeze.any():
                # Speed still gained while braking at a_max through a first-order tilt lag tau:
                # tau a_out - a_max tau ln(1 + a_out / a_max).
                gain = tau * a_out - mp.a_max_m_s2 * tau * np.log1p(a_out / mp.a_max_m_s2)
                start, t0 = np.where(refreeze, np.maximum(speed, base) + gain, e_now), t_now
            e_k = start[None, :] - mp.a_max_m_s2 * np.maximum(t_now + t_k - t0 - 0.2, 0.0)[:, None]
            if np.any(e_k > base[None, :]):
                new_envs[key] = (start, t0)
            return e_k

        if oct_row is not None:
            sp_xy = float(math.hypot(v0[0], v0[1]))
            a_out_xy = max(0.0, float(a0[0] * v0[0] + a0[1] * v0[1]) / sp_xy) if sp_xy > 0 else 0.0
            tau_xy = max(self.vehicle_params.tau_roll_s, self.vehicle_params.tau_pitch_s)
            e_xy = envelope("xy", np.array([sp_xy]), np.array([a_out_xy]), np.array([mp.v_max_m_s]), tau_xy)[:, 0]
            if "xy" in new_envs or self._oct_excess(x0):
                any_active = True
                facet = np.maximum(_OCT * mp.v_max_m_s, _OCT * e_xy)
                facet[0] = max(facet[0], e_xy[0])
                o = self._oct_lo.reshape(N, 8).copy()
                o[:, :4] = -facet[:, None]
                l[oct_row : oct_row + 8 * N] = o.ravel()
                u[oct_row : oct_row + 8 * N] = -o.ravel()
                box[:, 0] = np.maximum(box[:, 0], e_xy)
                box[:, 1] = np.maximum(box[:, 1], e_xy)
            else:
                l[oct_row : oct_row + 8 * N] = self._oct_lo
                u[oct_row : oct_row + 8 * N] = -self._oct_lo
            axes = (2,)
        else:
            axes = (0, 1, 2)
        ax = np.array(axes)
        tau_ax = max(self.vehicle_params.tau_roll_s, self.vehicle_params.tau_pitch_s, self.vehicle_params.tau_vz_s)
        e_ax = envelope("axes", np.abs(v0[ax]), np.maximum(a0[ax] * np.sign(v0[ax]), 0.0), vb[ax], tau_ax)
        if "axes" in new_envs:
            any_active = True
            box[:, ax] = np.maximum(box[:, ax], e_ax)
        l[row : row + 3 * N] = -box.ravel()
        u[row : row + 3 * N] = box.ravel()
        self._envelope = new_envs or None
        self._v_relaxed = any_active

    def _oct_excess(self, x0: np.ndarray) -> bool:
        lim = _OCT * self.params.v_max_m_s + 1e-9
        return any(abs(c * x0[3] + s * x0[4]) > lim for c, s in OCT_NORMALS)

    def _solve(self) -> tuple[int, int, np.ndarray]:
        raw = self._raw
        if raw is not None:
            raw.update_data_vec(q=self._q, l=self._l, u=self._u)
            raw.solve()
            info = raw.info
            return int(info.status_val), int(info.iter), raw.solution.x
        self._solver.update(q=self._q, l=self._l, u=self._u)
        res = self._solver.solve(raise_error=False)
        return int(res.info.status_val), int(res.info.iter), res.x

    def predicted_inputs(self) -> np.ndarray:
        """(N, 3) input sequence of the last QP solve (heading frame)."""
        sol = self._raw.solution.x if self._raw is not None else self._solver._derivative_cache["results"].x
        off = self.qp["off_u"]
        return np.asarray(sol[off:]).reshape(self._N, NU).copy()
