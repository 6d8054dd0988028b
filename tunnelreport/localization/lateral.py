"""Lateral drift correction against a tunnel model: the depth camera's walls pin the estimate across the tunnel.

Visual-inertial odometry drifts sideways too (about 1 cm per metre flown in the simulator, sim/sensors.py),
and a sideways error is what spoils a 3D measurement on the wall: the map of a wall spot is built from the
depth frames that saw it 2-6 s before the inspection image was taken, and in between the estimate has moved
a few cm towards or away from the wall, i.e. 1-2 % of a 2.5 m sensing distance (benchmarks/table6.py). The
rangefinder's z correction cannot see it.

With a model of the tunnel (the simulator's spec, or ``--tunnel`` preset / TOML for a real tunnel), every
depth frame gives an absolute measurement of that error: its points, placed with the estimated pose, should
lie on the model's surface. Per frame:

1. points within ``max_range_m`` (depth noise grows with z^2), at most ``max_points`` of them, are placed with
   the estimated pose (z correction already applied);
2. each point's closest model point and the triangle's normal give a point-to-plane residual; a few
   iteratively re-weighted least-squares steps (Huber weights, gate ``gate_m`` for what the model lacks)
   solve for the translation in the plane across the tunnel (lateral: horizontal and normal to the local
   axis; vertical). The axis direction is left alone: a straight tunnel does not constrain it;
3. the frame's lateral component is accepted when the lateral direction is well constrained (both walls or
   one wall seen by enough points) and it is within ``gate_m`` of the current offset; the offset is the
   median of the last ``window`` accepted samples.

Attitude is not solved for: to a forward-looking depth camera a yaw error and a sideways shift move the
wall points alike (nearly degenerate), and solving for both made the lateral error 5x worse on the Table 6
flight. The translation-only fit takes a slow yaw bias into the offset, as the map's wall points took it.

Only the lateral component is applied; z stays with ``zcorrect`` (range / apriltag), so each correction has
one owner. The correction is as good as the model: a real tunnel's as-built lining departs from its design
profile by cm, which then goes straight into the lateral offset. Pure: no I/O.
``LateralCorrector.update(points_map, origin_map) -> offset`` works online and offline (replay).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from statistics import median
from typing import Any

import numpy as np

from tunnelreport.errors import BadInput

LATERAL_MODES = ("off", "model")


@dataclass(frozen=True)
class LateralCorrectionParams:
    """Filter parameters (lengths in m).

    max_range_m : depth points farther than this from the sensor are not used (noise a z^2).
    min_range_m : nor nearer than this (the drone's own parts, spray).
    max_points : points per frame (evenly subsampled); 400 points give a sub-mm statistical error.
    huber_m : residual scale of the Huber weights (the depth noise at ~4 m).
    gate_m : residuals beyond this are not the model's surface (people, equipment, damage) and get no
        weight; frame samples further than this from the current offset are rejected.
    min_points : at least this many points within the gate.
    min_lateral_info : the lateral direction's information (sum of squared lateral normal components of
        the points within the gate) must reach this: a frame that sees only the floor does not count.
    window : accepted frame samples the offset is the median of (10 Hz depth: 0.5 s).
    iterations : re-weighted least-squares steps (closest points recomputed at each).
    """

    max_range_m: float = 6.0
    min_range_m: float = 0.3
    max_points: int = 400
    huber_m: float = 0.03
    gate_m: float = 0.3
    min_points: int = 50
    min_lateral_info: float = 20.0
    window: int = 5
    iterations: int = 3

    def __post_init__(self) -> None:
        for k in ("max_range_m", "huber_m", "gate_m", "min_lateral_info"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise BadInput(f"lateral correction: {k} must be a positive number, got {v}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise BadInput(f"lateral correction: min_range_m must be in [0, max_range_m), got {self.min_range_m}")
        for k in ("max_points", "min_points", "window", "iterations"):
            if int(getattr(self, k)) < 1:
                raise BadInput(f"lateral correction: {k} must be >= 1, got {getattr(self, k)}")


@dataclass
class LateralStats:
    frames_accepted: int = 0
    frames_rejected: int = 0  # sample beyond the gate from the current offset
    frames_weak: int = 0  # too few points on the model, or the lateral direction not constrained

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class LateralCorrector:
    """Online lateral-offset estimator; ``corrected position = estimated position + offset`` (offset (3,),
    horizontal). ``tunnel`` is a ``geometry.tunnel.Tunnel`` (its mesh is the model surface)."""

    tunnel: Any
    params: LateralCorrectionParams = field(default_factory=LateralCorrectionParams)
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    stats: LateralStats = field(default_factory=LateralStats)

    def __post_init__(self) -> None:
        self._acc: deque[float] = deque(maxlen=self.params.window)
        self.offset = np.asarray(self.offset, float).reshape(3).copy()

    def lateral_axis(self, origin_map: np.ndarray) -> np.ndarray:
        """Horizontal unit vector across the tunnel (the centreline's left normal) nearest ``origin_map``."""
        s, _, _ = self.tunnel.centreline.project(np.asarray(origin_map, float).reshape(1, 3))
        _, _, n = self.tunnel.centreline.frame(s)
        return n[0]

    def measure(self, points_map: np.ndarray, origin_map: np.ndarray, start_m: float = 0.0,
                lat: np.ndarray | None = None) -> tuple[float | None, int, float]:
        """One frame's lateral correction of the placement (m, along ``lat``, default ``lateral_axis``; None if
        not observable), the points on the model and the lateral information (points seen square-on).
        ``points_map`` are placed with the pose to correct; ``start_m`` is where the solve starts (the current
        offset)."""
        p = self.params
        P = np.asarray(points_map, float).reshape(-1, 3)
        o = np.asarray(origin_map, float).reshape(3)
        P = P[np.isfinite(P).all(axis=1)]
        r = np.linalg.norm(P - o, axis=1)
        keep = (r >= p.min_range_m) & (r <= p.max_range_m)
        P, r = P[keep], r[keep]
        if len(P) > p.max_points:
            idx = np.linspace(0, len(P) - 1, p.max_points).round().astype(np.int64)
            P, r = P[idx], r[idx]
        if len(P) < p.min_points:
            return None, len(P), 0.0
        if lat is None:
            lat = self.lateral_axis(o)
        B = np.column_stack([lat, (0.0, 0.0, 1.0)])  # (3, 2): lateral, vertical
        delta = np.array([start_m, 0.0])
        w_range = 1.0 / np.maximum(r, 1.0) ** 2  # depth noise sigma ~ z^2: relative weights
        n_in, info = 0, 0.0
        for _ in range(p.iterations):
            Q = P + B @ delta
            C, N = self.tunnel.closest_points(Q, normals=True)
            res = np.einsum("ij,ij->i", Q - C, N)
            inside = np.abs(res) < p.gate_m
            n_in = int(inside.sum())
            if n_in < p.min_points:
                return None, n_in, 0.0
            J = N[inside] @ B  # (n, 2): d residual / d delta
            info = float(np.sum(J[:, 0] ** 2))  # lateral information, in points seen square-on
            if info < p.min_lateral_info:
                return None, n_in, info
            a = np.abs(res[inside])
            w = w_range[inside] * np.where(a <= p.huber_m, 1.0, p.huber_m / np.maximum(a, 1e-12))
            H = (J * w[:, None]).T @ J
            if np.linalg.cond(H) > 1e8:
                return None, n_in, info
            step = -np.linalg.solve(H, (J * w[:, None]).T @ res[inside])
            delta = delta + step
            if float(np.abs(step).max()) < 1e-5:
                break
        return float(delta[0]), n_in, info

    def update(self, points_map: np.ndarray, origin_map: np.ndarray) -> np.ndarray:
        """Feed one depth frame placed with the estimated pose *without* the lateral offset; returns the
        offset (3,) to add to the estimated position."""
        lat = self.lateral_axis(origin_map)
        cur = float(self.offset @ lat)
        d, _, _ = self.measure(points_map, origin_map, cur, lat)
        if d is None:
            self.stats.frames_weak += 1
            return self.offset
        if self._acc and abs(d - cur) > self.params.gate_m:
            self.stats.frames_rejected += 1
            return self.offset
        self.stats.frames_accepted += 1
        self._acc.append(d)
        self.offset = median(self._acc) * lat
        return self.offset

