"""Vertical drift correction: the downward rangefinder over flat floor, floor AprilTags over uneven floor.

Visual-inertial odometry drifts in z by about 0.4 % of the distance travelled (sim/sensors.py). Two
absolute height references fix it:

- ``range``: the downward rangefinder reading, pushed through the *estimated* pose, gives an estimated
  floor height; the floor level is learnt at take-off (where odom == map), so the difference is the z
  offset of the estimate. Readings over benches, rails or bumps disagree with the current offset by far
  more than the drift can grow between two readings; an innovation gate and a median over the accepted
  samples reject them, and a local-roughness test (median absolute deviation of recent samples) stops
  updates over uneven floor.
- ``apriltag``: a floor tag (36h11) detected in the forward depth camera's IR image, its pose from
  solvePnP, moved into the map with the estimated pose, against the tag's surveyed position (the
  tunnel specification): the z difference is the offset, independent of the floor's shape.

Pure: no I/O. ``ZCorrector.update(message, T_map_from_base_est) -> offset_m`` works online (the
simulator, one call per range reading or detection) and offline (replay).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from statistics import median
from typing import Literal

import numpy as np

from tunnelreport import messages as M
from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import quat_xyzw_z_row

Z_MODES = ("range", "apriltag", "off")


@dataclass(frozen=True)
class ZCorrectionParams:
    """Filter parameters (lengths in m).

    mode : ``range`` | ``apriltag`` | ``off``.
    ref_samples : accepted range readings whose median fixes the floor level at take-off.
    gate_m : a range sample (implied offset) further than this from the current offset is rejected; the
        drift grows by ~0.4 % of the distance, i.e. mm between readings at 50 Hz, so 0.15 m only lets
        real floor through (a bench is 1.2 m, the italy-real floor bumps are +-0.05 m and are caught by
        ``rough_mad_m``).
    window : accepted samples the offset is the median of (range: 0.5 s at 50 Hz).
    rough_window : recent samples (accepted or not) the roughness test looks at.
    rough_mad_m : above this median absolute deviation of the recent samples the floor is uneven and
        range readings do not update the offset (the Evo's 2 cm noise gives a MAD of ~1.3 cm).
    max_tilt_rad : readings with the beam more than this from vertical are ignored.
    tag_gate_m : tag samples further than this from the current offset are rejected (false detections).
    tag_window : tag samples the tag offset is the median of.
    tag_max_range_m : detections farther than this from the camera are ignored (pose too noisy).
    """

    mode: Literal["range", "apriltag", "off"] = "range"
    ref_samples: int = 10
    gate_m: float = 0.15
    window: int = 25
    rough_window: int = 15
    rough_mad_m: float = 0.025
    max_tilt_rad: float = 0.2
    tag_gate_m: float = 0.5
    tag_window: int = 5
    tag_max_range_m: float = 6.0

    def __post_init__(self) -> None:
        if self.mode not in Z_MODES:
            raise BadInput(f"z correction mode must be one of {', '.join(Z_MODES)}, got {self.mode!r}")


@dataclass
class ZCorrectorStats:
    range_accepted: int = 0
    range_rejected: int = 0
    range_rough: int = 0
    tag_accepted: int = 0
    tag_rejected: int = 0
    tag_unknown_id: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class ZCorrector:
    """Online z-offset estimator; ``corrected z = estimated z + offset_m``.

    Parameters
    ----------
    params : ZCorrectionParams.
    T_base_from_rangefinder : (4, 4) mount of the rangefinder link (beam along its +x).
    T_base_from_frame : optical frames by name (``front_optical_frame``, ``depth_optical_frame``) -> (4, 4)
        T_base_from_optical, for tag detections.
    tag_positions_map : tag id -> (3,) surveyed tag centre in the map frame (the tunnel spec's tags).
    """

    params: ZCorrectionParams = field(default_factory=ZCorrectionParams)
    T_base_from_rangefinder: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_base_from_frame: dict[str, np.ndarray] = field(default_factory=dict)
    tag_positions_map: dict[int, np.ndarray] = field(default_factory=dict)
    offset_m: float = 0.0
    stats: ZCorrectorStats = field(default_factory=ZCorrectorStats)

    def __post_init__(self) -> None:
        p = self.params
        self._floor_ref: float | None = None
        self._ref: list[float] = []
        self._acc: deque[float] = deque(maxlen=p.window)
        self._recent: deque[float] = deque(maxlen=p.rough_window)
        self._tags: deque[float] = deque(maxlen=p.tag_window)
        T = np.asarray(self.T_base_from_rangefinder, float)
        self._rf_mount = (tuple(float(v) for v in T[:3, 0]), tuple(float(v) for v in T[:3, 3]))

    @classmethod
    def for_rig(cls, rig, params: ZCorrectionParams | None = None, tunnel=None) -> ZCorrector:
        """A corrector with the rig's rangefinder and camera mounts and the tunnel's surveyed tags."""
        T_rf = np.eye(4)
        T_rf[:3, :3] = rig.rangefinder.mount.R_base_from_link()
        T_rf[:3, 3] = rig.rangefinder.mount.xyz_m
        frames = {f"{c.name}_optical_frame": c.mount.T_base_from_optical() for c in rig.cameras}
        frames["depth_optical_frame"] = rig.depth.mount.T_base_from_optical()
        tags = {}
        if tunnel is not None:
            tags = {int(t["id"]): np.asarray(t["centre"], float) for t in tunnel.tag_poses()}
        return cls(params or ZCorrectionParams(), T_rf, frames, tags)

    # ------------------------------------------------------------------------------------------
    def update(self, msg: M.Range | M.AprilTagDetection, T_map_from_base_est: np.ndarray) -> float:
        """Feed one range reading or tag detection with the estimated body pose at its stamp."""
        mode = self.params.mode
        if mode == "range" and isinstance(msg, M.Range):
            return self.update_range(msg.range_m, T_map_from_base_est, msg.min_range_m, msg.max_range_m)
        if mode == "apriltag" and isinstance(msg, M.AprilTagDetection):
            T_bf = self.T_base_from_frame.get(msg.frame_id)
            if T_bf is None:
                raise BadInput(f"z correction: unknown detection frame {msg.frame_id!r}")
            return self.update_tag(msg.tag_id, msg.position, T_map_from_base_est @ T_bf)
        return self.offset_m

    def update_range(self, range_m: float, T_map_from_base_est: np.ndarray, min_range_m: float = 0.0,
                     max_range_m: float = math.inf) -> float:
        """Feed one rangefinder reading (m) with the estimated body pose (4, 4) at its stamp."""
        r2 = T_map_from_base_est[2]
        return self._range(range_m, float(r2[0]), float(r2[1]), float(r2[2]), float(r2[3]), min_range_m,
                           max_range_m)

    def update_range_pose(self, range_m: float, p: np.ndarray, q_xyzw: np.ndarray, min_range_m: float = 0.0,
                          max_range_m: float = math.inf) -> float:
        """:meth:`update_range` with the pose as position and quaternion (as odometry carries it): only the
        rotation's third row is needed, in scalar arithmetic (the replay feeds every reading; 4 x 4 products
        and numpy scalars were most of its cost)."""
        r20, r21, r22 = quat_xyzw_z_row(q_xyzw)
        return self._range(range_m, r20, r21, r22, float(p[2]), min_range_m, max_range_m)

    def _range(self, range_m: float, r20: float, r21: float, r22: float, pz: float, min_range_m: float,
               max_range_m: float) -> float:
        """One reading given the third row (r20 r21 r22, z) of the estimated body pose."""
        p = self.params
        if not (math.isfinite(range_m) and min_range_m <= range_m <= max_range_m):
            return self.offset_m
        (bx, by, bz), (tx, ty, tz) = self._rf_mount
        beam_z = r20 * bx + r21 * by + r22 * bz  # the beam (the link's +x) in the map frame, z component
        if beam_z > -math.cos(p.max_tilt_rad):  # not pointing down within max_tilt
            return self.offset_m
        z_floor_est = pz + (r20 * tx + r21 * ty + r22 * tz) + range_m * beam_z
        if self._floor_ref is None:
            self._ref.append(z_floor_est)
            if len(self._ref) >= p.ref_samples:
                self._floor_ref = float(median(self._ref))
            return self.offset_m
        sample = self._floor_ref - z_floor_est
        self._recent.append(sample)
        if len(self._recent) >= 5:
            # statistics.median: these windows hold a few dozen samples, where numpy's call overhead is
            # most of the replay's z-correction time (50 Hz readings); the values are the same
            m = median(self._recent)
            if median([abs(x - m) for x in self._recent]) > p.rough_mad_m:
                self.stats.range_rough += 1
                return self.offset_m
        if abs(sample - self.offset_m) > p.gate_m:
            self.stats.range_rejected += 1
            return self.offset_m
        self.stats.range_accepted += 1
        self._acc.append(sample)
        self.offset_m = float(median(self._acc))
        return self.offset_m

    def update_tag(self, tag_id: int, p_optical: np.ndarray, T_map_from_optical_est: np.ndarray) -> float:
        p = self.params
        true = self.tag_positions_map.get(int(tag_id))
        if true is None:
            self.stats.tag_unknown_id += 1
            return self.offset_m
        p_opt = np.asarray(p_optical, float)
        if not np.isfinite(p_opt).all() or float(np.linalg.norm(p_opt)) > p.tag_max_range_m:
            self.stats.tag_rejected += 1
            return self.offset_m
        z_est = float(T_map_from_optical_est[2, :3] @ p_opt + T_map_from_optical_est[2, 3])
        sample = float(true[2]) - z_est
        if abs(sample - self.offset_m) > p.tag_gate_m:
            self.stats.tag_rejected += 1
            return self.offset_m
        self.stats.tag_accepted += 1
        self._tags.append(sample)
        self.offset_m = float(median(self._tags))
        return self.offset_m

    def correct(self, T_map_from_base_est: np.ndarray) -> np.ndarray:
        """The pose with the current offset applied to its z."""
        T = np.array(T_map_from_base_est, float, copy=True)
        T[2, 3] += self.offset_m
        return T
