"""System identification of the inner loops: excitation schedules and first-order fits.

The paper identified the DJI N1 inner loop plus body dynamics as ``H(s) = k / (tau s + 1)`` per axis
(PAPER.md Table 2). ``simulate --planner sysid`` flies :func:`identification_schedule` open loop
around hover; :func:`responses_from_odometry` turns the logged odometry into the four responses and
:func:`fit_all` recovers ``(k, tau)`` per axis.

Axis names (command index in ``[roll_ref, pitch_ref, yaw_rate_ref, vz_ref]``): ``roll`` (0),
``pitch`` (1), ``yaw_rate`` (2), ``vertical_velocity`` (3).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import matrix_to_rpy, quat_xyzw_to_matrix

AXES = ("roll", "pitch", "yaw_rate", "vertical_velocity")
AXIS_INDEX = {name: i for i, name in enumerate(AXES)}

# Safe step amplitudes around hover and segment lengths (s). Roll/pitch 0.05 rad give ~0.5 m/s^2
# (about half Table 3's a_max); each pattern [+a, -a, -a, +a] returns to rest at the start point
# (zero net velocity and displacement for a double integrator), so the drift per pattern is ~1 m.
# Segments last >= 5 tau of the slowest loop (Table 2: 0.184 s) so each step settles.
DEFAULT_AMPLITUDE = {"roll": 0.05, "pitch": 0.05, "yaw_rate": 0.5, "vertical_velocity": 0.3}
DEFAULT_SEGMENT_S = {"roll": 1.0, "pitch": 1.0, "yaw_rate": 1.5, "vertical_velocity": 1.5}
_PATTERN = (1.0, -1.0, -1.0, 1.0)


def _check_axis(axis: str) -> int:
    if axis not in AXIS_INDEX:
        raise BadInput(f"unknown sysid axis '{axis}'; valid axes: {', '.join(AXES)}")
    return AXIS_INDEX[axis]


def excitation_schedule(
    axis: str,
    amplitude: float | None = None,
    segment_s: float | None = None,
    repeats: int = 2,
    rate_hz: float = 50.0,
    lead_s: float = 1.0,
    tail_s: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Step sequence exciting one axis around hover, the others held at zero.

    Each repeat is the pattern ``[+a, -a, -a, +a]`` of ``segment_s`` each; repeat ``i`` uses amplitude
    ``a * (1 - 0.5 i / repeats)`` so the fit sees more than one level. ``lead_s``/``tail_s`` of zero
    command before/after.

    Returns
    -------
    t : (M,) seconds from the start, at ``rate_hz``.
    cmd : (M, 4) ``[roll_ref, pitch_ref, yaw_rate_ref, vz_ref]`` held from ``t[i]`` to ``t[i+1]``.
    """
    i_ax = _check_axis(axis)
    a = DEFAULT_AMPLITUDE[axis] if amplitude is None else float(amplitude)
    seg = DEFAULT_SEGMENT_S[axis] if segment_s is None else float(segment_s)
    if not (rate_hz > 0 and seg > 0 and repeats >= 1):
        raise BadInput(f"excitation_schedule: need rate_hz > 0, segment_s > 0, repeats >= 1 (axis {axis})")
    n_seg = int(round(seg * rate_hz))
    parts = [np.zeros(int(round(lead_s * rate_hz)))]
    for r in range(repeats):
        level = a * (1.0 - 0.5 * r / repeats)
        parts.extend(np.full(n_seg, sgn * level) for sgn in _PATTERN)
    parts.append(np.zeros(int(round(tail_s * rate_hz))))
    u = np.concatenate(parts)
    cmd = np.zeros((u.size, 4))
    cmd[:, i_ax] = u
    return np.arange(u.size) / rate_hz, cmd


def identification_schedule(rate_hz: float = 50.0, repeats: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All four axes one after another: (t (M,), cmd (M, 4), axis index per sample (M,) int)."""
    ts, cmds, labels = [], [], []
    t0 = 0.0
    for i, axis in enumerate(AXES):
        t, c = excitation_schedule(axis, repeats=repeats, rate_hz=rate_hz)
        ts.append(t + t0)
        cmds.append(c)
        labels.append(np.full(t.size, i))
        t0 = ts[-1][-1] + 1.0 / rate_hz
    return np.concatenate(ts), np.vstack(cmds), np.concatenate(labels)


def responses_from_odometry(
    quat_xyzw: np.ndarray, linear_velocity_body: np.ndarray, angular_velocity_body: np.ndarray
) -> dict[str, np.ndarray]:
    """The four measured responses from nav_msgs/Odometry arrays.

    Parameters
    ----------
    quat_xyzw : (T, 4) orientation of base_link in odom.
    linear_velocity_body, angular_velocity_body : (T, 3) twist in base_link (ROS convention).

    Returns
    -------
    dict axis -> (T,): roll and pitch (RPY from the quaternion), yaw rate = angular velocity z
    (body; equals d yaw/dt at small tilt), vertical velocity = world z of ``R v_body``.
    """
    R = quat_xyzw_to_matrix(np.asarray(quat_xyzw, dtype=float))
    rpy = matrix_to_rpy(R)
    v_world = np.einsum("tij,tj->ti", R, np.asarray(linear_velocity_body, dtype=float))
    return {
        "roll": rpy[:, 0],
        "pitch": rpy[:, 1],
        "yaw_rate": np.asarray(angular_velocity_body, dtype=float)[:, 2],
        "vertical_velocity": v_world[:, 2],
    }


def _zoh_command(t: np.ndarray, t_cmd: np.ndarray, cmd: np.ndarray) -> np.ndarray:
    """Command in force at each time ``t`` (last command issued at or before it)."""
    idx = np.searchsorted(t_cmd, t, side="right") - 1
    return np.where(idx >= 0, cmd[np.clip(idx, 0, cmd.size - 1)], 0.0)


def _simulate_first_order(u: np.ndarray, k: float, tau: float, y0: float, dt: float) -> np.ndarray:
    """Exact discretisation of ``tau y' + y = k u`` with u held over each dt; y[0] = y0."""
    a = np.exp(-dt / tau)
    # y[i+1] = a y[i] + (1 - a) k u[i]
    y_rest = lfilter([0.0, (1.0 - a) * k], [1.0, -a], u, zi=[a * y0])[0]
    y = np.empty_like(u)
    y[0] = y0
    y[1:] = y_rest[1:]
    return y


def fit_first_order(
    t: np.ndarray, cmd: np.ndarray, response: np.ndarray, t_cmd: np.ndarray | None = None
) -> tuple[float, float, float]:
    """Fit ``H(s) = k / (tau s + 1)`` from a command and the measured response.

    Output-error least squares (scipy ``least_squares``, soft-L1 loss) on the exactly discretised
    model, over ``(k, tau, y0)``: unlike an equation-error (ARX) fit it is not biased by measurement
    noise, and the free ``y0`` absorbs a non-zero initial value. The start is an ARX estimate.

    Parameters
    ----------
    t : (T,) response sample times (s), increasing, roughly uniform (resampled to the median step).
    cmd : (T,) command at ``t``, or at ``t_cmd`` if given (then held, zero-order, between its stamps).
    response : (T,) measured response.

    Returns
    -------
    (k, tau_s, fit_rmse) with the RMSE in response units.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(response, dtype=float)
    if t.ndim != 1 or y.shape != t.shape or t.size < 20:
        raise BadInput(f"fit_first_order: need (T,) t and response with T >= 20, got {t.shape}, {y.shape}")
    if np.any(np.diff(t) <= 0):
        raise BadInput("fit_first_order: t must be strictly increasing")
    u_src = np.asarray(cmd, dtype=float)
    dt = float(np.median(np.diff(t)))
    uniform = bool(np.all(np.abs(np.diff(t) - dt) <= 1e-3 * dt))
    if uniform and t_cmd is None:
        tg, u, yg = t, u_src, y
    else:
        tg = t[0] + np.arange(int(np.floor((t[-1] - t[0]) / dt + 1e-6)) + 1) * dt
        # Half a step of tolerance so rounding in the stamps cannot delay a command by one sample.
        u = _zoh_command(tg + 0.5 * dt, t if t_cmd is None else np.asarray(t_cmd, dtype=float), u_src)
        yg = np.interp(tg, t, y)
    if np.ptp(u) == 0:
        raise BadInput("fit_first_order: the command is constant, nothing to identify")
    # ARX start: y[i+1] = a y[i] + b u[i].
    X = np.column_stack([yg[:-1], u[:-1]])
    (a0, b0), *_ = np.linalg.lstsq(X, yg[1:], rcond=None)
    a0 = float(np.clip(a0, 1e-3, 0.999))
    tau0 = -dt / np.log(a0)
    k0 = float(b0 / (1.0 - a0)) if abs(1.0 - a0) > 1e-9 else 1.0
    if not np.isfinite(k0) or k0 == 0:
        k0 = 1.0
    scale = max(float(np.std(yg)), 1e-12)

    def resid(p: np.ndarray) -> np.ndarray:
        return (_simulate_first_order(u, p[0], np.exp(p[1]), p[2], dt) - yg) / scale

    x0 = np.array([k0, np.log(np.clip(tau0, 2 * dt / 10, 100.0)), yg[0]])
    sol = least_squares(resid, x0, loss="soft_l1", f_scale=3.0, x_scale=np.array([1.0, 1.0, scale]))
    k, tau, y0 = float(sol.x[0]), float(np.exp(sol.x[1])), float(sol.x[2])
    rmse = float(np.sqrt(np.mean((_simulate_first_order(u, k, tau, y0, dt) - yg) ** 2)))
    return k, tau, rmse


def fit_all(
    logs: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> dict[str, tuple[float, float]]:
    """Fit every axis present: ``logs[axis] = (t (T,), cmd (T,), response (T,))`` -> ``{axis: (k, tau)}``."""
    out: dict[str, tuple[float, float]] = {}
    for axis, (t, cmd, resp) in logs.items():
        _check_axis(axis)
        k, tau, _ = fit_first_order(t, cmd, resp)
        out[axis] = (k, tau)
    return out


def split_identification_log(
    t: np.ndarray, cmd: np.ndarray, labels: np.ndarray, responses: Mapping[str, np.ndarray]
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Cut a whole identification flight into per-axis ``(t, cmd_axis, response_axis)`` for :func:`fit_all`.

    ``t`` (T,), ``cmd`` (T, 4) and ``labels`` (T,) (axis index, from :func:`identification_schedule`)
    are sampled with the responses (T,) of :func:`responses_from_odometry`.
    """
    out = {}
    for i, axis in enumerate(AXES):
        m = labels == i
        if m.sum() >= 20:
            out[axis] = (np.asarray(t)[m], np.asarray(cmd)[m, i], np.asarray(responses[axis])[m])
    return out


def split_by_command(
    t: np.ndarray, cmd: np.ndarray, responses: Mapping[str, np.ndarray], margin_s: float = 1.0
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Like :func:`split_identification_log` but from the logged commands alone (no axis labels).

    Axis ``i``'s window runs from ``margin_s`` before its first non-zero command to ``margin_s``
    after its last one, cut where another axis' excitation starts or ends. ``t`` (T,), ``cmd`` (T, 4)
    (the command in force at each response sample), ``responses[axis]`` (T,).
    """
    t = np.asarray(t, dtype=float)
    cmd = np.asarray(cmd, dtype=float)
    spans = {}
    for i, axis in enumerate(AXES):
        nz = np.nonzero(cmd[:, i] != 0.0)[0]
        if nz.size:
            spans[axis] = (t[nz[0]], t[nz[-1]])
    out = {}
    for axis, (a, b) in spans.items():
        lo, hi = a - margin_s, b + margin_s
        for other, (oa, ob) in spans.items():
            if other == axis:
                continue
            if ob < a:
                lo = max(lo, ob + 1e-9)
            if oa > b:
                hi = min(hi, oa - 1e-9)
        m = (t >= lo) & (t <= hi)
        if m.sum() >= 20:
            out[axis] = (t[m], cmd[m, AXIS_INDEX[axis]], np.asarray(responses[axis])[m])
    return out


def command_schedule(rate_hz: float = 50.0, t0_s: float = 0.0, repeats: int = 2):
    """Open-loop command source for ``simulate --planner sysid``: ``f(t) -> (4,) cmd`` or None.

    Plays :func:`identification_schedule` from ``t0_s`` (zero-order hold at ``rate_hz``) and returns
    None before ``t0_s`` and after the end, so the caller's MPC holds position around the flight.
    """
    t_s, cmds, _ = identification_schedule(rate_hz=rate_hz, repeats=repeats)
    t_end = t_s[-1] + 1.0 / rate_hz

    def f(t: float) -> np.ndarray | None:
        tau = t - t0_s
        if tau < 0.0 or tau >= t_end:
            return None
        return cmds[min(int(tau * rate_hz + 1e-9), cmds.shape[0] - 1)].copy()

    f.duration_s = t_end  # type: ignore[attr-defined]
    return f
