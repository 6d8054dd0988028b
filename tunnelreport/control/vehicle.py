"""The simulated vehicle: the paper's identified inner loops plus tilt-driven translation.

State layout (float64 (10,), world frame ``map``/``odom``, ENU, REP 103)::

    index  0  1  2  3   4   5   6     7      8    9
    name   x  y  z  vx  vy  vz  roll  pitch  yaw  yaw_rate

``roll``/``pitch``/``yaw`` are ROS fixed-axis RPY (``R_world_from_body = Rz(yaw) Ry(pitch) Rx(roll)``),
``yaw_rate`` is d(yaw)/dt. Command (float64 (4,)): ``[roll_ref, pitch_ref, yaw_rate_ref, vz_ref]``
in rad, rad, rad/s, m/s -- what the MPC sends to the DJI N1-like inner loop (PAPER.md section 2).

Dynamics (continuous time, integrated with fixed RK4 substeps, command held over the step):

- roll, pitch, yaw rate and vertical velocity follow ``H(s) = k / (tau s + 1)`` (Table 2);
- heading-frame acceleration ``a_h = (g tan(pitch), -g tan(roll))`` rotated by yaw into the world,
  minus linear drag ``c v`` (mav_control_rw ``drag_coefficients``), plus an external acceleration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tunnelreport.control import kernels
from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import rpy_to_matrix

STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "yaw_rate")
COMMAND_NAMES = ("roll_ref", "pitch_ref", "yaw_rate_ref", "vz_ref")
IX, IY, IZ, IVX, IVY, IVZ, IROLL, IPITCH, IYAW, IYAWRATE = range(10)


@dataclass(frozen=True)
class VehicleParams:
    """First-order inner loops (PAPER.md Table 2) and translational constants.

    Attributes
    ----------
    k_roll, tau_roll_s, k_pitch, tau_pitch_s, k_yaw_rate, tau_yaw_rate_s, k_vz, tau_vz_s:
        Gains (-) and time constants (s) of ``H(s) = k / (tau s + 1)``, Table 2.
    drag_per_s: linear drag ``c`` (1/s) on (vx, vy, vz); mav_control_rw uses (0.01, 0.01, 0.0), and
        the vz loop already contains the vertical damping.
    g_m_s2: gravity (mav_control_rw ``kGravity``).
    substep_s: maximum RK4 substep (s); 1 ms = 1 kHz as in the MPC note's plant (>= 200 Hz required).
    """

    k_roll: float = 1.097
    tau_roll_s: float = 0.144
    k_pitch: float = 0.715
    tau_pitch_s: float = 0.088
    k_yaw_rate: float = 0.988
    tau_yaw_rate_s: float = 0.172
    k_vz: float = 0.756
    tau_vz_s: float = 0.184
    drag_per_s: tuple[float, float, float] = (0.01, 0.01, 0.0)
    g_m_s2: float = 9.8066
    substep_s: float = 0.001

    def __post_init__(self) -> None:
        for name in ("tau_roll_s", "tau_pitch_s", "tau_yaw_rate_s", "tau_vz_s", "substep_s", "g_m_s2"):
            if not getattr(self, name) > 0:
                raise BadInput(f"VehicleParams.{name} must be > 0, got {getattr(self, name)}")
        if self.substep_s > 0.005:
            raise BadInput(f"VehicleParams.substep_s must be <= 0.005 s (>= 200 Hz), got {self.substep_s}")

    @property
    def gains(self) -> np.ndarray:
        """(4,) gains in command order (roll, pitch, yaw rate, vz)."""
        return np.array([self.k_roll, self.k_pitch, self.k_yaw_rate, self.k_vz])

    @property
    def taus_s(self) -> np.ndarray:
        """(4,) time constants (s) in command order."""
        return np.array([self.tau_roll_s, self.tau_pitch_s, self.tau_yaw_rate_s, self.tau_vz_s])


_PACK_CACHE: dict[VehicleParams, tuple] = {}


def _pack(params: VehicleParams) -> tuple:
    packed = _PACK_CACHE.get(params)
    if packed is None:
        packed = (params.gains, params.taus_s, np.asarray(params.drag_per_s, dtype=float), float(params.g_m_s2))
        _PACK_CACHE[params] = packed
    return packed


def _n_sub(dt: float, params: VehicleParams) -> int:
    return max(1, int(np.ceil(dt / params.substep_s - 1e-9)))


def hover_state(p_world: np.ndarray | tuple = (0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(10,) state at rest at ``p_world`` with heading ``yaw``."""
    s = np.zeros(10)
    s[:3] = p_world
    s[IYAW] = yaw
    return s


def step(
    state: np.ndarray,
    cmd: np.ndarray,
    dt: float,
    params: VehicleParams,
    accel_disturbance: np.ndarray | tuple = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Advance the plant by ``dt`` seconds holding ``cmd``.

    Parameters
    ----------
    state : (10,) float64, layout in the module docstring.
    cmd : (4,) ``[roll_ref, pitch_ref, yaw_rate_ref, vz_ref]`` (rad, rad, rad/s, m/s).
    dt : step (s), > 0; split into RK4 substeps of at most ``params.substep_s``.
    accel_disturbance : (3,) external acceleration in the world frame (m/s^2), e.g. wind.

    Returns
    -------
    (10,) new state (a new array; the input is not modified).
    """
    if not dt > 0:
        raise BadInput(f"vehicle.step: dt must be > 0, got {dt}")
    k, tau, drag, g = _pack(params)
    return kernels.vehicle_step_kernel(
        np.asarray(state, dtype=np.float64),
        np.asarray(cmd, dtype=np.float64),
        float(dt),
        _n_sub(dt, params),
        k,
        tau,
        drag,
        g,
        np.asarray(accel_disturbance, dtype=np.float64),
    )


def step_samples(
    state: np.ndarray,
    cmd: np.ndarray,
    dt: float,
    n_samples: int,
    params: VehicleParams,
    accel_disturbance: np.ndarray | tuple = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """``n_samples`` consecutive :func:`step` calls of ``dt`` each under one held ``cmd``, in one call.

    For a simulator sampling odometry at 200 Hz inside a 50 Hz control tick:
    ``step_samples(s, cmd, 0.005, 4, p)`` -> (4, 10) states at the end of each 5 ms (the last row is
    the state after the tick); identical to four ``step`` calls.
    """
    if not dt > 0 or n_samples < 1:
        raise BadInput(f"vehicle.step_samples: need dt > 0 and n_samples >= 1, got {dt}, {n_samples}")
    k, tau, drag, g = _pack(params)
    return kernels.integrate_trajectory_kernel(
        np.asarray(state, dtype=np.float64),
        np.asarray(cmd, dtype=np.float64),
        float(dt),
        int(n_samples),
        _n_sub(dt, params),
        k,
        tau,
        drag,
        g,
        np.asarray(accel_disturbance, dtype=np.float64),
    )


def integrate_many(
    states: np.ndarray,
    cmds: np.ndarray,
    dt: float,
    params: VehicleParams,
    accel_disturbance: np.ndarray | None = None,
) -> np.ndarray:
    """Batched :func:`step` over independent vehicles: (M, 10) states, (M, 4) commands -> (M, 10).

    ``accel_disturbance`` is (M, 3) or (3,) (broadcast) or None.
    """
    states = np.ascontiguousarray(states, dtype=np.float64)
    cmds = np.ascontiguousarray(cmds, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 10 or cmds.shape != (states.shape[0], 4):
        raise BadInput(f"integrate_many: need (M, 10) states and (M, 4) cmds, got {states.shape}, {cmds.shape}")
    if accel_disturbance is None:
        dists = np.zeros((states.shape[0], 3))
    else:
        dists = np.ascontiguousarray(np.broadcast_to(accel_disturbance, (states.shape[0], 3)), dtype=np.float64)
    k, tau, drag, g = _pack(params)
    return kernels.integrate_many_kernel(states, cmds, float(dt), _n_sub(dt, params), k, tau, drag, g, dists)


def R_world_from_body(state: np.ndarray) -> np.ndarray:
    """(3, 3) orientation of ``base_link`` in the world, ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    return rpy_to_matrix(float(state[IROLL]), float(state[IPITCH]), float(state[IYAW]))


def body_velocity(state: np.ndarray) -> np.ndarray:
    """(3,) linear velocity in ``base_link`` (FLU), as nav_msgs/Odometry twist: ``R^T v_world``."""
    return R_world_from_body(state).T @ np.asarray(state[IVX : IVZ + 1], dtype=float)


def euler_rates(state: np.ndarray, cmd: np.ndarray | None, params: VehicleParams | None = None) -> np.ndarray:
    """(3,) ``(d roll, d pitch, d yaw)/dt``; roll/pitch rates from the loops if ``cmd`` is given, else 0."""
    if cmd is None:
        return np.array([0.0, 0.0, float(state[IYAWRATE])])
    p = params or VehicleParams()
    return np.array(
        [
            (p.k_roll * cmd[0] - state[IROLL]) / p.tau_roll_s,
            (p.k_pitch * cmd[1] - state[IPITCH]) / p.tau_pitch_s,
            float(state[IYAWRATE]),
        ]
    )


def body_rates(state: np.ndarray, cmd: np.ndarray | None = None, params: VehicleParams | None = None) -> np.ndarray:
    """(3,) angular velocity of ``base_link`` in ``base_link`` (rad/s), for nav_msgs/Odometry.

    For ZYX Euler angles ``omega_body = [phi' - sin(theta) psi',
    cos(phi) theta' + sin(phi) cos(theta) psi', -sin(phi) theta' + cos(phi) cos(theta) psi']``.
    Roll and pitch rates come from the first-order loops when ``cmd`` (the held command) is given.
    """
    phi, th = float(state[IROLL]), float(state[IPITCH])
    dphi, dth, dpsi = euler_rates(state, cmd, params)
    return np.array(
        [
            dphi - np.sin(th) * dpsi,
            np.cos(phi) * dth + np.sin(phi) * np.cos(th) * dpsi,
            -np.sin(phi) * dth + np.cos(phi) * np.cos(th) * dpsi,
        ]
    )
