"""Plant + MPC closed loop without sensors or planner: for tests, benchmarks and tuning.

The full simulator (``tunnelreport.sim``) adds sensors, estimation drift and the planner; this is
the minimal loop the MPC note used (section 2.4): the plant integrated at 1 kHz inside the control
tick, the MPC at ``rate_hz`` with the command held (ZOH) in between.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tunnelreport.control import kernels
from tunnelreport.control.mpc import LinearMPC
from tunnelreport.control.vehicle import VehicleParams, _n_sub, _pack

# Note section 2.4: (0,0,1) -> (6,0,1) -> (6,6,1) -> (6,6,3) -> (0,6,3), yaw 0 -> pi/2 -> pi.
NOTE_WAYPOINTS = np.array([[0, 0, 1], [6, 0, 1], [6, 6, 1], [6, 6, 3], [0, 6, 3]], dtype=float)
NOTE_YAWS = np.array([0.0, 0.0, np.pi / 2, np.pi / 2, np.pi])


@dataclass(frozen=True)
class ClosedLoopLog:
    """Per-tick records, all sampled at the control rate (T ticks).

    t (T,), state (T, 10) at the start of the tick, cmd (T, 4) applied over the tick,
    ref_p (T, 3), ref_yaw (T,), accel (T, 3) world acceleration over the tick (finite difference of v),
    disturbance_est (T, 3) the observer's d.
    """

    t: np.ndarray
    state: np.ndarray
    cmd: np.ndarray
    ref_p: np.ndarray
    ref_yaw: np.ndarray
    accel: np.ndarray
    disturbance_est: np.ndarray


def waypoint_reference(waypoints: np.ndarray, yaws: np.ndarray, hold_s: float) -> Callable[[float], tuple]:
    """Step reference: waypoint i is commanded from ``i * hold_s`` on (waypoint 0 at t = 0)."""

    def ref(t: float) -> tuple[np.ndarray, float]:
        i = min(int(t // hold_s), len(waypoints) - 1)
        return waypoints[i], float(yaws[i])

    return ref


def simulate(
    mpc: LinearMPC,
    state0: np.ndarray,
    duration_s: float,
    reference: Callable[[float], tuple],
    plant_params: VehicleParams | None = None,
    disturbance: Callable[[float], np.ndarray] | None = None,
    pos_noise_m: float = 0.0,
    vel_noise_m_s: float = 0.0,
    seed: int = 0,
) -> ClosedLoopLog:
    """Run the closed loop for ``duration_s`` at the MPC rate.

    ``reference(t) -> (ref_p (3,) or (N+1, 3), ref_yaw[, ref_v like ref_p])``;
    ``disturbance(t) -> (3,)`` world acceleration.
    Measurement noise is white Gaussian on p and v from ``numpy.random.default_rng(seed)``.
    """
    pp = plant_params or mpc.vehicle_params
    dt = mpc.params.dt_s
    n = int(round(duration_s / dt))
    k, tau, drag, g = _pack(pp)
    n_sub = _n_sub(dt, pp)
    rng = np.random.default_rng(seed)
    T = np.arange(n) * dt
    S = np.empty((n, 10))
    C = np.empty((n, 4))
    RP = np.empty((n, 3))
    RY = np.empty(n)
    D = np.empty((n, 3))
    acc = np.empty((n, 3))
    s = np.asarray(state0, dtype=float).copy()
    mpc.reset(s)
    zero = np.zeros(3)
    noisy = pos_noise_m > 0 or vel_noise_m_s > 0
    for i in range(n):
        t = T[i]
        out = reference(t)
        rp, ry = out[0], out[1]
        rv = out[2] if len(out) > 2 else None
        if noisy:
            pm = s[:3] + rng.normal(0.0, pos_noise_m, 3)
            vm = s[3:6] + rng.normal(0.0, vel_noise_m_s, 3)
        else:
            pm, vm = s[:3], s[3:6]
        cmd = mpc.step(pm, vm, s[6], s[7], s[8], rp, rv, ry)
        dist = zero if disturbance is None else np.asarray(disturbance(t), dtype=float)
        S[i] = s
        C[i] = cmd
        RP[i] = rp if np.ndim(rp) == 1 else rp[0]
        RY[i] = ry
        D[i] = mpc.disturbance
        s_new = kernels.vehicle_step_kernel(s, cmd, dt, n_sub, k, tau, drag, g, dist)
        acc[i] = (s_new[3:6] - s[3:6]) / dt
        s = s_new
    return ClosedLoopLog(T, S, C, RP, RY, acc, D)


def step_metrics(
    t: np.ndarray, y: np.ndarray, y0: float, y1: float, band_abs: float = 0.05, band_rel: float = 0.02
) -> dict:
    """Overshoot (%), settling time (s, into ``max(band_abs, band_rel |step|)``), 10-90 % rise time (s)."""
    step = y1 - y0
    e = (y - y0) / step
    overshoot = max(0.0, float(e.max() - 1.0)) * 100.0
    band = max(band_abs, band_rel * abs(step))
    outside = np.nonzero(np.abs(y - y1) > band)[0]
    settle = (
        float(t[outside[-1] + 1] - t[0])
        if outside.size and outside[-1] + 1 < t.size
        else (0.0 if not outside.size else float("inf"))
    )
    i10 = np.argmax(e >= 0.1)
    i90 = np.argmax(e >= 0.9)
    return {
        "overshoot_pct": overshoot,
        "settle_s": settle,
        "rise_s": float(t[i90] - t[i10]),
        "final_error": float(y[-1] - y1),
    }
