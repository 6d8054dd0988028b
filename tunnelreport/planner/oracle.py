"""Oracle: an offline coverage path at the ideal distance, planned on the true tunnel (an upper bound).

The oracle knows the whole tunnel (``tunnel=``, a :class:`~tunnelreport.geometry.tunnel.Tunnel`) and
plans, before take-off, a lawnmower over the lining (walls and arch; never the floor): passes along the
tunnel at a fixed cross-section position, each at ``standoff = standoff_factor * d_sensed`` from the
lining along its inward normal (0.75 like the paper's Table 4, 1.12 / 1.87 / 2.62 m for 1.5 / 2.5 /
3.5 m), stacked around the profile so that neighbouring passes' camera footprints overlap by
``overlap``: the spacing along the profile is ``(1 - overlap) * 2 * standoff * tan(vfov / 2)`` with the
narrowest vertical FOV of the side / up cameras (Basler 65 deg). Passes start on the right wall near the
wall-following height, go over the crown to the base of the left wall and finish with the lower
right-wall passes, alternating direction (boustrophedon) and always
facing the direction of travel, so the forward depth camera maps the lining before the side cameras see
it (only mapped voxels count as sensed, docs/metrics.md).

It flies the path with a carrot ``lookahead_m`` ahead and a feed-forward velocity, slowing before
corners. It is an oracle in pose too: in simulation it tracks its progress on the true pose and hands
the MPC (which runs on the odometry, like every planner's) the carrot moved into the odometry frame by
the current drift. Without that it would fly its map-frame path blind: the odometry's heading random walk
puts the estimate metres off after a few hundred metres (a collision with the wall at 414 m in rome-sim),
and a ceiling that crashes is no ceiling. Its captures are still marked on the onboard map from the
drifting estimate, as everyone's. On a real flight (no ground truth) it falls back to the estimate. It is
not a proof of optimality: it is the coverage a planner that knew the tunnel would reasonably fly, the
denominator of ``oracle_ratio``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.planner.base import Limits, PlannerInput, Setpoint, register


@dataclass(frozen=True)
class OracleParams:
    """Coverage-path parameters (lengths in m, speeds in m/s).

    standoff_factor : standoff = factor * d_sensed (Table 4 uses 0.75).
    overlap : fraction of a camera footprint shared by neighbouring passes.
    vfov_deg : footprint angle across the passes (the narrowest side/up camera, Basler 65 deg, Table 1).
    speed_m_s : cruise speed (clipped to the flight limit).
    lookahead_m : carrot distance along the path.
    waypoint_step_m : chainage step of the pass polylines.
    min_height_m : lowest flight height above the floor; min_clearance_m : lowest distance to the lining.
    end_margin_m : distance kept from the far end of the section.
    corner_slow_m : the speed ramps down over this distance before a corner (to 30 %).
    first_pass_height_m : the first pass is the right-wall pass nearest this height (Table 4's 4.5-5 m).
    """

    standoff_factor: float = 0.75
    overlap: float = 0.2
    vfov_deg: float = 65.0
    speed_m_s: float = 2.0
    lookahead_m: float = 2.0
    waypoint_step_m: float = 1.0
    min_height_m: float = 1.0
    min_clearance_m: float = 1.05
    end_margin_m: float = 2.0
    corner_slow_m: float = 3.0
    first_pass_height_m: float = 4.75


def _profile_lining(tunnel) -> tuple[np.ndarray, np.ndarray]:
    """Lining part of the profile (walls and arch): ring coordinates (M,) and (y_l, z_l) vertices (M, 2)."""
    from tunnelreport.geometry.tunnel import Region

    pr = tunnel.profile
    u = np.append(pr.u, pr.perimeter)
    yz = np.vstack([pr.yz, pr.yz[:1]])
    lining = np.isin(pr.region, [int(Region.WALL), int(Region.CEILING)])
    idx = np.flatnonzero(lining)
    if idx.size == 0:
        raise BadInput(f"oracle: tunnel '{tunnel.spec.name}' has no wall or ceiling in its profile")
    lo, hi = idx.min(), idx.max() + 1
    return u[lo: hi + 1], yz[lo: hi + 1]


def pass_positions(tunnel, d_sensed: float, params: OracleParams | None = None,
                   max_height_m: float = 100.0) -> np.ndarray:
    """(P, 2) cross-section positions (y_l, z_l) of the passes, in profile order (right wall -> left wall)."""
    p = params or OracleParams()
    u, yz = _profile_lining(tunnel)
    standoff = p.standoff_factor * d_sensed
    span = 2.0 * standoff * math.tan(math.radians(p.vfov_deg) / 2.0)
    du = max(0.05, (1.0 - p.overlap) * span)
    n = max(1, int(math.ceil((u[-1] - u[0]) / du)))
    targets = u[0] + (np.arange(n) + 0.5) * (u[-1] - u[0]) / n
    pr = tunnel.profile
    closed = np.vstack([pr.yz, pr.yz[:1]])
    out: list[np.ndarray] = []
    for t in targets:
        k = int(np.clip(np.searchsorted(u, t, side="right") - 1, 0, len(u) - 2))
        a, b = yz[k], yz[k + 1]
        f = (t - u[k]) / max(u[k + 1] - u[k], 1e-12)
        s = a + f * (b - a)
        tang = (b - a) / max(np.linalg.norm(b - a), 1e-12)
        normal = np.array([tang[1], -tang[0]])  # inward for a profile ordered right wall -> crown -> left
        q = s + standoff * normal
        q[1] = float(np.clip(q[1], p.min_height_m, max_height_m))
        # keep the collision clearance to the whole profile (floor included)
        for _ in range(20):
            d, foot = _dist_to_polyline(q, closed)
            if d >= p.min_clearance_m:
                break
            away = (q - foot) / max(d, 1e-9)
            q = q + (p.min_clearance_m - d + 1e-3) * away
            q[1] = float(np.clip(q[1], p.min_height_m, max_height_m))
        if not out or np.linalg.norm(q - out[-1]) > 0.3:
            out.append(q)
    return np.array(out)


def _dist_to_polyline(q: np.ndarray, closed: np.ndarray) -> tuple[float, np.ndarray]:
    a, b = closed[:-1], closed[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", q - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    foot = a + t[:, None] * ab
    d = np.linalg.norm(foot - q, axis=1)
    i = int(np.argmin(d))
    return float(d[i]), foot[i]


def coverage_path(tunnel, d_sensed: float, s_start: float, s_end: float, params: OracleParams | None = None,
                  max_height_m: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """The lawnmower in the map frame: waypoints (W, 3) and the yaw (W,) to hold on the way to each."""
    p = params or OracleParams()
    pos = pass_positions(tunnel, d_sensed, p, max_height_m)
    n = max(2, int(math.ceil(abs(s_end - s_start) / p.waypoint_step_m)) + 1)
    s_fwd = np.linspace(s_start, s_end, n)
    c, t, nl = tunnel.centreline.frame(s_fwd)
    heading = np.arctan2(t[:, 1], t[:, 0])
    # start with the right-wall pass nearest the wall-following height (Table 4: 4.5-5 m; the most surface
    # per metre early on), go on over the crown and down the left wall, then do the lower right-wall passes
    right = np.flatnonzero(pos[:, 0] < 0)
    k0 = int(right[np.argmin(np.abs(pos[right, 1] - p.first_pass_height_m))]) if right.size else 0
    order = list(range(k0, len(pos))) + list(range(k0 - 1, -1, -1))
    pts, yaws = [], []
    for n, k in enumerate(order):
        y_l, z_l = pos[k]
        fwd = n % 2 == 0
        sl = slice(None) if fwd else slice(None, None, -1)
        P = c[sl] + y_l * nl[sl] + np.array([0.0, 0.0, z_l])
        yw = heading[sl] if fwd else np.arctan2(np.sin(heading[sl] + math.pi), np.cos(heading[sl] + math.pi))
        pts.append(P)
        yaws.append(yw)
    return np.vstack(pts), np.concatenate(yaws)


class OraclePlanner:
    """Flies :func:`coverage_path` (see module docstring)."""

    name = "oracle"
    uses_ground_truth = True  # the closed loop passes the true pose (PlannerInput.true_position / true_yaw)

    def __init__(self, tunnel, d_sensed: float = 2.5, limits: Limits | None = None, extent_m: float = 150.0,
                 params: OracleParams | None = None):
        if tunnel is None:
            raise BadInput("planner 'oracle' needs the true tunnel (tunnel=...); the simulator passes it")
        self.tunnel = tunnel
        self.d_sensed = float(d_sensed)
        self.limits = limits or Limits()
        self.extent_m = float(extent_m)
        self.p = params or OracleParams()
        self.path: np.ndarray | None = None
        self.yaws: np.ndarray | None = None
        self.arc: np.ndarray | None = None
        self.corners: np.ndarray | None = None
        self.sigma = 0.0
        self.finished = False

    def _build(self, p0: np.ndarray, yaw0: float) -> None:
        s0 = float(self.tunnel.local_coordinates(p0.reshape(1, 3))[0][0])
        s1 = min(self.tunnel.length - self.p.end_margin_m, s0 + self.extent_m)
        if s1 <= s0 + 1.0:
            raise BadInput(f"oracle: no room to fly from chainage {s0:.1f} m "
                           f"(tunnel length {self.tunnel.length:.1f} m)")
        pts, yaws = coverage_path(self.tunnel, self.d_sensed, s0, s1, self.p, self.limits.max_height_m)
        self.path = np.vstack([p0, pts])
        self.yaws = np.concatenate([[yaws[0]], yaws])
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(seg)])
        d = np.diff(self.path, axis=0)
        u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        turn = np.einsum("ij,ij->i", u[:-1], u[1:]) < math.cos(math.radians(30))
        self.corners = self.arc[1:-1][turn]

    def _point_at(self, sigma: float) -> tuple[np.ndarray, int]:
        arc, P = self.arc, self.path
        sigma = float(np.clip(sigma, 0.0, arc[-1]))
        i = int(np.clip(np.searchsorted(arc, sigma, side="right") - 1, 0, len(arc) - 2))
        f = (sigma - arc[i]) / max(arc[i + 1] - arc[i], 1e-12)
        return P[i] + f * (P[i + 1] - P[i]), i

    def plan(self, inp: PlannerInput) -> Setpoint:
        """Progress and carrot on the true pose when given, then moved into the odometry frame."""
        sp = self._plan_map(inp if inp.true_position is None else PlannerInput(
            inp.stamp_ns, np.asarray(inp.true_position, float), float(inp.true_yaw), inp.velocity))
        if inp.true_position is None:
            return sp
        dpsi = float(inp.yaw) - float(inp.true_yaw)  # odom yaw error; odom_from_map ~ Rz(dpsi) about the vehicle
        c, s = math.cos(dpsi), math.sin(dpsi)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pos = np.asarray(inp.position, float) + Rz @ (sp.position - np.asarray(inp.true_position, float))
        return Setpoint(pos, Rz @ sp.velocity, float(sp.yaw) + dpsi, done=sp.done, info=sp.info)

    def _plan_map(self, inp: PlannerInput) -> Setpoint:
        p = np.asarray(inp.position, float)
        if self.path is None:
            self._build(p, inp.yaw)
        arc, P = self.arc, self.path
        # progress: project on the segments within a window ahead of the current progress
        i0 = int(np.clip(np.searchsorted(arc, self.sigma - 0.5) - 1, 0, len(arc) - 2))
        i1 = int(np.clip(np.searchsorted(arc, self.sigma + 3.0) + 1, i0 + 1, len(arc) - 1))
        a, b = P[i0:i1], P[i0 + 1: i1 + 1]
        ab = b - a
        L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / L2, 0, 1)
        d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
        j = int(np.argmin(d))
        self.sigma = max(self.sigma, float(arc[i0 + j] + t[j] * math.sqrt(L2[j])))
        if self.sigma >= arc[-1] - 0.3:
            self.finished = True
        carrot, ic = self._point_at(self.sigma + self.p.lookahead_m)
        _, i_here = self._point_at(self.sigma)
        seg = P[i_here + 1] - P[i_here]
        v_dir = seg / max(np.linalg.norm(seg), 1e-12)
        speed = min(self.p.speed_m_s, self.limits.v_max_m_s)
        ahead = self.corners[self.corners > self.sigma] if self.corners is not None else np.zeros(0)
        if ahead.size:
            speed *= float(np.clip((ahead[0] - self.sigma) / self.p.corner_slow_m, 0.3, 1.0))
        if self.finished:
            return Setpoint(P[-1].copy(), np.zeros(3), float(self.yaws[-1]), done=True,
                            info={"phase": "finished"})
        carrot[2] = min(carrot[2], self.limits.max_height_m)
        return Setpoint(carrot, v_dir * speed, float(self.yaws[ic + 1]),
                        info={"phase": "cover", "progress_m": round(self.sigma, 2)})

    def stats(self) -> dict:
        return {"oracle_path_m": float(self.arc[-1]) if self.arc is not None else None,
                "oracle_progress_m": round(self.sigma, 2), "oracle_finished": bool(self.finished)}


@register("oracle")
def _make(d_sensed: float = 2.5, limits: Limits | None = None, extent_m: float = 150.0, tunnel=None,
          **kw) -> OraclePlanner:
    return OraclePlanner(tunnel, d_sensed, limits, extent_m)
