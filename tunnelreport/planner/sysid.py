"""Identification flight: hover at a safe height, then fly the open-loop step schedule per axis.

The planner holds a hover set-point (the MPC flies it); ``schedule()`` gives the open-loop commands
of :func:`tunnelreport.control.sysid.identification_schedule`, which override the MPC while they
last (world.command_schedule). After the schedule the MPC takes over again and hovers.
"""

from __future__ import annotations

import numpy as np

from tunnelreport.planner.base import PlannerInput, Setpoint, register


class SysIdPlanner:
    name = "sysid"

    def __init__(self, height_m: float = 3.0, start_s: float = 5.0, rate_hz: float = 50.0, repeats: int = 1):
        from tunnelreport.control.sysid import identification_schedule

        self.height_m = height_m
        self.start_s = start_s
        self.t, self.cmd, self.labels = identification_schedule(rate_hz=rate_hz, repeats=repeats)
        self._anchor: np.ndarray | None = None
        self._yaw = 0.0

    @property
    def end_s(self) -> float:
        return self.start_s + float(self.t[-1])

    def plan(self, inp: PlannerInput) -> Setpoint:
        if self._anchor is None:
            self._anchor = np.array([inp.position[0], inp.position[1], self.height_m])
            self._yaw = inp.yaw
        return Setpoint(self._anchor.copy(), yaw=self._yaw)

    def schedule(self, t_s: float) -> np.ndarray | None:
        """The open-loop command at flight time ``t_s``, or None outside the schedule."""
        k = t_s - self.start_s
        if k < 0 or k > self.t[-1]:
            return None
        i = int(np.searchsorted(self.t, k, side="right") - 1)
        return self.cmd[max(i, 0)]


@register("sysid")
def _make(limits=None, max_height_m: float | None = None, **kw) -> SysIdPlanner:
    h = 3.0 if limits is None else min(3.0, limits.max_height_m)
    return SysIdPlanner(height_m=h)
