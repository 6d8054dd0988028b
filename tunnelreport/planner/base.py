"""The planner interface shared by the inspection planner and the baselines.

A planner sees only onboard information — the estimated pose (odom frame), recent depth points,
the onboard map when there is one — and returns a set-point for the MPC. The registry maps the
CLI's ``--planner`` names to factories; an unknown name lists the valid ones.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from tunnelreport.errors import BadInput


@dataclass(frozen=True)
class Limits:
    """Flight limits (paper's Table 3; the real test: 0.5 m/s, 5 m max height, 1.5 m safety)."""

    v_max_m_s: float = 2.0
    a_max_m_s2: float = 1.0
    yaw_rate_max_rad_s: float = 1.6
    collision_radius_m: float = 1.0
    max_height_m: float = 100.0
    safety_distance_m: float = 1.0


@dataclass
class PlannerInput:
    stamp_ns: int
    position: np.ndarray  # (3,) estimated, odom frame
    yaw: float  # estimated yaw, rad
    velocity: np.ndarray  # (3,) odom frame
    depth_points_odom: np.ndarray | None = None  # (N,3) newest depth cloud in odom, if any
    range_m: float = float("nan")  # newest downward range
    onboard_map: Any = None
    # ground truth (simulation only; None on real flights): the oracle flies its offline path on it
    true_position: np.ndarray | None = None
    true_yaw: float | None = None


@dataclass
class Setpoint:
    position: np.ndarray  # (3,) odom frame
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    done: bool = False
    info: dict = field(default_factory=dict)


class Planner(Protocol):
    name: str

    def plan(self, inp: PlannerInput) -> Setpoint: ...


_REGISTRY: dict[str, Callable[..., Planner]] = {}


def register(name: str):
    def deco(factory):
        _REGISTRY[name] = factory
        return factory

    return deco


def planner_names() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def make_planner(name: str, **kw: Any) -> Planner:
    _load_builtin()
    if name not in _REGISTRY:
        raise BadInput(f"unknown planner '{name}'; valid planners: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**kw)


def _load_builtin() -> None:
    from tunnelreport.planner import inspection, oracle, reconstruction, sysid, wall_following  # noqa: F401
