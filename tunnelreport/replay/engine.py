"""Post-flight replay: a flight log streamed through the onboard stack, per-voxel coverage and GSD.

``replay(log_path, options) -> ReplayResult`` is the engine of ``tunnelreport replay`` (and of
``measure`` / the Rerun review, which reuse its result). In one pass over the log, in stamp order:

1. **Map** (as onboard): every depth cloud (optical frame) is moved into the map with the pose at its
   stamp (estimated odometry, or ``--poses`` corrected, or z-corrected) and integrated with
   ``mapping.integrate_cloud`` with the flight's own parameters (voxel size from the log's config,
   the depth camera's max range from the rig). On a simulated log the replayed map is the
   simulation's onboard map, bit for bit (``maps_equal``), because the clouds, poses and order are the
   same: a trigger stamped at or before a cloud's stamp is processed first, except at take-off
   (the simulator integrates its first cloud before the first trigger), and the take-off pose (not
   logged: odometry starts one period later) comes from the recorded configuration.
2. **Coverage**: at every camera trigger (logged camera_info stamps; for simulated logs the rig's
   15 Hz hardware trigger grid, of which the logged images are a subset) each visual camera's
   footprint (a grid of rays, the flight's ``coverage_rays_x`` x ``coverage_rays_y``) is cast on the
   map as it is at that moment: ``InspectionGain.mark`` records the onboard sensing state exactly as
   the simulator did, and the same first hits feed a per-voxel table (minimum distance, camera and
   stamp of the best view and of the best logged image, views, ray direction of the best view).
   At the end the voxel normals (free-side normals of the map), incidence angles, GSD (Equation 1,
   fronto-parallel and divided by cos incidence), smallest defect (2 px), chainage and ring
   coordinate (tunnel model) are added.
3. **Shadow**: the planner re-run on the map as it was at logged planner decisions (every
   ``shadow_planner_every_s``); MPC windows recomputed from the logged state and reference.
4. **Without a depth topic** (real logs with ``--tunnel``), coverage comes from the tunnel model
   (``gsd.coverage.observe``): cells instead of voxels.

Events (clouds, triggers, ranges, planner and MPC ticks) are queued by stamp and processed once odometry
newer than them has arrived; the odometry of an in-order MCAP chunk comes from the reader as one array
per topic (``OdometryBatch``), added to the pose buffer at once, and the chunk's events are processed after
it. What an event reads is looked up by its stamp (poses, z offset, map-matching and lateral corrections,
the logged velocity and MPC reference), so the result does not depend on how the log was batched.

Memory is bounded: poses are kept in a sliding buffer (plus a decimated table for the result), the
coverage table holds one row per surface voxel, clouds are integrated and dropped.
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import dataclasses
import gc
import heapq
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tunnelreport import messages as M
from tunnelreport.errors import BadInput, LogError
from tunnelreport.geometry.se3 import matrix_to_quat_xyzw
from tunnelreport.geometry.se3 import quat_xyzw_to_matrix_one as _quat_to_R
from tunnelreport.localization.lateral import LATERAL_MODES
from tunnelreport.localization.mapmatch import MAPMATCH_MODES
from tunnelreport.replay import contract as C
from tunnelreport.replay.coverage import VoxelCoverage

_NS = 1_000_000_000
Z_MODES = ("off", "range", "apriltag")
DAMAGE_WARNING = "outputs cover the flight up to the damage"  # (a summary warning of a damaged log's replay)


# =============================================================================================
# Options and result


@dataclass(frozen=True)
class ReplayOptions:
    """Options of a replay (CLI flags in brackets). None means "from the log" (its recorded config).

    d_sensed_m : desired sensing distance (m) [--d-sensed]; log metadata, else 2.5.
    tunnel : tunnel preset / TOML [--tunnel]; else the log's ``tunnel_spec.json`` attachment.
    topics_map : ``{file_topic: contract_topic}`` [--topics].
    poses_file : TUM trajectory (``t x y z qx qy qz qw``, seconds) replacing /odometry poses [--poses].
    z_correction : ``auto`` (what the flight used, from its log) | ``off`` | ``range`` | ``apriltag`` [--z-correction].
    lateral_correction : ``off`` | ``model``: each depth frame against the tunnel model pins the estimate
        across the tunnel (localization/lateral.py) [--lateral-correction].
    map_matching : ``auto`` (as the log's simulator ran, else off) | ``on`` | ``off``: each depth cloud
        matched against the map built so far corrects x, y and yaw (localization/mapmatch.py) [--map-matching].
    allow_partial : on log damage keep going (warning) instead of raising after the outputs [--allow-partial].
    triggers : ``auto`` (the rig grid for simulated logs, else logged), ``logged``, ``rig``.
    voxel_size_m, coverage_rays_x, coverage_rays_y : mapping / coverage parameters.
    rig : rig preset or TOML.
    shadow : run the planner / MPC shadow.
    shadow_planner_every_s : planner shadow period: 0 (default) re-runs the planner at every logged decision
        (every 5 s in a log without decisions); a period > 0, at the first logged decision at or after each
        multiple. The planners keep state (progress and turns, the tree, the sampler), so only the default
        compares the shadow with the onboard planner decision by decision (docs/metrics.md) [--shadow-every].
    shadow_mpc_every_s, shadow_mpc_window_s : MPC shadow windows (start every ..., length ...).
    pose_table_rate_hz : rate of the pose table kept in the result (the engine uses every pose).
    reorder_window_s : out-of-order stamps within this are put back in order by the reader.
    """

    d_sensed_m: float | None = None
    tunnel: str | None = None
    topics_map: dict[str, str] | None = None
    poses_file: str | None = None
    z_correction: Literal["auto", "off", "range", "apriltag"] = "auto"  # auto: as the log's simulator ran, else off
    lateral_correction: Literal["off", "model"] = "off"
    map_matching: Literal["auto", "on", "off"] = "auto"
    allow_partial: bool = False
    triggers: Literal["auto", "logged", "rig"] = "auto"
    voxel_size_m: float | None = None
    coverage_rays_x: int | None = None
    coverage_rays_y: int | None = None
    rig: str = "paper"
    shadow: bool = True
    shadow_planner_every_s: float = 0.0
    shadow_mpc_every_s: float = 20.0
    shadow_mpc_window_s: float = 2.0
    pose_table_rate_hz: float = 50.0
    reorder_window_s: float = 1.0

    def __post_init__(self) -> None:
        if self.z_correction not in (*Z_MODES, "auto"):
            raise BadInput(f"--z-correction must be one of auto, {', '.join(Z_MODES)}, got {self.z_correction!r}")
        if self.lateral_correction not in LATERAL_MODES:
            raise BadInput(f"--lateral-correction must be one of {', '.join(LATERAL_MODES)}, "
                           f"got {self.lateral_correction!r}")
        if self.map_matching not in ("auto", *MAPMATCH_MODES):
            raise BadInput(f"--map-matching must be auto, {' or '.join(MAPMATCH_MODES)}, got {self.map_matching!r}")
        if self.triggers not in ("auto", "logged", "rig"):
            raise BadInput(f"triggers must be auto, logged or rig, got {self.triggers!r}")
        if self.d_sensed_m is not None and not (math.isfinite(self.d_sensed_m) and self.d_sensed_m > 0):
            raise BadInput(f"--d-sensed must be a positive distance in m, got {self.d_sensed_m}")
        if not (math.isfinite(self.shadow_planner_every_s) and self.shadow_planner_every_s >= 0):
            raise BadInput(f"--shadow-every must be a period >= 0 s, got {self.shadow_planner_every_s}")


@dataclass(frozen=True)
class CameraCapture:
    """One logged inspection image: camera, stamp, optical-frame pose estimated (as replayed) and true."""

    camera: str
    stamp_ns: int
    T_map_from_optical: np.ndarray  # (4, 4) from the replayed (estimated / corrected) pose
    T_map_from_optical_true: np.ndarray | None = None  # (4, 4) from /ground_truth/odometry (simulation)


@dataclass
class PoseTable:
    """Poses per stamp (decimated to ``pose_table_rate_hz``): position (N,3) and quat_xyzw (N,4)."""

    stamp_ns: np.ndarray
    raw_position: np.ndarray
    raw_quat_xyzw: np.ndarray
    corrected_position: np.ndarray
    corrected_quat_xyzw: np.ndarray
    true_position: np.ndarray | None = None
    true_quat_xyzw: np.ndarray | None = None


@dataclass
class ReplayResult:
    """Everything a replay produced (the stable API used by ``measure`` and the Rerun review).

    map : the replayed onboard VoxelMap (None without a depth topic).
    coverage : per surface voxel (or, model coverage, per lining cell) column arrays, see COVERAGE_COLUMNS.
    poses : PoseTable (raw = logged odometry, corrected = what the replay used, true = ground truth).
    captures : logged images as CameraCapture, in stamp order.
    shadow : {"planner": {...}, "mpc": {...}} shadow results.
    summary : the summary.json dictionary.
    camera_names : visual cameras, index = ``best_camera`` codes of the coverage table.
    tunnel : the tunnel model (or None), rig : the rig, config : the log's SimConfig dict (or {}).
    warnings : one line each. damage : the LogDamageError when the log was damaged (else None).
    """

    map: Any
    coverage: dict[str, np.ndarray]
    poses: PoseTable
    captures: list[CameraCapture]
    shadow: dict[str, Any]
    summary: dict[str, Any]
    camera_names: tuple[str, ...]
    tunnel: Any = None
    rig: Any = None
    config: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    damage: Exception | None = None
    sensed_series: list[tuple[int, int]] = field(default_factory=list)  # (trigger stamp, newly sensed)


COVERAGE_COLUMNS = (
    "x_m", "y_m", "z_m", "chainage_m", "ring_m", "surface_class", "normal_x", "normal_y", "normal_z",
    "min_dist_m", "incidence_deg", "gsd_mm", "gsd_oblique_mm", "smallest_defect_mm", "n_views",
    "best_camera", "best_stamp_ns", "best_image_camera", "best_image_stamp_ns", "best_image_dist_m",
    "sensed", "map_min_dist_m",
)
CLASS_NAMES = {0: "none", 1: "floor", 2: "wall", 3: "ceiling"}


# =============================================================================================
# Poses


def _in_force(history: list[tuple], t: int) -> tuple | None:
    """The last entry of a (stamp, values...) history sorted by stamp with stamp <= t (None before the first)."""
    i = bisect.bisect_right(history, (t, math.inf)) - 1
    return history[i] if i >= 0 else None


class _FirstPerPeriod:
    """A reader ``keep`` predicate: True for the first record of each ``period_ns`` of log time (asked in
    file order; ``mask`` answers for an array of log times at once, as successive calls would)."""

    def __init__(self, period_ns: int) -> None:
        self.period = int(period_ns)
        self.last: int | None = None

    def __call__(self, t: int) -> bool:
        b = t // self.period
        if b == self.last:
            return False
        self.last = b
        return True

    def mask(self, times: np.ndarray) -> np.ndarray:
        b = np.asarray(times, np.int64) // self.period
        out = np.ones(len(b), bool)
        if len(b):
            out[1:] = b[1:] != b[:-1]
            out[0] = int(b[0]) != self.last
            self.last = int(b[-1])
        return out


def _in_force_many(history: list[tuple], t: np.ndarray, ncols: int) -> np.ndarray:
    """:func:`_in_force` for each stamp of ``t``: (len(t), ncols) values (zeros before the first entry)."""
    ts = np.array([h[0] for h in history], np.int64)
    vals = np.array([h[1:1 + ncols] for h in history], float).reshape(len(history), ncols)
    i = np.searchsorted(ts, t, side="right") - 1
    out = np.zeros((len(t), ncols))
    ok = i >= 0
    out[ok] = vals[i[ok]]
    return out


def _T(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    d = float(q0 @ q1)
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, d))
    s = math.sin(th)
    return (math.sin((1 - a) * th) * q0 + math.sin(a * th) * q1) / s


class PoseBuffer:
    """Sliding window of (stamp, position, quat) samples; exact lookup on the grid, else interpolation."""

    def __init__(self) -> None:
        self.t: list[int] = []
        self.p: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        self.x: list[Any] = []  # per sample, what the owner adds (the estimate's linear velocity)
        self.before_first: tuple[np.ndarray, np.ndarray] | None = None  # pose for stamps before the first

    def add(self, t: int, p: np.ndarray, q: np.ndarray, x: Any = None) -> bool:
        if self.t and t <= self.t[-1]:
            return False  # duplicate or late: keep the first
        self.t.append(t)
        self.p.append(p)
        self.q.append(q)
        self.x.append(x)
        return True

    def accepted(self, t: np.ndarray) -> np.ndarray:
        """Which of the stamps ``t`` (in arrival order) successive :meth:`add` calls would take."""
        prev = np.maximum.accumulate(np.concatenate([[self.last], t]))[:-1]
        return t > prev

    def add_many(self, t: np.ndarray, P: np.ndarray, Q: np.ndarray, X: np.ndarray | None = None) -> None:
        """Append samples already known to be accepted (:meth:`accepted`): stamps (n,), positions (n, 3),
        quaternions (n, 4) and extras (n, ...) (the rows become the samples' arrays)."""
        self.t.extend(t.tolist())
        self.p.extend(P)
        self.q.extend(Q)
        self.x.extend(X if X is not None else [None] * len(t))

    def index_at_or_before(self, t: int) -> int:
        """Index of the last sample stamped <= t (0 when all are later; -1 when empty)."""
        return max(0, bisect.bisect_right(self.t, t) - 1) if self.t else -1

    @property
    def last(self) -> int:
        return self.t[-1] if self.t else -(2**63)

    def trim(self, t_keep: int) -> None:
        """Drop samples older than the one just before ``t_keep`` (in batches: once more than 8192 are held,
        so that the per-message call is a length check)."""
        if len(self.t) <= 8192:
            return
        i = bisect.bisect_left(self.t, t_keep) - 1
        if i > 4096:
            del self.t[:i], self.p[:i], self.q[:i], self.x[:i]

    def at(self, t: int, max_gap_ns: int = _NS // 2) -> tuple[np.ndarray, np.ndarray] | None:
        """(p, q) at stamp t, or None if no bracketing samples within max_gap_ns."""
        ts = self.t
        if not ts:
            return None
        i = bisect.bisect_left(ts, t)
        if i < len(ts) and ts[i] == t:
            return self.p[i], self.q[i]
        if i == 0:
            if self.before_first is not None and ts[0] - t <= max_gap_ns:
                return self.before_first
            return (self.p[0], self.q[0]) if ts[0] - t <= max_gap_ns // 10 else None
        if i == len(ts):
            return (self.p[-1], self.q[-1]) if t - ts[-1] <= max_gap_ns // 10 else None
        t0, t1 = ts[i - 1], ts[i]
        if t1 - t0 > max_gap_ns:
            return None
        a = (t - t0) / (t1 - t0)
        return self.p[i - 1] + a * (self.p[i] - self.p[i - 1]), _slerp(self.q[i - 1], self.q[i], a)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TUM trajectory file -> stamps (N,) int64 ns, positions (N,3), quats xyzw (N,4). BadInput on errors."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadInput(f"--poses {p}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BadInput(f"--poses {p}: cannot read: {e}") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise BadInput(f"--poses {p}:{n}: expected 8 numbers 't x y z qx qy qz qw', got {len(parts)}")
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise BadInput(f"--poses {p}:{n}: not a number in {s!r}") from None
    if not rows:
        raise BadInput(f"--poses {p}: no poses")
    a = np.asarray(rows)
    ok = np.isfinite(a).all(axis=1) & (np.linalg.norm(a[:, 4:8], axis=1) > 1e-9)
    a = a[ok]
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    return np.round(a[:, 0] * 1e9).astype(np.int64), a[:, 1:4], a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1,
                                                                                         keepdims=True)


def ring_coordinate(profile, y_l: np.ndarray, z_l: np.ndarray) -> np.ndarray:
    """Ring coordinate u (m along the profile) of the closest profile point to each (y_l, z_l)."""
    from tunnelreport.replay.kernels import ring_coordinate as ring

    return ring(profile.yz, profile.u, profile.perimeter, y_l, z_l)


def ring_coordinate_ref(profile, y_l: np.ndarray, z_l: np.ndarray, step_m: float = 0.005) -> np.ndarray:
    """Reference of :func:`ring_coordinate`: the closed profile polyline resampled every ``step_m`` and
    queried with a k-d tree (exact to ``step_m / 2``)."""
    from scipy.spatial import cKDTree

    a = profile.yz
    b = np.roll(a, -1, axis=0)
    seg = np.linalg.norm(b - a, axis=1)
    pts, us = [], []
    for i in range(len(a)):
        n = max(1, int(math.ceil(seg[i] / step_m)))
        t = np.arange(n) / n
        pts.append(a[i] + t[:, None] * (b[i] - a[i]))
        us.append(profile.u[i] + t * seg[i])
    tree = cKDTree(np.vstack(pts))
    u_all = np.concatenate(us)
    _, j = tree.query(np.column_stack([y_l, z_l]))
    return np.mod(u_all[j], profile.perimeter)


# =============================================================================================
# The engine


@dataclass
class _Ctx:
    cfg: dict[str, Any]
    simulated: bool
    d_sensed: float
    voxel: float
    rays_x: int
    rays_y: int
    rig: Any
    tunnel: Any
    trigger_mode: str
    takeoff: tuple[np.ndarray, np.ndarray] | None  # (p, R) at take-off for simulated logs
    planner_name: str | None


def _context(log, opt: ReplayOptions, warnings: list[str]) -> _Ctx:
    from tunnelreport.rig import load_rig

    md = log.metadata().get("tunnelreport", {})
    cfg: dict[str, Any] = {}
    if "config" in md:
        try:
            cfg = json.loads(md["config"])
        except json.JSONDecodeError:
            warnings.append(f"{log.path}: metadata tunnelreport.config is not JSON; using defaults")
    simulated = md.get("source") == "simulation"
    d_sensed = opt.d_sensed_m or float(cfg.get("d_sensed_m", md.get("d_sensed_m", 2.5)))
    voxel = opt.voxel_size_m or float(cfg.get("voxel_size_m", 0.2))
    rig = load_rig(opt.rig)
    from tunnelreport.planner.gain import coverage_rays

    rays_x, rays_y = coverage_rays(rig.visual, d_sensed, voxel,
                                   opt.coverage_rays_x or int(cfg.get("coverage_rays_x", 0)),
                                   opt.coverage_rays_y or int(cfg.get("coverage_rays_y", 0)))
    tunnel = None
    if opt.tunnel:
        from tunnelreport.geometry.tunnel import Tunnel

        tunnel = Tunnel.from_preset(opt.tunnel)
    elif any(a.name == "tunnel_spec.json" for a in log.attachments()):
        from tunnelreport.config import load_dataclass
        from tunnelreport.geometry.tunnel import Tunnel, TunnelSpec

        try:
            spec = load_dataclass(TunnelSpec, json.loads(log.attachment("tunnel_spec.json")),
                                  f"{log.path}: attachment tunnel_spec.json")
            tunnel = Tunnel(spec)
        except (json.JSONDecodeError, BadInput) as e:
            warnings.append(f"{log.path}: attachment tunnel_spec.json unusable ({e}); no chainage")
    mode = opt.triggers
    if mode == "auto":
        mode = "rig" if simulated else "logged"
    takeoff = None
    if simulated and tunnel is not None and cfg:
        takeoff = _takeoff_pose(cfg, tunnel)
    return _Ctx(cfg, simulated, d_sensed, voxel, rays_x, rays_y, rig, tunnel, mode, takeoff,
                cfg.get("planner") or md.get("planner"))


def _takeoff_pose(cfg: dict[str, Any], tunnel) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's initial (estimated == true) pose: hover at start_s (sim/closed_loop.run_flight)."""
    from tunnelreport.control.vehicle import hover_state
    from tunnelreport.sim.closed_loop import _R_one

    s0 = float(cfg.get("start_s", 2.0))
    c0, t0v, n0 = tunnel.centreline.frame(s0)
    yaw0 = math.atan2(t0v[0, 1], t0v[0, 0])
    p0 = c0[0] + float(cfg.get("start_lateral_m", 0.0)) * n0[0] + np.array(
        [0.0, 0.0, float(cfg.get("start_height_m", 1.0))])
    state = hover_state(p0, yaw0)
    return state[:3].copy(), np.array(_R_one(state[6], state[7], state[8]))  # as the simulator's first frame


def _trigger_stamp_fn(cfg: dict[str, Any], rig) -> Callable[[int], int]:
    """The simulator's trigger grid: the rig's rate rounded onto the odometry period."""
    mpc = float(cfg.get("mpc_rate_hz", 50.0))
    odo = float(cfg.get("odometry_rate_hz", 200.0))
    n_sub = max(1, round(odo / mpc))
    odom_ns = round((1.0 / mpc) / n_sub * 1e9)
    rate = rig.trigger_rate_hz

    def f(i: int) -> int:
        return int(round(i * 1e9 / rate / odom_ns)) * odom_ns

    return f


def replay(log_path: str | Path, options: ReplayOptions | None = None,
           progress: Callable[[float, float], None] | None = None) -> ReplayResult:
    """Replay a flight log (see the module docstring). ``progress(t_s, duration_s)`` is called now and then.

    Raises :class:`LogError` for a missing required topic (message lists the present ones). On a
    damaged log the result holds everything before the damage and ``result.damage`` the error (the
    caller writes the outputs, then exits 2 unless ``allow_partial``).
    """
    from tunnelreport.replay.reader import LogDamageError, open_log

    opt = options or ReplayOptions()
    wall0 = time.perf_counter()
    warnings: list[str] = []
    log = open_log(log_path, opt.topics_map, allow_partial=True, reorder_window_ns=int(opt.reorder_window_s * _NS))
    with log:
        topics = {t.name: t for t in log.topics() if t.count > 0}
        if log.stats.damage is not None and not topics:
            off, last = log.stats.damage
            raise LogDamageError(Path(log_path), off, last, "no readable message before the damage")
        if opt.poses_file is None:
            log.require_topics([C.ODOMETRY])
        has_depth = C.DEPTH_POINTS in topics
        ctx = _context(log, opt, warnings)
        if opt.z_correction == "auto":  # the onboard correction the simulator ran (recorded config), else off
            rec = ctx.cfg.get("z_correction", "off")
            opt = dataclasses.replace(opt, z_correction=rec if rec in Z_MODES else "off")
        if opt.map_matching == "auto":
            opt = dataclasses.replace(opt, map_matching="on" if ctx.cfg.get("map_matching") == "on" else "off")
        if not has_depth and ctx.tunnel is None:
            raise LogError(f"{log_path}: no {C.DEPTH_POINTS} and no tunnel model: give --tunnel for coverage "
                           f"on the model; present: {', '.join(sorted(topics)) or 'none'}")
        if opt.lateral_correction == "model" and (not has_depth or ctx.tunnel is None):
            raise LogError(f"{log_path}: --lateral-correction model needs {C.DEPTH_POINTS} and a tunnel model "
                           f"(the log's tunnel_spec.json or --tunnel); present: {', '.join(sorted(topics))}")
        if opt.z_correction == "range" and C.RANGE not in topics:
            raise LogError(f"{log_path}: --z-correction range needs {C.RANGE}; present: {', '.join(sorted(topics))}")
        if opt.z_correction == "apriltag" and C.APRILTAGS not in topics and not any(
                t.startswith("/depth/ir") for t in topics):
            raise LogError(f"{log_path}: --z-correction apriltag needs {C.APRILTAGS}; present: "
                           f"{', '.join(sorted(topics))}")
        eng = _Engine(log, opt, ctx, topics, has_depth, warnings, progress)
        with _gc_paused():
            eng.run()
        res = eng.finish(wall0)
    return res


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off while the log streams through (restored after).

    The stream allocates a few small objects per message, freed by reference counting, but each allocation
    burst triggers generational collections that walk the engine's long-lived state: measured ~5 % of a
    1750 s replay (70.9 -> 67.5 s). The few cycles left are collected later, as usual."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()  # (no explicit collect: it would walk everything the replay holds, ~1 s after a long flight)


class _Engine:
    def __init__(self, log, opt: ReplayOptions, ctx: _Ctx, topics: dict, has_depth: bool, warnings: list[str],
                 progress) -> None:
        from tunnelreport.mapping.voxel_map import MapParams, VoxelMap
        from tunnelreport.planner.gain import InspectionGain, make_bundle

        self.log, self.opt, self.ctx, self.topics, self.has_depth = log, opt, ctx, topics, has_depth
        self.warnings, self.progress = warnings, progress
        rig = ctx.rig
        self.vmap = VoxelMap(MapParams(voxel_size_m=ctx.voxel)) if has_depth else None
        self.visual = rig.visual
        self.cam_index = {c.name: i for i, c in enumerate(self.visual)}
        self.bundle = make_bundle(self.visual, ctx.rays_x, ctx.rays_y, rig.inspection_near_m)
        self.gain = InspectionGain(self.bundle, ctx.d_sensed)
        self.T_base_from_depth = rig.depth.mount.T_base_from_optical()
        self.cov = VoxelCoverage()
        self._no_img = np.zeros(len(self.visual), bool)
        self.est = PoseBuffer()
        self.gt = PoseBuffer()
        if ctx.takeoff is not None:
            p0, R0 = ctx.takeoff
            self.takeoff_R = R0
            self.est.before_first = (p0, matrix_to_quat_xyzw(R0))
            self.gt.before_first = self.est.before_first
        else:
            self.takeoff_R = None
        self.tum = None
        if opt.poses_file:
            t, p, q = read_tum(opt.poses_file)
            self.tum = PoseBuffer()
            for i in range(len(t)):
                self.tum.add(int(t[i]), p[i], q[i])
        # z correction
        self.zc = None
        self.z_offsets: list[tuple[int, float]] = []
        if opt.z_correction != "off":
            from tunnelreport.localization.zcorrect import ZCorrectionParams, ZCorrector

            self.zc = ZCorrector.for_rig(rig, ZCorrectionParams(mode=opt.z_correction), ctx.tunnel)
        self._zbuf: list[tuple[int, float]] = []  # (stamp, offset) history, for exact lookups
        self.lc = None
        self._lbuf: list[tuple[int, float, float]] = []  # (stamp, x, y) lateral offset history
        if opt.lateral_correction == "model":
            from tunnelreport.localization.lateral import LateralCorrector

            self.lc = LateralCorrector(ctx.tunnel)
        self.mm = None
        self._mbuf_t: list[int] = []  # stamps of the clouds matched, and map_from_odom after each
        self._mbuf_T: list[np.ndarray] = []
        if opt.map_matching == "on" and self.vmap is not None:
            from tunnelreport.localization.mapmatch import MapMatcher

            self.mm = MapMatcher()
        # event queue: (stamp, order, seq, kind, payload)
        self.events: list = []
        self.seq = 0
        self.t_last_odom: int | None = None
        self.trig_fn = _trigger_stamp_fn(ctx.cfg, rig) if ctx.trigger_mode == "rig" else None
        self.n_trig = 0
        self.next_trig = self.trig_fn(0) if self.trig_fn is not None else None  # stamp of trigger n_trig
        self.image_stamps: dict[int, set[str]] = {}  # stamp -> cameras with an image (rig-trigger mode)
        self.captures: list[CameraCapture] = []
        self.sensed_series: list[tuple[int, int]] = []
        self.n_triggers = 0
        self.per_camera_images: dict[str, int] = {}
        self.poses_kept: list[tuple] = []
        self._last_kept = -(2**63)
        self._last_kept_gt = -(2**63)
        self.gt_kept: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.keep_every = int(_NS / opt.pose_table_rate_hz) if opt.pose_table_rate_hz > 0 else 0
        self.path_len = 0.0
        self._prev_p: list[float] | None = None
        self.nan_poses = 0
        self.pose_stamp_dropped = 0
        self.missing_pose = {"cloud": 0, "trigger": 0}
        self.clouds = 0
        self.duration_end = log.end_ns
        # shadow
        self.shadow = _Shadow(self) if opt.shadow else None
        self.recent_clouds: collections.deque[tuple[int, np.ndarray, np.ndarray]] = collections.deque()
        self.model_T: list[np.ndarray] = []  # model coverage: trigger poses
        self.model_ids: list[tuple[str, int]] = []
        # range readings wait here for the drain (stamp, range, min, max), then go through the z correction's
        # kernel in one call; their stamps and values stay a while for the shadow planner's last reading
        self._pending_ranges: list[tuple[int, float, float, float]] = []
        self._range_t: list[int] = []
        self._range_v: list[float] = []

    # ---------------------------------------------------------------------------------------
    def push(self, stamp: int, order: int, kind: str, payload: Any) -> None:
        heapq.heappush(self.events, (stamp, order, self.seq, kind, payload))
        self.seq += 1

    def pose(self, t: int) -> np.ndarray | None:
        """T_map_from_base at t as the replay uses it (source poses, then z offset)."""
        buf = self.tum if self.tum is not None else self.est
        pq = buf.at(t)
        if pq is None:
            return None
        p, q = pq
        if buf is self.est and self.est.before_first is not None and pq is self.est.before_first:
            R = self.takeoff_R
        else:
            R = _quat_to_R(q)
        return self._corrected(t, _T(p, R))

    def _corrected(self, t: int, T: np.ndarray) -> np.ndarray:
        """A source pose T (4, 4) at t with the corrections in force at t (z offset, map matching, lateral)."""
        if self.zc is not None:
            T[2, 3] += self._offset_at(t)
        if self.mm is not None:
            Tm = self.match_T(t)
            if Tm is not None:
                T = Tm @ T
        if self.lc is not None:
            ox, oy = self._lateral_at(t)
            T[0, 3] += ox
            T[1, 3] += oy
        return T

    def match_T(self, t: int) -> np.ndarray | None:
        """The map matcher's map_from_odom in force at t (after the clouds stamped <= t), None before any."""
        i = bisect.bisect_right(self._mbuf_t, t) - 1
        return self._mbuf_T[i] if i >= 0 else None

    def _offset_at(self, t: int) -> float:
        e = _in_force(self._zbuf, t)
        return e[1] if e is not None else 0.0

    def _lateral_at(self, t: int) -> tuple[float, float]:
        e = _in_force(self._lbuf, t)
        return (e[1], e[2]) if e is not None else (0.0, 0.0)

    def true_pose(self, t: int) -> np.ndarray | None:
        pq = self.gt.at(t)
        if pq is None:
            return None
        if pq is self.gt.before_first:
            return _T(pq[0], self.takeoff_R)
        return _T(pq[0], _quat_to_R(pq[1]))

    # ---------------------------------------------------------------------------------------
    def run(self) -> None:
        log = self.log
        want = [C.ODOMETRY, C.GROUND_TRUTH_ODOMETRY, C.DEPTH_POINTS]
        if self.shadow is not None:
            want += [C.PLANNER_GOAL, C.CONTROL_REFERENCE, C.CONTROL_COMMAND]
        want += [C.camera_info_topic(c) for c in M.CAMERA_NAMES]
        if self.opt.z_correction == "range":
            want.append(C.RANGE)
        if self.opt.z_correction == "apriltag":
            want.append(C.APRILTAGS)
        want = [w for w in want if w in self.topics]
        keep: dict[str, Callable[[int], bool]] = {}
        if self.keep_every and not any(C.camera_info_topic(c) in self.topics for c in M.CAMERA_NAMES):
            # without images, ground truth only fills the pose table's rows: decode one per row period
            keep[C.GROUND_TRUTH_ODOMETRY] = _FirstPerPeriod(self.keep_every)
        if self.shadow is not None:
            keep[C.CONTROL_COMMAND] = self.shadow.command_wanted
        start, end = log.start_ns, log.end_ns
        dur = max(1e-9, ((end or 0) - (start or 0)) / 1e9)
        next_prog = 0
        self.damage = None
        try:
            batch = M.OdometryBatch
            batched: set[str] = set()  # topics of the batches since the last drain (one chunk's)
            for lt, msg in log.messages(want, keep=keep, odometry_batches=True):
                if type(msg) is batch:
                    if msg.topic in batched:  # the next chunk's
                        batched.clear()
                        self._drain_due()
                    batched.add(msg.topic)
                    self.handle_batch(msg)
                    continue
                if batched:
                    batched.clear()
                    self._drain_due()
                self.handle(msg)
                if self.progress is not None and lt >= next_prog:
                    self.progress((lt - (start or 0)) / 1e9, dur)
                    next_prog = lt + 2 * _NS
        except Exception as e:  # noqa: BLE001 - re-raised below unless it is damage
            from tunnelreport.replay.reader import LogDamageError

            if not isinstance(e, LogDamageError):
                raise
            self.damage = e
        if log.stats.damage is not None and self.damage is None:
            from tunnelreport.replay.reader import LogDamageError

            off, last = log.stats.damage
            what = "log damaged"
            for w in log.stats.warnings:  # the reader's own description ("... (truncated)")
                head = f"{log.path}: "
                if w.startswith(head) and (off is None or f" at byte {off}" in w):
                    what = w[len(head):].split(" at byte")[0].split("; last good")[0]
                    break
            self.damage = LogDamageError(log.path, off, last, what)
        self.drain(final=True)
        if self.progress is not None:
            self.progress(dur, dur)

    def handle(self, msg: Any) -> None:
        if isinstance(msg, M.Odometry):
            if msg.topic == C.GROUND_TRUTH_ODOMETRY:
                if self.gt.add(msg.stamp_ns, msg.position, msg.quat_xyzw):
                    self._keep_gt(msg)
                return
            p, q = msg.position, msg.quat_xyzw
            x, y, z, w = q.tolist()  # (Python floats: numpy scalar arithmetic costs ~10x)
            qq = x * x + y * y + z * z + w * w
            pl = p.tolist()
            if not (math.isfinite(sum(pl)) and math.isfinite(qq)) or qq < 1e-12:
                self.nan_poses += 1
                return
            if not self.est.add(msg.stamp_ns, p, q, msg.linear_velocity):
                self.pose_stamp_dropped += 1  # stamp not after the previous one (duplicate / out of order)
                return
            self.t_last_odom = msg.stamp_ns
            self._keep_pose(msg, pl)
            if self.shadow is not None:
                self.shadow.on_odometry(msg)
            self._push_triggers(msg.stamp_ns)
            self._drain_due()
        elif isinstance(msg, M.PointCloud):
            if self.has_depth:
                # the simulator integrates its take-off cloud before the take-off trigger (see module doc)
                first = self.ctx.takeoff is not None and msg.stamp_ns <= (self.log.start_ns or 0)
                self.push(msg.stamp_ns, -1 if first else 1, "cloud", msg.points)
        elif isinstance(msg, M.CameraInfo):
            cam = msg.camera
            self.per_camera_images[cam] = self.per_camera_images.get(cam, 0) + 1
            self.push(msg.stamp_ns, 0, "image", cam)
            if self.trig_fn is None and cam in self.cam_index:
                s = self.image_stamps.setdefault(msg.stamp_ns, set())
                if not s:
                    self.push(msg.stamp_ns, 0, "trigger", None)
                s.add(cam)
            elif cam in self.cam_index:
                self.image_stamps.setdefault(msg.stamp_ns, set()).add(cam)
        elif isinstance(msg, M.Range):
            # z-correction inputs go first at equal stamps: the onboard stack applies a reading taken at t to
            # what it captures at t (the simulator does; replay must, to rebuild its map exactly). drain runs
            # the readings due before the events due (see _ranges_due)
            self._pending_ranges.append((msg.stamp_ns, msg.range_m, msg.min_range_m, msg.max_range_m))
        elif isinstance(msg, M.AprilTagDetection):
            self.push(msg.stamp_ns, -2, "tag", msg)
        elif self.shadow is not None:
            if isinstance(msg, M.PlannerGoal):
                self.push(msg.stamp_ns, 3, "goal", msg)
            elif isinstance(msg, M.Reference | M.AttitudeCommand):
                self.shadow.on_message(msg)

    def handle_batch(self, b: M.OdometryBatch) -> None:
        """What :meth:`handle` does for each message of an odometry batch, with the per-sample work in numpy
        and Python only at pose-table rows, triggers and MPC ticks, but no drain: :meth:`run` drains once
        the chunk's batches (estimate and ground truth) are all in (handle drains after each sample). Events
        are processed by stamp, so the same events, in the same order, see the same poses."""
        t = b.stamp_ns
        if not len(t):
            return
        v = b.values
        if b.topic == C.GROUND_TRUTH_ODOMETRY:
            acc = self.gt.accepted(t)
            ta, va = t[acc], v[acc]
            self.gt.add_many(ta, va[:, 0:3], va[:, 3:7])
            for i in self._new_periods(ta, "_last_kept_gt"):
                self.gt_kept[int(ta[i])] = (va[i, 0:3], va[i, 3:7])
            return
        q = v[:, 3:7]
        ok = (q * q).sum(axis=1) >= 1e-12  # (the reader drops non-finite samples)
        self.nan_poses += int(len(ok) - ok.sum())
        acc = ok.copy()
        acc[ok] = self.est.accepted(t[ok])
        self.pose_stamp_dropped += int(ok.sum() - acc.sum())
        if not acc.any():
            return
        ia = np.flatnonzero(acc)
        ta, va = t[ia], v[ia]
        P = va[:, 0:3]
        self.est.add_many(ta, P, va[:, 3:7], va[:, 7:10])
        t_last = int(ta[-1])
        self.t_last_odom = t_last
        self._extend_path(P.tolist())
        for i in self._new_periods(ta, "_last_kept"):
            self.poses_kept.append((int(ta[i]), va[i, 0:3], va[i, 3:7]))
        if self.shadow is not None:
            self.shadow.on_odometry_batch(b, ia)
        self._push_triggers(t_last)

    def _push_triggers(self, t: int) -> None:
        """Queue the rig's trigger-grid stamps up to odometry stamp ``t`` (rig-trigger mode)."""
        if self.trig_fn is not None:
            while self.next_trig <= t:
                self.push(self.next_trig, 0, "trigger", None)
                self.n_trig += 1
                self.next_trig = self.trig_fn(self.n_trig)

    def _drain_due(self) -> None:
        """Drain if an event is older than the newest pose (else drain would only trim, which can wait)."""
        ev = self.events
        if (ev and self.t_last_odom is not None and ev[0][0] < self.t_last_odom) or self.tum is not None:
            self.drain()

    def _new_periods(self, t: np.ndarray, attr: str) -> list[int]:
        """Indices of the increasing stamps ``t`` that start a new pose-table period after ``self.<attr>``
        (the last period kept), which is moved on; every index without a table rate."""
        bk = t // self.keep_every if self.keep_every else t
        last = getattr(self, attr)
        new = bk > np.maximum.accumulate(np.concatenate([[last], bk]))[:-1]
        if len(bk):
            setattr(self, attr, max(last, int(bk[-1])))
        return np.flatnonzero(new).tolist()

    def _extend_path(self, points: list[list[float]]) -> None:
        """Add the estimated path through ``points`` (positions as lists, in order) to ``path_len``."""
        prev = self._prev_p
        for x in points:
            if prev is not None:
                self.path_len += math.dist(x, prev)
            prev = x
        self._prev_p = prev

    def _keep_pose(self, msg: M.Odometry, pl: list[float]) -> None:
        self._extend_path([pl])
        t = msg.stamp_ns
        b = t // self.keep_every if self.keep_every else t
        if b > self._last_kept:
            self._last_kept = b
            self.poses_kept.append((t, msg.position, msg.quat_xyzw))

    def _keep_gt(self, msg: M.Odometry) -> None:
        t = msg.stamp_ns
        b = t // self.keep_every if self.keep_every else t
        if b > self._last_kept_gt:
            self._last_kept_gt = b
            self.gt_kept[t] = (msg.position, msg.quat_xyzw)

    def drain(self, final: bool = False) -> None:
        ev = self.events
        lim = self.t_last_odom if self.t_last_odom is not None else -(2**63)
        if self.tum is not None:
            lim = max(lim, self.tum.last)
        # strictly before the newest pose: messages stamped t (camera_info, references) have arrived by then
        if self._pending_ranges:
            self._ranges_due(lim, final)
        while ev and (final or ev[0][0] < lim):
            stamp, _o, _s, kind, payload = heapq.heappop(ev)
            getattr(self, f"_on_{kind}")(stamp, payload)
        keep = ev[0][0] if ev else lim
        if self._pending_ranges:
            keep = min(keep, self._pending_ranges[0][0])
        self.est.trim(keep)
        self.gt.trim(keep)

    # ---- events ---------------------------------------------------------------------------
    def _on_cloud(self, t: int, pts: np.ndarray) -> None:
        from tunnelreport.mapping.voxel_map import integrate_sensor_cloud

        T = self.pose(t)
        if T is None:
            self.missing_pose["cloud"] += 1
            return
        T_est = T @ self.T_base_from_depth
        if self.mm is not None:  # as the simulator: match with the correction so far, then map with the new one
            self.mm.update(self.vmap, pts, T_est)
            self._mbuf_t.append(t)
            self._mbuf_T.append(self.mm.T.copy())
            T = self.pose(t)
            T_est = T @ self.T_base_from_depth
        if self.lc is not None:  # measured against the model without the current offset, then applied
            pts_odom = pts.astype(np.float64) @ T_est[:3, :3].T + T_est[:3, 3]
            ox, oy = self._lateral_at(t)
            shift = np.array([ox, oy, 0.0])
            off = self.lc.update(pts_odom - shift, T_est[:3, 3] - shift)
            self._lbuf.append((t, float(off[0]), float(off[1])))
            T_est = T_est.copy()
            T_est[:3, 3] += np.array([off[0], off[1], 0.0]) - shift
        # the cloud is moved to the map inside the kernel, as the simulator maps it (sim/closed_loop.py)
        integrate_sensor_cloud(self.vmap, pts, T_est, self.ctx.rig.depth.max_range_m)
        self.clouds += 1
        if self.shadow is not None:  # the shadow planner's returns since its last call, moved when it plans
            rc = self.recent_clouds
            rc.append((t, pts, T_est))
            while t - rc[0][0] > self.shadow.cloud_keep_ns:
                rc.popleft()

    def _on_trigger(self, t: int, _payload: Any) -> None:
        T = self.pose(t)
        if T is None:
            self.missing_pose["trigger"] += 1
            return
        self.n_triggers += 1
        imgs = self.image_stamps.pop(t, set())
        if self.vmap is None:
            self.model_T.append(T)
            self.model_ids.append(("", t))
            return
        newly = self.gain.mark(self.vmap, T)  # as onboard; its walk also gives each ray's first hit (raycast)
        mk = self.gain.marks
        self.sensed_series.append((t, newly))
        img_cam = self._no_img
        if imgs:
            img_cam = np.zeros(len(self.visual), bool)
            for name in imgs:
                ci = self.cam_index.get(name)
                if ci is not None:
                    img_cam[ci] = True
        self.cov.add(mk.voxel, mk.ijk, mk.distance_m, mk.camera_idx, t, mk.dirs, img_cam)

    def _on_image(self, t: int, cam: str) -> None:
        T = self.pose(t)
        if T is None:
            return
        spec = self.ctx.rig.camera(cam) if cam in {c.name for c in self.ctx.rig.cameras} else None
        if spec is None:
            return
        T_bo = spec.mount.T_base_from_optical()
        Tt = self.true_pose(t)
        self.captures.append(CameraCapture(cam, t, T @ T_bo, None if Tt is None else Tt @ T_bo))

    def _ranges_due(self, lim: int, final: bool) -> None:
        """The range readings stamped before ``lim`` (all if ``final``), in stamp order, through the z
        correction at once. Equivalent to handling each as an event of its own (they were, before the kernel):
        a reading reads only the estimate at its stamp and the corrector, which nothing else changes in range
        mode, and everything that uses the offsets looks them up by stamp (``_offset_at``), so running the
        readings before the other events due (which drain does) changes no result."""
        pend = self._pending_ranges
        pend.sort(key=lambda e: e[0])  # stable: equal stamps keep their arrival order (the heap's sequence)
        k = len(pend) if final else bisect.bisect_left(pend, lim, key=lambda e: e[0])
        if k == 0:
            return
        due = pend[:k]
        del pend[:k]
        if self.shadow is not None:  # its planner's last reading (_last_range_at)
            self._range_t.extend(e[0] for e in due)
            self._range_v.extend(e[1] for e in due)
            if len(self._range_t) > 8192:  # keep the readings from the last one before the first event waiting
                cut = bisect.bisect_left(self._range_t, self.events[0][0] if self.events else lim) - 1
                if cut > 4096:
                    del self._range_t[:cut], self._range_v[:cut]
        if self.zc is None or self.zc.params.mode != "range":
            return
        ts, rs, lo, hi, P, Q = [], [], [], [], [], []
        at = self.est.at
        for t, r, a, b in due:
            pq = at(t)
            if pq is None:
                continue
            ts.append(t)
            rs.append(r)
            lo.append(a)
            hi.append(b)
            P.append(pq[0])
            Q.append(pq[1])
        if ts:
            offs = self.zc.update_range_many(np.array(rs), np.array(P), np.array(Q), np.array(lo), np.array(hi))
            self._zbuf.extend(zip(ts, offs.tolist(), strict=True))

    def _last_range_at(self, t: int) -> float:
        """The last range reading stamped <= t (what the onboard planner had at t), nan if none."""
        i = bisect.bisect_right(self._range_t, t) - 1
        return self._range_v[i] if i >= 0 else math.nan

    def _on_tag(self, t: int, det: M.AprilTagDetection) -> None:
        if self.zc is None or self.zc.params.mode != "apriltag":
            return
        pq = self.est.at(t)
        if pq is None:
            return
        Tb = _T(pq[0], _quat_to_R(pq[1]))
        off = self.zc.update(det, Tb)
        self._zbuf.append((t, off))

    def _on_goal(self, t: int, g: M.PlannerGoal) -> None:
        self.shadow.on_goal(t, g)

    def _on_goal_none(self, t: int, _p: Any) -> None:
        self.shadow._plan_at(t, None)

    def _on_mpc(self, t: int, payload: Any) -> None:
        self.shadow.mpc_event(t, payload)

    # ---------------------------------------------------------------------------------------
    def finish(self, wall0: float) -> ReplayResult:
        ctx = self.ctx
        cov_cols, summary_cov = (self._voxel_table() if self.vmap is not None else self._model_table())
        shadow = self.shadow.result() if self.shadow is not None else {}
        poses = self._pose_table()
        stats = self.log.stats
        start, end = self.log.start_ns, self.log.end_ns
        t_hi = self.t_last_odom if self.t_last_odom is not None else end
        duration = max(0.0, ((t_hi or 0) - (start or 0)) / 1e9) if start is not None else 0.0
        wall = time.perf_counter() - wall0
        z = None
        if self.zc is not None:
            z = {"mode": self.opt.z_correction, "offset_m_final": round(self.zc.offset_m, 4),
                 **self.zc.stats.as_dict()}
            tp = poses.true_position
            ok = np.isfinite(tp[:, 2]) if tp is not None else np.zeros(0, bool)
            if ok.any():  # against /ground_truth/odometry at the pose-table stamps (simulation)
                z["z_error_before_m"] = _err_stats(poses.raw_position[ok, 2] - tp[ok, 2])
                z["z_error_after_m"] = _err_stats(poses.corrected_position[ok, 2] - tp[ok, 2])
        opts = dataclasses.asdict(self.opt)
        opts.update(d_sensed_m=ctx.d_sensed, voxel_size_m=ctx.voxel, coverage_rays_x=ctx.rays_x,
                    coverage_rays_y=ctx.rays_y, triggers=ctx.trigger_mode,
                    tunnel=self.opt.tunnel or (ctx.tunnel.spec.name if ctx.tunnel is not None else None))
        if self.damage is not None:
            self.warnings.append(DAMAGE_WARNING)
        summary = {
            **summary_cov,
            "path_length_m": round(self.path_len, 3),
            "duration_s": round(duration, 3),
            "wall_s": round(wall, 3),
            "real_time_factor": round(duration / wall, 2) if wall > 0 else None,
            "triggers": self.n_triggers,
            "clouds_integrated": self.clouds,
            "images": dict(sorted(self.per_camera_images.items())),
            "z_correction": z,
            "lateral_correction": self._lateral_summary(poses),
            "map_matching": self._mapmatch_summary(poses),
            "shadow": _shadow_summary(shadow),
            "input": {
                "kind": self.log.kind,
                "messages": stats.messages,
                "thinned": stats.thinned,  # not decoded: ground truth beyond the pose table's rate, commands
                "unknown_types": dict(stats.unknown_types),
                "unknown": stats.unknown,
                "nonfinite_skipped": stats.nonfinite + self.nan_poses,
                "reordered": stats.reordered,
                "late_dropped": stats.late_dropped,
                "decode_errors": stats.decode_errors,
                "missing_pose": dict(self.missing_pose),
                "pose_stamps_dropped": self.pose_stamp_dropped,
                "damage": None if self.damage is None else {
                    "offset": getattr(self.damage, "offset", None),
                    "last_good_ns": getattr(self.damage, "last_good_ns", None),
                    "message": str(self.damage)},
                "simulated": ctx.simulated,
            },
            "options": opts,
            "warnings": list(dict.fromkeys(list(stats.warnings) + self.warnings)),
        }
        # messages of types the replay has no decoder for, by type (counted from the log's index, not read)
        from tunnelreport.replay.reader import _converter

        unknown = dict(stats.unknown_types)
        for t in self.topics.values():
            if _converter(t.type, t.name) is None:
                unknown[t.type] = unknown.get(t.type, 0) + t.count
        summary["input"]["unknown_types"] = unknown
        summary["input"]["unknown"] = sum(unknown.values())
        names = tuple(c.name for c in self.visual)
        return ReplayResult(self.vmap, cov_cols, poses, sorted(self.captures, key=lambda c: (c.stamp_ns, c.camera)),
                            shadow, summary, names, ctx.tunnel, ctx.rig, ctx.cfg,
                            summary["warnings"], self.damage, self.sensed_series)

    def _mapmatch_summary(self, poses: PoseTable) -> dict[str, Any] | None:
        if self.mm is None:
            return None
        out: dict[str, Any] = {"mode": "on", **{k: (round(v, 4) if isinstance(v, float) else v)
                                                for k, v in self.mm.stats().items()}}
        tp = poses.true_position
        ok = np.isfinite(tp[:, 0]) if tp is not None else np.zeros(0, bool)
        if ok.any():  # horizontal error against /ground_truth/odometry (simulation)
            out["xy_error_before_m"] = _err_stats(np.linalg.norm(poses.raw_position[ok, :2] - tp[ok, :2], axis=1))
            out["xy_error_after_m"] = _err_stats(
                np.linalg.norm(poses.corrected_position[ok, :2] - tp[ok, :2], axis=1))
        return out

    def _lateral_summary(self, poses: PoseTable) -> dict[str, Any] | None:
        if self.lc is None:
            return None
        out: dict[str, Any] = {"mode": "model", **self.lc.stats.as_dict(),
                               "offset_m_final": [round(float(v), 4) for v in self.lc.offset[:2]]}
        tp = poses.true_position
        ok = np.isfinite(tp[:, 0]) if tp is not None else np.zeros(0, bool)
        if ok.any():  # across the tunnel, against /ground_truth/odometry (simulation)
            s, _, _ = self.ctx.tunnel.centreline.project(tp[ok])
            _, _, n = self.ctx.tunnel.centreline.frame(s)
            out["lateral_error_before_m"] = _err_stats(np.einsum("ij,ij->i", poses.raw_position[ok] - tp[ok], n))
            out["lateral_error_after_m"] = _err_stats(
                np.einsum("ij,ij->i", poses.corrected_position[ok] - tp[ok], n))
        return out

    def _pose_table(self) -> PoseTable:
        """The decimated pose table from the kept raw poses; the corrected ones with the corrections in force
        at each stamp, as :meth:`pose` applies them (frames are integrated after the poses arrive)."""
        rows = self.poses_kept
        if not rows:
            z3, z4 = np.zeros((0, 3)), np.zeros((0, 4))
            return PoseTable(np.zeros(0, np.int64), z3, z4, z3, z4)
        t = np.array([r[0] for r in rows], np.int64)
        P = np.array([r[1] for r in rows])
        Q = np.array([r[2] for r in rows])
        Pc, Qc = P.copy(), Q.copy()
        if self.tum is not None:
            for i, x in enumerate(t.tolist()):
                pq = self.tum.at(x)
                Pc[i], Qc[i] = pq if pq is not None else (np.nan, np.nan)
        if self._zbuf:
            Pc[:, 2] += _in_force_many(self._zbuf, t, 1)[:, 0]
        if self._mbuf_t:
            for i, x in enumerate(t.tolist()):
                Tm = self.match_T(x)
                if Tm is not None:  # (applied after the z offset, as in pose())
                    Pc[i] = Tm[:3, :3] @ Pc[i] + Tm[:3, 3]
                    Qc[i] = matrix_to_quat_xyzw(Tm[:3, :3] @ _quat_to_R(Qc[i]))
        if self._lbuf:
            Pc[:, :2] += _in_force_many(self._lbuf, t, 2)
        Pt = Qt = None
        if self.gt_kept:
            nanp, nanq = np.full(3, np.nan), np.full(4, np.nan)
            Pt = np.array([self.gt_kept.get(int(x), (nanp, nanq))[0] for x in t])
            Qt = np.array([self.gt_kept.get(int(x), (nanp, nanq))[1] for x in t])
        return PoseTable(t, P, Q, Pc, Qc, Pt, Qt)

    def _voxel_table(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        from tunnelreport.gsd.equation import gsd_mm, smallest_defect_mm
        from tunnelreport.mapping import kernels as K
        from tunnelreport.mapping.voxel_map import to_arrays

        vmap = self.vmap
        self.cov.flush()
        a = to_arrays(vmap)
        occ = a["state"] == 2
        ijk = a["ijk"][occ].astype(np.int64)
        centre = a["centre_m"][occ]
        cls = a["surface_class"][occ]
        map_min = a["min_dist_m"][occ].astype(np.float64)
        n = len(ijk)
        normals = np.full((n, 3), np.nan)
        if n:
            lo, hi = ijk.min(axis=0), ijk.max(axis=0)
            g_ijk, g_nrm, _ = K.gather_surface(vmap.hkeys, vmap.hvals, vmap.blk, vmap.flags, lo, hi)
            gk = VoxelCoverage.pack(g_ijk)
            order = np.argsort(gk)
            pos = np.searchsorted(gk[order], VoxelCoverage.pack(ijk))
            pos = np.clip(pos, 0, max(0, len(gk) - 1))
            ok = len(gk) > 0
            if ok:
                match = gk[order][pos] == VoxelCoverage.pack(ijk)
                nn = g_nrm[order][pos]
                ln = np.linalg.norm(nn, axis=1)
                good = match & (ln > 1e-9)
                normals[good] = nn[good] / ln[good, None]
        # coverage rows for the occupied voxels
        keys = VoxelCoverage.pack(ijk)
        cv = self.cov
        r = np.searchsorted(cv.keys, keys)
        r = np.clip(r, 0, max(0, len(cv.keys) - 1))
        have = (len(cv.keys) > 0) & (cv.keys[r] == keys) if len(cv.keys) else np.zeros(n, bool)

        def col(arr, fill, dtype=None):
            out = np.full(n, fill, dtype or arr.dtype)
            if len(cv.keys):
                out[have] = arr[r[have]]
            return out

        d = col(cv.d, np.inf)
        d[~np.isfinite(d)] = np.nan
        cam = col(cv.cam, -1)
        stamp = col(cv.stamp, -1)
        views = col(cv.views, 0)
        dirs = np.full((n, 3), np.nan)
        if len(cv.keys):
            dirs[have] = cv.dir[r[have]]
        cosi = np.abs(np.einsum("ij,ij->i", normals, dirs))
        inc = np.degrees(np.arccos(np.clip(cosi, 0.0, 1.0)))
        g1 = np.array([float(gsd_mm(1.0, c.sensor_width_mm, c.width_px, c.focal_length_mm)) for c in self.visual]
                      + [np.nan])
        g = g1[np.where(cam >= 0, cam, len(g1) - 1)] * d
        g_obl = g / np.clip(cosi, math.cos(math.radians(89.9)), 1.0)
        g_obl = np.where(np.isfinite(cosi), g_obl, g)
        inc = np.where(np.isfinite(cosi), inc, np.nan)
        img_d = col(cv.img_d, np.inf)
        img_d[~np.isfinite(img_d)] = np.nan
        s_ch = np.full(n, np.nan)
        u_ring = np.full(n, np.nan)
        if self.ctx.tunnel is not None and n:
            s_ch, y_l, z_l = self.ctx.tunnel.local_coordinates(centre)
            u_ring = ring_coordinate(self.ctx.tunnel.profile, y_l, z_l)
        ds = self.ctx.d_sensed
        sensed = (map_min <= ds) & (cls != 1)
        cols = {
            "x_m": centre[:, 0], "y_m": centre[:, 1], "z_m": centre[:, 2],
            "chainage_m": s_ch, "ring_m": u_ring,
            "surface_class": cls.astype(np.uint8),
            "normal_x": normals[:, 0], "normal_y": normals[:, 1], "normal_z": normals[:, 2],
            "min_dist_m": d, "incidence_deg": inc, "gsd_mm": g, "gsd_oblique_mm": g_obl,
            "smallest_defect_mm": np.asarray(smallest_defect_mm(g_obl)),
            "n_views": views.astype(np.int32), "best_camera": cam.astype(np.int16), "best_stamp_ns": stamp,
            "best_image_camera": col(cv.img_cam, -1), "best_image_stamp_ns": col(cv.img_stamp, -1),
            "best_image_dist_m": img_d, "sensed": sensed, "map_min_dist_m": map_min,
        }
        # figures: surface voxels that are not floor, seen by an inspection ray at any distance
        not_floor = cls != 1
        obs = not_floor & np.isfinite(d)
        n_obs = int(obs.sum())
        cum = []
        d_mm = np.floor(np.where(obs, d, 0.0) * 1000.0 + 0.5)  # compared in mm, as sensing is (Eq. 6)
        for dd in np.arange(0.25, 6.0 + 1e-9, 0.25):
            pct = 100.0 * float((obs & (d_mm <= round(dd * 1000.0))).sum()) / n_obs if n_obs else 0.0
            cum.append([round(float(dd), 3), round(pct, 3)])
        per_cam = {}
        for i, c in enumerate(self.visual):
            sel = obs & (cam == i)
            per_cam[c.name] = {
                "voxels_best": int(sel.sum()),
                "voxels_sensed_best": int((sel & (d <= ds)).sum()),
                "median_dist_m": _r(np.median(d[sel])) if sel.any() else None,
                "median_gsd_mm": _r(np.median(g_obl[sel])) if sel.any() else None,
                "images": self.per_camera_images.get(c.name, 0),
            }
        voxels_sensed = int(sensed.sum())
        summary = {
            "coverage_source": "map",
            "d_sensed_m": ds,
            "voxels_mapped": int(not_floor.sum()),
            "voxels_occupied": int(n),
            "voxels_observed": n_obs,
            "voxels_sensed": voxels_sensed,
            "sensed_pct": round(100.0 * voxels_sensed / n_obs, 3) if n_obs else 0.0,
            "cumulative_pct_by_distance": cum,
            "median_gsd_mm": _r(np.nanmedian(g_obl[obs])) if n_obs else None,
            "per_camera": per_cam,
            "chainage_range_m": ([_r(np.nanmin(s_ch[obs])), _r(np.nanmax(s_ch[obs]))]
                                 if n_obs and np.isfinite(s_ch[obs]).any() else None),
        }
        return cols, summary

    def _model_table(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Coverage on the tunnel model (no depth topic): one row per lining cell seen."""
        from tunnelreport.geometry.tunnel import Region
        from tunnelreport.gsd.coverage import SurfaceCoverage, cumulative_pct_by_distance, observe

        tunnel = self.ctx.tunnel
        cams = self.visual
        covm = SurfaceCoverage.empty(tunnel, cams, cell_m=self.ctx.voxel)
        Ts = np.asarray(self.model_T).reshape(-1, 4, 4)
        stamps = np.array([s for _, s in self.model_ids], np.int64)
        if len(Ts):
            observe(covm, tunnel, cams, Ts, rays_x=self.ctx.rays_x, rays_y=self.ctx.rays_y)
        n_s, n_u = covm.shape
        S, U = np.meshgrid(0.5 * (covm.s_edges[:-1] + covm.s_edges[1:]), 0.5 * (covm.u_edges[:-1] + covm.u_edges[1:]),
                           indexing="ij")
        seen = np.isfinite(covm.min_dist_m)
        s, u = S[seen], U[seen]
        xyz = tunnel.surface_point(s, u) if seen.any() else np.zeros((0, 3))
        region = np.broadcast_to(covm.region, covm.shape)[seen]
        cls = np.select([region == Region.FLOOR, region == Region.WALL, region == Region.CEILING], [1, 2, 3], 0)
        d = covm.min_dist_m[seen]
        cap = covm.best_capture[seen]
        g, go = covm.gsd_mm[seen], covm.gsd_oblique_mm[seen]
        nn = np.full((len(d), 3), np.nan)
        cols = {
            "x_m": xyz[:, 0], "y_m": xyz[:, 1], "z_m": xyz[:, 2], "chainage_m": s, "ring_m": u,
            "surface_class": cls.astype(np.uint8), "normal_x": nn[:, 0], "normal_y": nn[:, 1], "normal_z": nn[:, 2],
            "min_dist_m": d, "incidence_deg": np.degrees(covm.incidence_rad[seen]), "gsd_mm": g,
            "gsd_oblique_mm": go, "smallest_defect_mm": 2.0 * go, "n_views": covm.n_views[seen].astype(np.int32),
            "best_camera": covm.best_camera[seen].astype(np.int16),
            "best_stamp_ns": np.where(cap >= 0, stamps[np.clip(cap, 0, max(0, len(stamps) - 1))] if len(stamps)
                                      else -1, -1),
            "best_image_camera": covm.best_camera[seen].astype(np.int16),
            "best_image_stamp_ns": np.where(cap >= 0, stamps[np.clip(cap, 0, max(0, len(stamps) - 1))]
                                            if len(stamps) else -1, -1),
            "best_image_dist_m": d, "sensed": (d <= self.ctx.d_sensed) & (cls != 1), "map_min_dist_m": d,
        }
        lining = covm.mask("lining")
        obs = seen & lining
        n_obs = int(obs.sum())
        sensed = int((obs & (covm.min_dist_m <= self.ctx.d_sensed)).sum())
        summary = {
            "coverage_source": "tunnel-model",
            "d_sensed_m": self.ctx.d_sensed,
            "voxels_observed": n_obs,
            "voxels_sensed": sensed,
            "sensed_pct": round(100.0 * sensed / n_obs, 3) if n_obs else 0.0,
            "cumulative_pct_by_distance": [
                [dd, round(100.0 * float((obs & (covm.min_dist_m <= dd)).sum()) / n_obs, 3) if n_obs else 0.0]
                for dd, _ in cumulative_pct_by_distance(covm, "lining")],
            "wall_pct_within_d_sensed": round(covm.pct_within(self.ctx.d_sensed, "wall"), 3),
            "per_camera": {c.name: {"cells_best": int((covm.best_camera[obs] == i).sum()),
                                    "images": self.per_camera_images.get(c.name, 0)} for i, c in enumerate(cams)},
        }
        return cols, summary


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd)


def _err_stats(e: np.ndarray) -> dict[str, float]:
    return {"rms": _r(np.sqrt(np.mean(e * e))), "max_abs": _r(np.max(np.abs(e))), "final": _r(e[-1])}


def _shadow_summary(sh: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if "planner" in sh:
        p = sh["planner"]
        out["planner"] = {k: v for k, v in p.items() if k != "decisions"}
    if "mpc" in sh:
        out["mpc"] = {k: v for k, v in sh["mpc"].items() if k != "windows"}
    return out


# =============================================================================================
# Planner / MPC shadow


class _Shadow:
    """Re-runs the planner at logged decisions and the MPC on windows of logged state and reference."""

    def __init__(self, eng: _Engine) -> None:
        self.eng = eng
        ctx = eng.ctx
        self.planner = None
        self.planner_error: str | None = None
        self.decisions: list[dict[str, Any]] = []
        self.next_plan = None
        self.every_plan = int(eng.opt.shadow_planner_every_s * _NS)
        self.have_goals = C.PLANNER_GOAL in eng.topics
        if self.every_plan == 0 and not self.have_goals:
            self.every_plan = 5 * _NS  # a log without decisions: a spot check every 5 s
        self._last_plan_t: int | None = None
        # the engine keeps the clouds of this span for the shadow planner's next call (see _plan_at)
        self.cloud_keep_ns = max(_NS, self.every_plan) + _NS
        self.mpc = None
        self.mpc_error: str | None = None
        self.refs: list[tuple[int, M.Reference]] = []  # logged references (stamp, message), by stamp
        self.logged_cmd: dict[int, np.ndarray] = {}
        self.mpc_rows: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # (t, shadow cmd, logged, err)
        self.win_every = int(eng.opt.shadow_mpc_every_s * _NS)
        self.win_len = int(eng.opt.shadow_mpc_window_s * _NS)
        self.win_count = 0
        self.mpc_period = int(round(_NS / float(ctx.cfg.get("mpc_rate_hz", 50.0))))

    # ---- planner --------------------------------------------------------------------------
    def _make_planner(self):
        ctx = self.eng.ctx
        if ctx.planner_name is None or ctx.tunnel is None:
            self.planner_error = "no planner name or tunnel model in the log"
            return None
        try:
            from tunnelreport.config import load_dataclass
            from tunnelreport.planner.base import Limits, make_planner

            lim = load_dataclass(Limits, ctx.cfg.get("limits", {}), "log config limits") if ctx.cfg else Limits()
            s0 = float(ctx.cfg.get("start_s", 2.0))
            _, t0, _ = ctx.tunnel.centreline.frame(s0)
            axis_yaw = math.atan2(t0[0, 1], t0[0, 0])
            extent = max(5.0, ctx.tunnel.length - s0 - 8.0)
            return make_planner(ctx.planner_name, d_sensed=ctx.d_sensed, limits=lim, extent_m=extent,
                                axis_yaw=axis_yaw, rig=ctx.rig, mission=ctx.cfg.get("mission", "explore"),
                                goal_distance_m=float(ctx.cfg.get("goal_distance_m", 25.0)),
                                seed=int(ctx.cfg.get("seed", 0)), tunnel=ctx.tunnel)
        except Exception as e:  # noqa: BLE001 - a shadow failure must not stop the replay
            self.planner_error = f"{type(e).__name__}: {e}"
            return None

    def on_goal(self, t: int, g: M.PlannerGoal) -> None:
        if self.next_plan is None:
            self.next_plan = t
        if t < self.next_plan:
            return
        self.next_plan = t + self.every_plan
        self._plan_at(t, g)

    def _plan_at(self, t: int, g: M.PlannerGoal | None) -> None:
        eng = self.eng
        if self.planner is None and self.planner_error is None:
            self.planner = self._make_planner()
        if self.planner is None:
            return
        T = eng.pose(t)
        pq = eng.est.at(t)
        if T is None or pq is None:
            return
        from tunnelreport.planner.base import PlannerInput

        yaw = math.atan2(T[1, 0], T[0, 0])  # matrix_to_rpy's yaw, without its array overhead (every decision)
        v = T[:3, :3] @ self._vel_at(t)
        # what the simulator hands its planner: the returns of the clouds since the planner's last call
        # (the shadow's last call here; the last second at the first). Far-clip points (no return, at max
        # range along the ray) only clear the map: they are not surfaces
        lo = t - _NS if self._last_plan_t is None else self._last_plan_t
        self._last_plan_t = t
        rmax = eng.ctx.rig.depth.max_range_m
        clouds = [p[p[:, 2] <= rmax].astype(np.float64) @ Tc[:3, :3].T + Tc[:3, 3]
                  for (tc, p, Tc) in eng.recent_clouds if lo < tc <= t]
        pts = np.vstack(clouds) if clouds else None
        tic = time.perf_counter()
        try:
            sp = self.planner.plan(PlannerInput(t, T[:3, 3].copy(), yaw, v, pts, range_m=eng._last_range_at(t),
                                                onboard_map=eng.vmap))
        except Exception as e:  # noqa: BLE001
            self.planner_error = f"{type(e).__name__}: {e}"
            self.planner = None
            return
        row = {"stamp_ns": t, "shadow_goal": sp.position.tolist(), "shadow_yaw": float(sp.yaw),
               "planner_ms": round((time.perf_counter() - tic) * 1e3, 3)}
        if g is not None:
            row["logged_goal"] = g.position.tolist()
            row["logged_yaw"] = float(g.yaw_rad)
            row["goal_distance_m"] = round(float(np.linalg.norm(sp.position - g.position)), 4)
        self.decisions.append(row)

    def _vel_at(self, t: int) -> np.ndarray:
        """The logged linear velocity (child frame) of the last odometry sample stamped <= t."""
        est = self.eng.est
        i = est.index_at_or_before(t)
        v = est.x[i] if i >= 0 else None
        return np.asarray(v, float) if v is not None else np.zeros(3)

    # ---- MPC ------------------------------------------------------------------------------
    def on_odometry(self, msg: M.Odometry) -> None:
        t = msg.stamp_ns
        if not self.have_goals:
            if self.next_plan is None:
                self.next_plan = t
            if t >= self.next_plan:
                self.next_plan = t + self.every_plan
                self.eng.push(t, 3, "goal_none", None)
        # the MPC tick at t used the odometry sample stamped t (sim/closed_loop.py); windows of
        # shadow_mpc_window_s every shadow_mpc_every_s, each started from the logged state
        # MPC ticks: the first odometry sample at or after each period (the grid itself on simulated logs)
        if self.win_len <= 0 or (self._next_tick is not None and t < self._next_tick):
            return
        self._tick(t, lambda: msg)

    def _tick(self, t: int, message: Callable[[], M.Odometry]) -> None:
        """An MPC tick at odometry stamp ``t``: the next tick's time, and an event when t is in a window
        (``message()`` gives the sample, built only then)."""
        self._next_tick = (t if self._next_tick is None else self._next_tick) + self.mpc_period
        if self._next_tick <= t:  # a gap in the odometry: restart the tick grid here
            self._next_tick = t + self.mpc_period
        if self.t0 is None:
            self.t0 = t
        k, off = divmod(t - self.t0, max(1, self.win_every))
        if off < self.win_len:
            self.eng.push(t, 4, "mpc", (int(k), message()))

    def on_odometry_batch(self, b: M.OdometryBatch, rows: np.ndarray) -> None:
        """:meth:`on_odometry` for the accepted samples ``rows`` of a batch (Python only at plans and ticks)."""
        t = b.stamp_ns[rows]
        tl = t.tolist()
        n = len(tl)
        if not self.have_goals:
            i = 0
            while i < n:
                if self.next_plan is None:
                    self.next_plan = tl[i]
                i = bisect.bisect_left(tl, self.next_plan, i)
                if i >= n:
                    break
                self.next_plan = tl[i] + self.every_plan
                self.eng.push(tl[i], 3, "goal_none", None)
                i += 1
        if self.win_len <= 0:
            return
        i = 0
        while i < n:
            if self._next_tick is not None:
                i = bisect.bisect_left(tl, self._next_tick, i)
                if i >= n:
                    break
            r = int(rows[i])
            self._tick(tl[i], lambda r=r: b.message(r))
            i += 1

    t0: int | None = None
    _win_k: int = -1
    _next_tick: int | None = None

    def mpc_event(self, t: int, payload: tuple[int, M.Odometry]) -> None:
        k, msg = payload
        if k != self._win_k:
            self._win_k = k
            self.win_count += 1
            self._reset_mpc(msg)
        self._mpc_step(msg)

    def _onboard_p(self, msg: M.Odometry) -> np.ndarray:
        """The position the onboard MPC used: the logged odometry, the map matcher's correction and the z
        correction at its stamp."""
        eng = self.eng
        p = np.asarray(msg.position, float)
        Tm = eng.match_T(msg.stamp_ns)
        if Tm is not None:
            p = Tm[:3, :3] @ p + Tm[:3, 3]
        if eng.zc is None:
            return p
        return p + (0.0, 0.0, eng._offset_at(msg.stamp_ns))

    def _onboard_R(self, msg: M.Odometry) -> np.ndarray:
        R = _quat_to_R(msg.quat_xyzw)
        Tm = self.eng.match_T(msg.stamp_ns)
        return R if Tm is None else Tm[:3, :3] @ R

    def _reset_mpc(self, msg: M.Odometry) -> None:
        if self.mpc_error is not None:
            return
        try:
            if self.mpc is None:
                from tunnelreport.config import load_dataclass
                from tunnelreport.control import vehicle
                from tunnelreport.control.mpc import LinearMPC, MPCParams
                from tunnelreport.planner.base import Limits

                cfg = self.eng.ctx.cfg
                lim = load_dataclass(Limits, cfg.get("limits", {}), "log config limits") if cfg else Limits()
                mp = dataclasses.replace(MPCParams(), rate_hz=float(cfg.get("mpc_rate_hz", 50.0)),
                                         v_max_m_s=lim.v_max_m_s, a_max_m_s2=lim.a_max_m_s2,
                                         yaw_rate_max_rad_s=lim.yaw_rate_max_rad_s)
                self.mpc = LinearMPC(mp, vehicle.VehicleParams())
                self._vehicle = vehicle
            from tunnelreport.geometry.se3 import matrix_to_rpy

            R = self._onboard_R(msg)
            rpy = matrix_to_rpy(R)
            st = self._vehicle.hover_state(self._onboard_p(msg), float(rpy[2]))
            st[3:6] = R @ msg.linear_velocity
            st[6], st[7] = rpy[0], rpy[1]
            self.mpc.reset(st)
            self._warm = 0
        except Exception as e:  # noqa: BLE001
            self.mpc_error = f"{type(e).__name__}: {e}"

    def command_wanted(self, t: int) -> bool:
        """The reader's filter of logged commands (log time ``t``): only those near an MPC window are decoded
        (a 1 s margin either side; :meth:`on_message` keeps those stamped inside it)."""
        if self.win_len <= 0:
            return False
        if self.t0 is None:
            return True
        off = (t - self.t0) % max(1, self.win_every)
        return off < self.win_len + _NS or off > self.win_every - _NS

    def on_message(self, msg: Any) -> None:
        if isinstance(msg, M.Reference):
            if not self.refs or msg.stamp_ns >= self.refs[-1][0]:
                self.refs.append((msg.stamp_ns, msg))
                if len(self.refs) > 4096:  # (a window of 1 s at most is ever looked back)
                    del self.refs[:2048]
        elif isinstance(msg, M.AttitudeCommand):
            # (before the first odometry sample the windows are not placed yet: keep, they are looked up by stamp)
            if self.t0 is None or (msg.stamp_ns - self.t0) % max(1, self.win_every) < self.win_len:
                self.logged_cmd[msg.stamp_ns] = np.array([msg.roll_rad, msg.pitch_rad, msg.yaw_rate_rad_s,
                                                          msg.vertical_velocity_m_s])

    def _ref_at(self, t: int) -> M.Reference | None:
        """The last logged reference stamped <= t (the one the onboard MPC tracked at t)."""
        i = bisect.bisect_right(self.refs, t, key=lambda e: e[0]) - 1
        return self.refs[i][1] if i >= 0 else None

    def _mpc_step(self, msg: M.Odometry) -> None:
        r = self._ref_at(msg.stamp_ns)
        if self.mpc is None or r is None or self.mpc_error is not None:
            return
        from tunnelreport.geometry.se3 import matrix_to_rpy

        R = self._onboard_R(msg)
        rpy = matrix_to_rpy(R)
        v_w = R @ msg.linear_velocity
        try:
            p_on = self._onboard_p(msg)
            u = np.asarray(self.mpc.step(p_on, v_w, float(rpy[0]), float(rpy[1]), float(rpy[2]), r.position,
                                         r.velocity, float(r.yaw_rad)), float)
        except Exception as e:  # noqa: BLE001
            self.mpc_error = f"{type(e).__name__}: {e}"
            return
        self._warm += 1
        err = self._onboard_p(msg) - r.position
        # the first 0.5 s of a window settle the observer and the warm start
        if self._warm > int(0.5 * _NS / self.mpc_period):
            self.mpc_rows.append((msg.stamp_ns, u, None, err))

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        dec = self.decisions
        d = np.array([x["goal_distance_m"] for x in dec if "goal_distance_m" in x])
        out["planner"] = {
            "planner": self.eng.ctx.planner_name,
            "decisions": dec,
            "n": len(dec),
            "every_s": self.every_plan / _NS,  # 0: every logged decision
            "goal_distance_m_median": _r(np.median(d)) if len(d) else None,
            "goal_distance_m_max": _r(np.max(d)) if len(d) else None,
            "planner_ms_median": _r(np.median([x["planner_ms"] for x in dec])) if dec else None,
            "error": self.planner_error,
        }
        # logged command of each shadow tick: same stamp, or the nearest within half an MPC period
        ct = np.array(sorted(self.logged_cmd), np.int64)
        rows = []
        for r in self.mpc_rows:
            if not len(ct):
                break
            j = int(np.searchsorted(ct, r[0]))
            best = min((abs(int(ct[i]) - r[0]), i) for i in (j - 1, j) if 0 <= i < len(ct))
            if best[0] <= self.mpc_period // 2:
                rows.append((r[0], r[1], self.logged_cmd[int(ct[best[1]])], r[3]))
        mpc: dict[str, Any] = {"windows": self.win_count, "steps": len(self.mpc_rows), "error": self.mpc_error}
        if self.mpc_rows:
            e = np.array([r[3] for r in self.mpc_rows])
            mpc["tracking_rms_m"] = [_r(x) for x in np.sqrt(np.mean(e * e, axis=0))]
        if rows:
            du = np.array([r[1] - r[2] for r in rows])
            rms = np.sqrt(np.mean(du * du, axis=0))
            mpc["command_rms_diff"] = {"roll_rad": _r(rms[0], 5), "pitch_rad": _r(rms[1], 5),
                                       "yaw_rate_rad_s": _r(rms[2], 5), "vertical_velocity_m_s": _r(rms[3], 5)}
            mpc["matched"] = len(rows)
        out["mpc"] = mpc
        return out
