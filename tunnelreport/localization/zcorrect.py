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
simulator, one call per range reading or detection) and offline (replay); ``update_range_many`` takes a run
of readings in one call (a numba kernel: the replay feeds 87,500 readings per 1750 s flight, where the
per-reading Python path took ~13 us each). Every path goes through that kernel, so they agree exactly.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from statistics import median
from typing import Any, Literal

import numpy as np

from tunnelreport import messages as M
from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import quat_xyzw_to_matrix, quat_xyzw_z_row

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
        for name in ("ref_samples", "window", "rough_window"):
            if int(getattr(p, name)) < 1:
                raise BadInput(f"z correction: {name} must be >= 1, got {getattr(p, name)!r}")
        # the range filter's state, in arrays for its kernel: the take-off samples, then the ring buffers of
        # the recent (roughness) and accepted (offset) samples; a median only needs a window's values
        self._ref = np.empty(int(p.ref_samples))
        self._recent = np.empty(int(p.rough_window))
        self._acc = np.empty(int(p.window))
        self._scratch = np.empty(max(len(self._ref), len(self._recent), len(self._acc)))
        self._ist = np.zeros(_N_IST, np.int64)  # counts and ring heads (_I_*)
        self._fst = np.array([math.nan, self.offset_m])  # floor level at take-off (nan: not yet), offset
        self._tags: deque[float] = deque(maxlen=p.tag_window)
        T = np.asarray(self.T_base_from_rangefinder, float)
        self._rf = np.array([*T[:3, 0], *T[:3, 3]], float)  # the beam (link +x) and the link's origin, base frame
        self._fp = np.array([-math.cos(p.max_tilt_rad), p.gate_m, p.rough_mad_m])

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
        T = np.asarray(T_map_from_base_est, float)
        return self._run(np.array([range_m], float), T[2:3, :3], T[2:3, 3], min_range_m, max_range_m)[0]

    def update_range_pose(self, range_m: float, p: np.ndarray, q_xyzw: np.ndarray, min_range_m: float = 0.0,
                          max_range_m: float = math.inf) -> float:
        """:meth:`update_range` with the pose as position and quaternion (as odometry carries it)."""
        return self.update_range_many(np.array([range_m], float), np.asarray(p, float).reshape(1, 3),
                                      np.asarray(q_xyzw, float).reshape(1, 4), min_range_m, max_range_m)[0]

    def update_range_many(self, range_m: np.ndarray, p: np.ndarray, q_xyzw: np.ndarray,
                          min_range_m: float | np.ndarray = 0.0, max_range_m: float | np.ndarray = math.inf
                          ) -> np.ndarray:
        """Successive readings (n,) with the estimated body positions (n, 3) and quaternions (n, 4, xyzw, any
        norm) at their stamps, and each reading's valid range (scalars or (n,)); returns the offset after
        each reading (n,), as n calls of :meth:`update_range_pose` would (the same kernel)."""
        r = np.asarray(range_m, np.float64).reshape(-1)
        n = len(r)
        q = np.asarray(q_xyzw, np.float64).reshape(n, 4)
        rows = None
        if n <= 8:  # the same rows in scalar arithmetic: numpy's per-call overhead would be most of the time
            try:
                rows = np.array([quat_xyzw_z_row(qi) for qi in q.tolist()]).reshape(n, 3)
            except ZeroDivisionError:  # a zero quaternion: numpy's nan rows, below
                rows = None
        if rows is None:
            rows = quat_xyzw_to_matrix(q)[:, 2]  # where z is, in the body
        return self._run(r, rows, np.asarray(p, np.float64).reshape(n, 3)[:, 2], min_range_m, max_range_m)

    def _run(self, r: np.ndarray, rows: np.ndarray, pz: np.ndarray, lo: Any, hi: Any) -> np.ndarray:
        """Readings r (n,), the third rows (n, 3) of the estimated body rotations and the body heights pz (n,),
        through the kernel."""
        n = len(r)
        lo = np.full(n, float(lo)) if np.ndim(lo) == 0 else np.broadcast_to(np.asarray(lo, np.float64), (n,)).copy()
        hi = np.full(n, float(hi)) if np.ndim(hi) == 0 else np.broadcast_to(np.asarray(hi, np.float64), (n,)).copy()
        out = np.empty(n)
        self._fst[1] = self.offset_m  # (offset_m is a public field: a caller may have set it)
        c = np.ascontiguousarray
        _range_kernel()(c(r), c(rows), c(pz), lo, hi, self._rf, self._fp, self._ref, self._recent, self._acc,
                        self._scratch, self._ist, self._fst, out)
        self.offset_m = float(self._fst[1])
        st, i = self.stats, self._ist
        st.range_accepted, st.range_rejected, st.range_rough = int(i[_I_ACC]), int(i[_I_REJ]), int(i[_I_ROUGH])
        return out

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


# --- the range filter's kernel -------------------------------------------------------------------------------
_I_NREF, _I_NREC, _I_HREC, _I_NACC, _I_HACC, _I_ACC, _I_REJ, _I_ROUGH = range(8)
_N_IST = 8
_jitted: dict[str, Any] = {}


def _median_loop(a, n, scratch):  # pragma: no cover - compiled by numba
    """statistics.median of a[:n] (n >= 1): the middle value, or the mean of the middle two."""
    for i in range(n):  # insertion sort into the scratch (windows of a few dozen values)
        x = a[i]
        j = i - 1
        while j >= 0 and scratch[j] > x:
            scratch[j + 1] = scratch[j]
            j -= 1
        scratch[j + 1] = x
    h = n // 2
    if n % 2 == 1:
        return scratch[h]
    return (scratch[h - 1] + scratch[h]) / 2


def _range_loop(r, rows, pz, lo, hi, rf, fp, ref, recent, acc, scratch, ist, fst, out):  # pragma: no cover
    """The range filter (ZCorrector's module docstring) over readings r (n,): per reading, the estimated floor
    height under the beam; the take-off median fixes the floor level; then a roughness test (median
    absolute deviation of the recent samples), an innovation gate, and the median of the accepted samples."""
    bx, by, bz, tx, ty, tz = rf[0], rf[1], rf[2], rf[3], rf[4], rf[5]
    min_beam_down, gate, rough_mad = fp[0], fp[1], fp[2]
    dev = np.empty(recent.shape[0])
    for i in range(r.shape[0]):
        rm = r[i]
        if not (np.isfinite(rm) and lo[i] <= rm <= hi[i]):
            out[i] = fst[1]
            continue
        r20 = rows[i, 0]
        r21 = rows[i, 1]
        r22 = rows[i, 2]
        beam_z = r20 * bx + r21 * by + r22 * bz  # the beam in the map frame, z component
        if not beam_z <= min_beam_down:  # not pointing down within max_tilt (or a nan pose)
            out[i] = fst[1]
            continue
        z_floor_est = pz[i] + (r20 * tx + r21 * ty + r22 * tz) + rm * beam_z
        if not np.isfinite(z_floor_est):  # a non-finite pose
            out[i] = fst[1]
            continue
        if np.isnan(fst[0]):
            ref[ist[_I_NREF]] = z_floor_est
            ist[_I_NREF] += 1
            if ist[_I_NREF] >= ref.shape[0]:
                fst[0] = _median(ref, ist[_I_NREF], scratch)
            out[i] = fst[1]
            continue
        sample = fst[0] - z_floor_est
        recent[ist[_I_HREC]] = sample
        ist[_I_HREC] = (ist[_I_HREC] + 1) % recent.shape[0]
        ist[_I_NREC] = min(ist[_I_NREC] + 1, recent.shape[0])
        nrec = ist[_I_NREC]
        if nrec >= 5:
            m = _median(recent, nrec, scratch)
            for k in range(nrec):
                dev[k] = abs(recent[k] - m)
            if _median(dev, nrec, scratch) > rough_mad:
                ist[_I_ROUGH] += 1
                out[i] = fst[1]
                continue
        if abs(sample - fst[1]) > gate:
            ist[_I_REJ] += 1
            out[i] = fst[1]
            continue
        ist[_I_ACC] += 1
        acc[ist[_I_HACC]] = sample
        ist[_I_HACC] = (ist[_I_HACC] + 1) % acc.shape[0]
        ist[_I_NACC] = min(ist[_I_NACC] + 1, acc.shape[0])
        fst[1] = _median(acc, ist[_I_NACC], scratch)
        out[i] = fst[1]


_median = _median_loop  # jitted by _range_kernel before the loop that calls it is compiled


def _range_kernel() -> Any:
    """The jitted range filter (numba imported on first use: the simulator without z correction and the
    CLI's small commands do not pay for it)."""
    f = _jitted.get("range")
    if f is None:
        from numba import njit

        global _median
        _median = njit(cache=True)(_median_loop)
        f = _jitted["range"] = njit(cache=True)(_range_loop)
    return f
