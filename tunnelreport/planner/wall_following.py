"""Constant-height wall following (the paper's first baseline, Table 4).

The planner keeps a short buffer of recent depth points (odom frame), fits the wall on the chosen
side of the direction of travel as a line in the horizontal plane from the points near the vehicle
(so it follows the tunnel's curvature), and flies a carrot ``lookahead_m`` ahead along that line at
``distance_to_wall_m`` from it and ``height_m`` above the take-off floor, facing along the wall so
the side cameras look at it. The operator's geofence is the section [0, extent_m] along the tunnel
from take-off (e.g. the surveyed section length): at its far end it turns round and follows the
opposite wall back, and turns again ``return_margin_m`` before the take-off point (so carrot and
momentum never carry it out of the section through an open portal).

Table 4 (paper): distance to wall 1.12 / 1.87 / 2.62 m and height 5.0 / 4.5 / 4.5 m for
d_sensed = 1.5 / 2.5 / 3.5 m.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tunnelreport.planner.base import Limits, PlannerInput, Setpoint, register

# Table 4 of the paper: d_sensed -> (distance to wall, height)
TABLE4 = {1.5: (1.12, 5.0), 2.5: (1.87, 4.5), 3.5: (2.62, 4.5)}


def table4_for(d_sensed: float) -> tuple[float, float]:
    """Table 4's (distance to wall, height) for the nearest scenario; other d_sensed scale 0.75x."""
    for k, v in TABLE4.items():
        if abs(k - d_sensed) < 1e-6:
            return v
    return (0.75 * d_sensed, 4.5)


@dataclass(frozen=True)
class WallFollowingParams:
    distance_to_wall_m: float = 1.87
    height_m: float = 4.5
    side: Literal["right", "left"] = "right"
    cruise_speed_m_s: float = 1.0
    lookahead_m: float = 2.0
    extent_m: float = 150.0  # length of the section to inspect, from take-off along the tunnel
    return_margin_m: float = 3.0  # turn this far before take-off on the way back
    # the geofence lives in the drifting odometry frame: both ends shrink by this much per metre flown
    # (twice the default odometry drift of ~0.5 % of the distance travelled)
    drift_margin_per_m: float = 0.01
    buffer_s: float = 3.0
    fit_window_m: float = 6.0
    band_m: float = 1.5  # height band around the flight height used for the wall fit


class WallFollowing:
    name = "wall-following"

    def __init__(self, params: WallFollowingParams | None = None, limits: Limits | None = None,
                 axis_yaw: float = 0.0, **_: object):
        self.p = params or WallFollowingParams()
        self.limits = limits or Limits()
        self.travel_yaw = axis_yaw  # current direction of travel along the tunnel
        self.side = 1.0 if self.p.side == "left" else -1.0  # +1: wall on the left (+y of travel)
        self.phase = "climb"
        self.progress_m = 0.0  # signed position along the section: 0 at take-off, extent_m at the far end
        self.direction = 1.0  # +1 away from take-off, -1 back towards it
        self.odometer_m = 0.0
        self.turns = 0
        self._buf: deque[tuple[int, np.ndarray]] = deque()
        self._last_pos: np.ndarray | None = None
        self._wall: tuple[np.ndarray, np.ndarray, float] | None = None  # point, direction, fit rms
        self._anchor: np.ndarray | None = None

    # -- perception ---------------------------------------------------------------------------
    def _add_points(self, stamp_ns: int, pts: np.ndarray | None) -> None:
        if pts is not None and len(pts):
            keep = pts[:: max(1, len(pts) // 400)]
            self._buf.append((stamp_ns, np.asarray(keep, float)))
        horizon = int(self.p.buffer_s * 1e9)
        while self._buf and self._buf[0][0] < stamp_ns - horizon:
            self._buf.popleft()

    def fit_wall(self, position: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Line fit (point, unit direction along travel, rms) of the wall on the chosen side."""
        if not self._buf:
            return None
        P = np.vstack([b[1] for b in self._buf])
        if len(P) > 1500:  # plenty for a line fit; bounds the cost per call
            P = P[:: len(P) // 1500 + 1]
        t = np.array([math.cos(self.travel_yaw), math.sin(self.travel_yaw)])
        n = np.array([-t[1], t[0]])  # left of travel
        rel = P[:, :2] - position[:2]
        along = rel @ t
        lateral = rel @ n * self.side  # > 0 on the chosen side
        m = ((np.abs(P[:, 2] - self.p.height_m) < self.p.band_m) & (np.abs(along) < self.p.fit_window_m)
             & (lateral > 0.3) & (lateral < 8.0))
        if m.sum() < 20:
            return None
        Q = P[m, :2]
        # keep the points closest to the vehicle laterally in each along-bin (the wall, not clutter)
        c = Q.mean(axis=0)
        _, _, Vt = np.linalg.svd(Q - c, full_matrices=False)
        d = Vt[0]
        if d @ t < 0:
            d = -d
        if abs(d @ t) < math.cos(math.radians(35)):  # not a wall along the tunnel (e.g. an end wall)
            return None
        resid = (Q - c) @ np.array([-d[1], d[0]])
        rms = float(np.sqrt(np.mean(resid**2)))
        return c, d, rms

    # -- planning -----------------------------------------------------------------------------
    def plan(self, inp: PlannerInput) -> Setpoint:
        p = inp.position
        self._add_points(inp.stamp_ns, inp.depth_points_odom)
        if self._last_pos is not None and self.phase == "follow":
            self.odometer_m += float(np.linalg.norm(p - self._last_pos))
            self.progress_m += self.direction * float((p[:2] - self._last_pos[:2]) @ np.array(
                [math.cos(self.travel_yaw), math.sin(self.travel_yaw)]))
        self._last_pos = p.copy()
        if self._anchor is None:
            self._anchor = p.copy()
        h = min(self.p.height_m, self.limits.max_height_m)
        t = np.array([math.cos(self.travel_yaw), math.sin(self.travel_yaw), 0.0])
        if self.phase == "climb":
            if abs(p[2] - h) < 0.3:
                self.phase = "seek"
            return Setpoint(np.array([self._anchor[0], self._anchor[1], h]), yaw=self.travel_yaw,
                            info={"phase": self.phase})
        wall = self.fit_wall(p)
        if wall is not None:
            self._wall = wall
        if self.phase == "seek":
            if self._wall is not None:
                self.phase = "follow"
            else:  # face the wall side so the depth camera sees it
                face = self.travel_yaw + self.side * math.pi / 2
                return Setpoint(np.array([self._anchor[0], self._anchor[1], h]), yaw=face,
                                info={"phase": self.phase})
        slack = self.p.drift_margin_per_m * self.odometer_m
        at_end = (self.direction > 0 and self.progress_m >= self.p.extent_m - slack) or (
            self.direction < 0 and self.progress_m <= self.p.return_margin_m + slack)
        if at_end:
            self.travel_yaw = math.atan2(-t[1], -t[0])
            self.side = self.side  # same side of travel = the opposite wall
            self.direction = -self.direction
            self.turns += 1
            self._buf.clear()
            self._wall = None
            self.phase = "seek"
            self._anchor = p.copy()
            return Setpoint(np.array([p[0], p[1], h]), yaw=self.travel_yaw, info={"phase": "turn"})
        if self._wall is None:
            carrot = p + t * self.p.lookahead_m
            return Setpoint(np.array([carrot[0], carrot[1], h]), t * self.p.cruise_speed_m_s,
                            yaw=self.travel_yaw, info={"phase": self.phase})
        c, d, _ = self._wall
        inward = -self.side * np.array([-d[1], d[0]])  # from the wall towards the tunnel interior
        foot = c + ((p[:2] - c) @ d) * d
        target = foot + d * self.p.lookahead_m + inward * self.p.distance_to_wall_m
        self.travel_yaw = math.atan2(d[1], d[0])
        v = np.array([d[0], d[1], 0.0]) * min(self.p.cruise_speed_m_s, self.limits.v_max_m_s)
        return Setpoint(np.array([target[0], target[1], h]), v, yaw=self.travel_yaw,
                        info={"phase": "follow", "wall_distance_m": float(abs((p[:2] - c) @ inward))})


@register("wall-following")
def _make(d_sensed: float = 2.5, limits: Limits | None = None, extent_m: float = 150.0,
          axis_yaw: float = 0.0, **kw: object) -> WallFollowing:
    dist, height = table4_for(d_sensed)
    lim = limits or Limits()
    params = WallFollowingParams(distance_to_wall_m=max(dist, 0.0), height_m=min(height, lim.max_height_m),
                                 cruise_speed_m_s=min(1.0, lim.v_max_m_s), extent_m=extent_m)
    return WallFollowing(params, lim, axis_yaw=axis_yaw)
