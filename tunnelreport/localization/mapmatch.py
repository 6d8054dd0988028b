"""Horizontal drift correction by matching each depth cloud against the onboard map (scan-to-map).

Visual-inertial odometry drifts sideways (sim/sensors.py: 2 cm per sqrt(m) plus the yaw error's share). A
flight that comes back to a wall it mapped earlier then maps it again as a second, offset layer: the
planner takes that layer for new surface and inspects it again (docs/metrics.md, "odometry"). ``MapMatcher``
keeps the estimate on the map instead. Before a depth cloud is integrated, an even stride of its points
in range (``max_points`` to twice that), moved into the map with the current estimate, is paired with
the map's local plane at each point: the centroid and normal of the occupied voxels with at least
``min_hits`` hits in the 5 x 5 x 5 voxels around the point (``mapping.surface_planes``). One robust
(Huber) Gauss-Newton step of point-to-plane alignment in x, y and yaw (about the sensor) gives the
correction. It is composed into the map <- odom transform (REP 105's ``map -> odom``) and applied to the
cloud and to every pose after it, until the next cloud.

- Only directions the clouds constrain are corrected: translation is solved along the eigen-directions
  of the normal matrix's x / y block whose eigenvalue is at least ``degenerate_ratio`` of the largest. In
  a straight tunnel the walls say nothing about the position along the axis, so that component stays with
  the odometry instead of following the map's quantisation.
- z is left to ``zcorrect.py`` (the rangefinder); roll and pitch come from the IMU.
- Yaw matters most: a yaw error turns every metre flown along the tunnel into sideways drift (5 deg: 9 cm
  per metre), and a wall patch in front of the camera hardly constrains it. So a yaw step is taken only
  when the cloud carries yaw information of its own (the Schur complement of yaw in the normal matrix, per
  pair, in ``lever_m`` units, >= ``yaw_min_info``), and only ``yaw_gain`` of it (a low-pass over clouds).
  Taken in full at every cloud, the estimated yaw wandered by +-2 deg in seed 8's first 300 s; not
  estimated at all, seed 0 (raw yaw error 5 deg) drifted 1.1 m sideways while flying 15 m along the arch
  with no wall in view and hit it at 607 s.
- ``min_hits`` keeps the matcher from following a layer it is itself building: a voxel needs hits from
  three clouds before it is a target.
- New surface has no plane within ``radius_m`` and gives no pair; a step is taken only with ``min_pairs``
  pairs on walls (normals within 60 deg of horizontal) and is clipped to ``max_step_m`` (the drift between
  two clouds 0.1 s apart is millimetres).

The voxel centres quantise the target: at equilibrium the estimate sits within half a voxel of where the
walls were first mapped, which is what keeps the map single-layered. Pure and deterministic (no threads):
the simulator runs it online and replay recomputes it from the logged clouds, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import rot_z

MAPMATCH_MODES = ("on", "off")


@dataclass(frozen=True)
class MapMatchParams:
    """Scan-to-map matching parameters (lengths in m).

    max_points : the stride through a cloud's points in range is len // max_points, which leaves between
        max_points and twice that (all of them when there are fewer).
    min_range_m, max_range_m : points nearer or farther than this from the sensor are not used.
    radius_m : a point pairs with the map's local plane only if it is at most this far from it.
    huber_m : Huber threshold of the point-to-plane residual.
    min_pairs : wall pairs (normal within 60 deg of horizontal) needed for a step.
    degenerate_ratio : translation moves only along eigenvectors of the normal matrix's x / y block whose
        eigenvalue is at least this fraction of the largest.
    lever_m : length that converts yaw (rad) to metres in the yaw information and the damping.
    damping : Levenberg damping, as a fraction of the largest eigenvalue.
    max_step_m, max_step_deg : clip of one step.
    estimate_yaw : also correct yaw (see the module doc).
    yaw_gain, yaw_min_info : fraction of the yaw step taken, and the yaw information (Schur complement per
        wall pair, lever units) below which yaw is left alone.
    plane_half, min_hits, max_flat : the local plane (``mapping.surface_planes``): (2 half + 1)^3 voxels, hits
        per voxel, flatness (smallest / middle eigenvalue of the voxel scatter).
    """

    max_points: int = 600
    min_range_m: float = 0.5
    max_range_m: float = 6.0
    radius_m: float = 0.3
    huber_m: float = 0.1
    min_pairs: int = 60
    degenerate_ratio: float = 0.2
    lever_m: float = 2.0
    damping: float = 0.01
    max_step_m: float = 0.05
    max_step_deg: float = 0.3
    estimate_yaw: bool = True
    yaw_gain: float = 0.2
    yaw_min_info: float = 0.1
    plane_half: int = 2
    min_hits: int = 3
    max_flat: float = 0.3

    def __post_init__(self) -> None:
        pos = {"min_range_m": self.min_range_m, "max_range_m": self.max_range_m, "radius_m": self.radius_m,
               "huber_m": self.huber_m, "lever_m": self.lever_m, "max_step_m": self.max_step_m,
               "max_step_deg": self.max_step_deg}
        for k, v in pos.items():
            if not (math.isfinite(v) and v > 0.0):
                raise BadInput(f"MapMatchParams.{k} must be a finite number > 0, got {v!r}")
        if self.max_range_m <= self.min_range_m:
            raise BadInput("MapMatchParams: max_range_m must be > min_range_m")
        if self.max_points < 3 or self.min_pairs < 3:
            raise BadInput("MapMatchParams: max_points and min_pairs must be >= 3")
        if not (0.0 <= self.degenerate_ratio < 1.0 and 0.0 <= self.damping < 1.0):
            raise BadInput("MapMatchParams: degenerate_ratio and damping must be in [0, 1)")


@dataclass
class MatchStep:
    """One cloud's outcome: the step (dx, dy m, dyaw rad) taken (zeros if skipped), pairs used, and
    why it was skipped (empty if applied)."""

    step: tuple[float, float, float]
    pairs: int
    skipped: str = ""


class MapMatcher:
    """The map <- odom correction (x, y, yaw) kept on the onboard map; see the module doc.

    ``T`` is the 4x4 map_from_odom transform (rotation about z, translation in x, y). ``correct(T_odom)``
    applies it to a 4x4 pose; ``update(vmap, points_sensor, T_map_from_sensor)`` matches one cloud whose
    sensor pose already includes the current correction and composes the step into ``T``.
    """

    def __init__(self, params: MapMatchParams | None = None) -> None:
        self.p = params or MapMatchParams()
        self.T = np.eye(4)
        self.yaw = 0.0
        self.updates = 0
        self.skipped = 0
        self.pairs_total = 0

    def correct(self, T_odom: np.ndarray) -> np.ndarray:
        return self.T @ T_odom

    def correct_point(self, p: np.ndarray) -> np.ndarray:
        return self.T[:3, :3] @ np.asarray(p, float) + self.T[:3, 3]

    def correct_vector(self, v: np.ndarray) -> np.ndarray:
        return self.T[:3, :3] @ np.asarray(v, float)

    def _sample(self, points_sensor: np.ndarray) -> np.ndarray:
        pts = np.asarray(points_sensor)
        n = len(pts)
        if n == 0:
            return np.zeros((0, 3))
        # the points in range first (far-clip / no-return points are often most of a frame), then an even stride
        s = pts.astype(np.float64)
        r2 = np.einsum("ij,ij->i", s, s)
        s = s[np.isfinite(r2) & (r2 >= self.p.min_range_m ** 2) & (r2 <= self.p.max_range_m ** 2)]
        return s[:: max(1, len(s) // self.p.max_points)]

    def solve(self, vmap, points_world: np.ndarray, origin: np.ndarray) -> MatchStep:
        """The step (not applied) for world points of one cloud taken from ``origin``."""
        from tunnelreport.mapping.voxel_map import surface_planes

        p = self.p
        if len(points_world) == 0:
            return MatchStep((0.0, 0.0, 0.0), 0, "no points")
        found, q, n = surface_planes(vmap, points_world, p.plane_half, p.min_hits, p.max_flat)
        P, Q, N = points_world[found], q[found], n[found]
        r = np.einsum("ij,ij->i", N, P - Q)  # signed point-to-plane distances
        near = np.abs(r) <= p.radius_m
        P, Q, N, r = P[near], Q[near], N[near], r[near]
        k = int((np.hypot(N[:, 0], N[:, 1]) >= 0.5).sum())  # wall pairs
        if k < p.min_pairs:
            return MatchStep((0.0, 0.0, 0.0), k, "too few wall pairs")
        a = P - np.asarray(origin, float)
        J = np.column_stack([N[:, 0], N[:, 1], (N[:, 1] * a[:, 0] - N[:, 0] * a[:, 1]) / p.lever_m])
        w = np.minimum(1.0, p.huber_m / np.maximum(np.abs(r), 1e-12))
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        # translation: only the directions the walls constrain (eigen-directions of the x / y block above
        # degenerate_ratio of the largest); along a straight tunnel's axis there is none
        evt, Vt = np.linalg.eigh(H[:2, :2])
        lam = float(evt[-1])
        if not lam > 0.0:
            return MatchStep((0.0, 0.0, 0.0), k, "degenerate")
        cols = [np.array([Vt[0, i], Vt[1, i], 0.0]) for i in range(2) if evt[i] >= p.degenerate_ratio * lam]
        use_yaw = False
        if p.estimate_yaw:
            # yaw only with enough information of its own (Schur complement, per wall pair, lever units): a
            # cloud of a wall patch in front of the camera hardly sees yaw
            Htt = H[:2, :2] + p.damping * lam * np.eye(2)
            info = float(H[2, 2] - H[2, :2] @ np.linalg.solve(Htt, H[:2, 2])) / k
            use_yaw = info >= p.yaw_min_info
            if use_yaw:
                cols.append(np.array([0.0, 0.0, 1.0]))
        B = np.column_stack(cols)
        c = -np.linalg.solve(B.T @ H @ B + p.damping * lam * np.eye(B.shape[1]), B.T @ g)
        d = B @ c
        dx, dy = float(d[0]), float(d[1])
        dyaw = float(d[2]) / p.lever_m * p.yaw_gain if use_yaw else 0.0  # low-passed over clouds
        t = math.hypot(dx, dy)
        if t > p.max_step_m:
            dx, dy = dx * p.max_step_m / t, dy * p.max_step_m / t
        lim = math.radians(p.max_step_deg)
        dyaw = max(-lim, min(lim, dyaw))
        return MatchStep((dx, dy, dyaw), k)

    def update(self, vmap, points_sensor: np.ndarray, T_map_from_sensor: np.ndarray) -> MatchStep:
        """Match one cloud (sensor frame; its pose includes the current correction) and apply the step."""
        s = self._sample(points_sensor)
        T = np.asarray(T_map_from_sensor, float)
        pw = s @ T[:3, :3].T + T[:3, 3]
        st = self.solve(vmap, pw, T[:3, 3])
        if st.skipped:
            self.skipped += 1
            return st
        dx, dy, dyaw = st.step
        o = T[:3, 3]
        D = np.eye(4)
        D[:3, :3] = rot_z(dyaw)
        D[:3, 3] = o - D[:3, :3] @ o + (dx, dy, 0.0)  # z: o_z - o_z = 0 exactly
        self.T = D @ self.T
        self.yaw += dyaw
        self.updates += 1
        self.pairs_total += st.pairs
        return st

    def stats(self) -> dict[str, float]:
        return {"updates": self.updates, "skipped": self.skipped, "x_m": float(self.T[0, 3]),
                "y_m": float(self.T[1, 3]), "yaw_deg": math.degrees(self.yaw),
                "mean_pairs": self.pairs_total / self.updates if self.updates else 0.0}
