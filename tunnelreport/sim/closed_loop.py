"""The closed loop: sensors -> onboard stack (planner -> MPC) -> vehicle, written as time windows.

Time is discretised by the MPC tick (default 50 Hz). Inside a tick the plant is integrated at the
odometry rate (200 Hz, itself integrated with 1 kHz RK4 substeps by the vehicle model), so the true
and the estimated odometry are sampled without interpolation. Every ``window_s`` the messages
produced in the window are handed to the sink as bulk arrays (odometry, range, commands) plus a
list of other messages; the sink merges them in time order. This keeps the per-message Python
overhead out of the loop (a 1750 s flight holds ~700k odometry messages).

The onboard side sees only what a real drone would: estimated odometry, depth points transformed
with the estimated pose, the range reading. Ground truth is used for physics, sensor synthesis and
the collision check, and is logged on ``/ground_truth/odometry`` for evaluation only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from tunnelreport import messages as M
from tunnelreport.geometry.se3 import (
    R_LINK_FROM_OPTICAL,
    quat_xyzw_to_matrix,
    rpy_to_quat_xyzw,
    rpy_to_quat_xyzw_one,
    yaw_to_quat_xyzw,
)
from tunnelreport.sim.sensors import DepthCamera, DriftingOdometry, Rangefinder
from tunnelreport.sim.world import SimConfig


@dataclass
class Window:
    """Messages of one time window, fixed-layout ones as arrays."""

    t0_ns: int
    odom_stamps: np.ndarray
    odom_pos: np.ndarray
    odom_quat: np.ndarray
    odom_lin: np.ndarray
    odom_ang: np.ndarray
    gt_pos: np.ndarray
    gt_quat: np.ndarray
    gt_lin: np.ndarray
    gt_ang: np.ndarray
    range_stamps: np.ndarray
    ranges: np.ndarray
    cmd_stamps: np.ndarray
    cmds: np.ndarray  # (N, 4) roll, pitch, yaw_rate, vz
    other: list[Any] = field(default_factory=list)


class Sink(Protocol):
    def write_window(self, w: Window) -> None: ...


@dataclass
class Event:
    stamp_ns: int
    kind: str
    detail: str


@dataclass
class FlightResult:
    duration_s: float
    wall_s: float
    path_length_m: float
    collisions: int
    events: list[Event]
    topics: dict[str, int]
    true_positions: np.ndarray  # (K, 3) at the MPC rate, for quick checks
    est_positions: np.ndarray
    stats: dict[str, Any]
    sensed_series: list[tuple[int, int]] = field(default_factory=list)  # (trigger stamp, newly sensed voxels)
    trigger_stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    trigger_T_true: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    trigger_T_est: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))  # z-corrected if enabled
    trigger_z_offset: np.ndarray = field(default_factory=lambda: np.zeros(0))
    trigger_p_raw: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # the odometry's own position


def _quat_batch(roll, pitch, yaw) -> np.ndarray:
    return rpy_to_quat_xyzw(np.asarray(roll), np.asarray(pitch), np.asarray(yaw))


def _T_from(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _R_one(roll: float, pitch: float, yaw: float) -> list[list[float]]:
    """:func:`_R_batch` of one attitude in scalar arithmetic (the same operations in the same order)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]


def _R_batch(roll, pitch, yaw) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def static_transforms(rig, cfg: SimConfig) -> M.TFMessage:
    """Sensor mounts on /tf_static: base_link -> <sensor>_link -> <sensor>_optical_frame."""
    from tunnelreport.geometry.se3 import matrix_to_quat_xyzw

    tfs = []
    q_opt = matrix_to_quat_xyzw(R_LINK_FROM_OPTICAL)
    mounts = [(c.name, c.mount) for c in rig.cameras] + [("depth", rig.depth.mount)]
    for name, mount in mounts:
        q = matrix_to_quat_xyzw(mount.R_base_from_link())
        tfs.append(M.Transform(0, "base_link", f"{name}_link", np.array(mount.xyz_m), q))
        tfs.append(M.Transform(0, f"{name}_link", f"{name}_optical_frame", np.zeros(3), q_opt))
    rf = rig.rangefinder.mount
    tfs.append(M.Transform(0, "base_link", "rangefinder_link", np.array(rf.xyz_m),
                           matrix_to_quat_xyzw(rf.R_base_from_link())))
    return M.TFMessage(tuple(tfs), static=True, topic="/tf_static")


def run_flight(cfg: SimConfig, world: Any, sink: Sink,
               progress: Callable[[float], None] | None = None) -> FlightResult:
    """Fly ``cfg`` in ``world`` (tunnel, rig, defects, planner factory, mpc factory); see module doc.

    ``world`` provides: ``tunnel``, ``rig``, ``defects`` (or None), ``planner`` (a Planner),
    ``controller`` (an object with ``step(p, v, roll, pitch, yaw, ref_p, ref_v, ref_yaw) -> cmd``
    and ``reset(state)``), ``vehicle`` (module with ``step``), ``vehicle_params``, and
    ``render(camera_spec, T_map_from_optical, v_map, rng) -> Image`` or None, and optionally
    ``command_schedule(t) -> cmd | None`` (identification flights: open-loop commands override the MPC).
    """
    wall0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    rng_depth, rng_range, rng_odom, rng_img, rng_noise = (np.random.default_rng(s)
                                                          for s in rng.integers(0, 2**63, 5))
    tunnel, rig = world.tunnel, world.rig
    veh = world.vehicle
    vp = world.vehicle_params
    depth_cam = DepthCamera(rig.depth, cfg.depth_width_px, cfg.depth_height_px)
    zc = None
    if cfg.z_correction != "off":  # online z correction (localization/): the map -> odom z offset
        from tunnelreport.localization.zcorrect import ZCorrectionParams, ZCorrector

        zc = ZCorrector.for_rig(rig, ZCorrectionParams(mode=cfg.z_correction), tunnel)
    z_off = 0.0
    vmap = getattr(world, "onboard_map", None)
    mm = None
    if cfg.map_matching == "on" and vmap is not None:  # online x, y, yaw correction against the onboard map
        from tunnelreport.localization.mapmatch import MapMatcher

        mm = MapMatcher()
    rangefinder = Rangefinder(rig.rangefinder)
    odo = DriftingOdometry(cfg.drift, rng_odom)

    c0, t0v, n0 = tunnel.centreline.frame(cfg.start_s)
    yaw0 = math.atan2(t0v[0, 1], t0v[0, 0])
    p0 = c0[0] + cfg.start_lateral_m * n0[0] + np.array([0.0, 0.0, cfg.start_height_m])
    state = veh.hover_state(p0, yaw0)
    world.controller.reset(state)

    dt = 1.0 / cfg.mpc_rate_hz
    n_sub = max(1, round(cfg.odometry_rate_hz / cfg.mpc_rate_hz))
    dt_odom = dt / n_sub
    n_ticks = int(round(cfg.duration_s / dt))
    depth_every = max(1, round(cfg.mpc_rate_hz / cfg.depth_rate_hz))
    plan_every = max(1, round(cfg.mpc_rate_hz / cfg.planner_rate_hz))
    range_every = max(1, round(cfg.odometry_rate_hz / cfg.range_rate_hz))
    odom_ns = round(dt_odom * 1e9)

    def trig_stamp(i: int) -> int:
        return int(round(i * 1e9 / rig.trigger_rate_hz / odom_ns)) * odom_ns

    # images on every img_every-th trigger (--image-rate divides the rig's 15 Hz)
    img_every = max(1, round(rig.trigger_rate_hz / cfg.image_rate_hz)) if cfg.images and cfg.image_rate_hz > 0 else 0
    n_trig = 0
    sensed_series: list[tuple[int, int]] = []
    trig_log: list[tuple] = []  # (stamp, T true, T estimated, z offset, raw odometry position)
    from tunnelreport.mapping.voxel_map import integrate_sensor_cloud
    win_ticks = max(1, int(round(cfg.window_s / dt)))

    counts: dict[str, int] = {}
    events: list[Event] = []
    path_len = 0.0
    true_log = np.zeros((n_ticks + 1, 3))
    est_log = np.zeros((n_ticks + 1, 3))
    true_log[0] = state[:3]
    est_log[0] = state[:3]
    setpoint = None
    cmd = np.zeros(4)
    est_p, est_yaw = state[:3].copy(), float(state[8])
    # the estimated attitude (roll, pitch, yaw) the onboard stack uses: exactly what /odometry logs, VIO
    # jitter included, so that replaying the log rebuilds the onboard map bit for bit
    est_att = state[6:9].copy()
    est_q = np.array(rpy_to_quat_xyzw_one(*est_att))  # its quaternion, as /odometry logs it
    att_sigma = cfg.drift.attitude_noise_rad if cfg.drift.enabled else 0.0
    stats: dict[str, Any] = {"mpc_step_s": [], "planner_s": [], "depth_s": [], "map_s": [], "mark_s": [],
                             "physics_s": [], "range_s": [], "mapmatch_s": [], "render_s": 0.0}
    other: list[Any] = [static_transforms(rig, cfg)]  # camera_info goes out with every image

    buf: dict[str, list] = {k: [] for k in ("ts", "tp", "ep", "eq", "cs", "cm", "rs", "rr")}
    crashed = False
    pending_pts: list[np.ndarray] = []
    done_at: int | None = None
    last_tick_forced = False
    win_start_tick = 0
    for k in range(n_ticks):
        t_ns = int(round(k * dt * 1e9))
        # ---- onboard perception and planning (estimated pose only) ----
        dyaw = odo.yaw_error
        if k % depth_every == 0:
            tic = time.perf_counter()
            T_true = _T_from(state[:3], _R_one(state[6], state[7], state[8]))
            pts_opt = depth_cam.capture(tunnel, T_true, rng_depth)
            mm_s = 0.0  # the matcher's share of this block (timed on its own)
            other.append(M.PointCloud(t_ns, pts_opt, frame_id="depth_optical_frame"))
            if mm is None:
                T_est = _T_from(est_p + (0.0, 0.0, z_off), _R_one(*est_att)) @ depth_cam.T_base_from_optical
            else:
                # the attitude exactly as /odometry carries it (quaternion), so that replay matches bit for bit
                T_odom = _T_from(est_p + (0.0, 0.0, z_off), quat_xyzw_to_matrix(est_q))
                tic_mm = time.perf_counter()
                mm.update(vmap, pts_opt, (mm.T @ T_odom) @ depth_cam.T_base_from_optical)
                mm_s = time.perf_counter() - tic_mm
                stats["mapmatch_s"].append(mm_s)
                T_est = (mm.T @ T_odom) @ depth_cam.T_base_from_optical
            if zc is not None or mm is not None:
                t_c = (mm.T[:3, 3] if mm is not None else np.zeros(3)) + (0.0, 0.0, z_off)
                q_c = yaw_to_quat_xyzw(mm.yaw if mm is not None else 0.0)
                other.append(M.TFMessage((M.Transform(t_ns, "map", "odom", t_c, q_c),), static=False))
            pts_odom = pts_opt.astype(np.float64) @ T_est[:3, :3].T + T_est[:3, 3]
            # the planner sees returns only; far-clip points (no return) just clear the map
            pending_pts.append(pts_odom[pts_opt[:, 2] <= rig.depth.max_range_m])
            stats["depth_s"].append(time.perf_counter() - tic - mm_s)
            if vmap is not None:
                tic = time.perf_counter()
                # moved to the map inside the kernel (replay maps the logged cloud the same way)
                integrate_sensor_cloud(vmap, pts_opt, T_est, rig.depth.max_range_m)
                stats["map_s"].append(time.perf_counter() - tic)
        est_v = _yaw_rotate(state[3:6], dyaw) * odo.scale
        # the onboard estimate: odometry, z offset, and the map matcher's x, y, yaw correction
        nav_p = est_p + (0.0, 0.0, z_off)
        nav_yaw, nav_v, nav_att = est_yaw, est_v, est_att
        if mm is not None:
            nav_p = mm.correct_point(est_p) + (0.0, 0.0, z_off)
            nav_yaw, nav_v = est_yaw + mm.yaw, mm.correct_vector(est_v)
        if k % plan_every == 0 or setpoint is None:
            tic = time.perf_counter()
            from tunnelreport.planner.base import PlannerInput

            pts = np.vstack(pending_pts) if pending_pts else None
            pending_pts = []
            truth = getattr(world.planner, "uses_ground_truth", False)
            setpoint = world.planner.plan(PlannerInput(t_ns, nav_p, nav_yaw, nav_v, pts,
                                                       onboard_map=vmap,
                                                       true_position=state[:3].copy() if truth else None,
                                                       true_yaw=float(state[8]) if truth else None))
            stats["planner_s"].append(time.perf_counter() - tic)
            # in the frame of the estimate the planner used: map when z correction or map matching corrects it
            fr = "map" if (zc is not None or mm is not None) else "odom"
            other.append(M.PlannerGoal(t_ns, setpoint.position.copy(), float(setpoint.yaw), frame_id=fr))
            other.append(M.Reference(t_ns, setpoint.position.copy(), setpoint.velocity.copy(), float(setpoint.yaw),
                                     frame_id=fr))
            if setpoint.done and done_at is None:
                done_at = k
                events.append(Event(t_ns, "mission-complete", "the planner reports the mission complete"))
        if done_at is not None and k - done_at >= int(2.0 / dt) and not last_tick_forced:
            last_tick_forced = True  # hover 2 s at the end point, then end the flight at this window
        # ---- control ----
        tic = time.perf_counter()
        override = world.command_schedule(k * dt) if getattr(world, "command_schedule", None) else None
        if override is not None:
            cmd = np.asarray(override, float)
        else:
            cmd = world.controller.step(nav_p, nav_v, float(nav_att[0]), float(nav_att[1]), nav_yaw,
                                        setpoint.position, setpoint.velocity, float(setpoint.yaw))
        stats["mpc_step_s"].append(time.perf_counter() - tic)
        buf["cs"].append(t_ns)
        buf["cm"].append(np.asarray(cmd, float).copy())
        # ---- physics at the odometry rate ----
        tic = time.perf_counter()
        tick_state, tick_est_p, tick_est_att, tick_est_q = state.copy(), est_p.copy(), est_att.copy(), est_q
        sub_states = veh.step_samples(state, cmd, dt_odom, n_sub, vp)  # (n_sub, 10) at the odometry rate
        state = sub_states[-1].copy()
        stamps = t_ns + np.round(np.arange(1, n_sub + 1) * dt_odom * 1e9).astype(np.int64)
        ep, ey = odo.update(sub_states[:, :3], sub_states[:, 8])
        na = rng_noise.standard_normal((n_sub, 3)) * att_sigma
        ea = np.column_stack([sub_states[:, 6] + na[:, 0], sub_states[:, 7] + na[:, 1], ey + na[:, 2]])
        est_p, est_att = ep[-1].copy(), ea[-1].copy()
        est_yaw = float(est_att[2])
        # the attitude as /odometry carries it (its quaternion): logged, and what the z correction uses
        eq = np.array([rpy_to_quat_xyzw_one(*a) for a in ea.tolist()])
        est_q = eq[-1].copy()
        buf["ts"].append(stamps)
        buf["tp"].append(sub_states)
        buf["ep"].append(ep)
        buf["eq"].append(eq)
        toc = time.perf_counter()
        stats["physics_s"].append(toc - tic)
        # ---- rangefinder at its rate; online z correction from it ----
        sel = [j for j in range(n_sub) if (k * n_sub + j + 1) % range_every == 0]
        z_hist = [(t_ns, z_off)]  # (stamp, offset after the ranges up to it): captures use the offset at their stamp
        if len(sel):
            Tr = np.zeros((len(sel), 4, 4))
            Tr[:, :3, :3] = [_R_one(*a) for a in sub_states[sel, 6:9].tolist()]
            Tr[:, :3, 3] = sub_states[sel, :3]
            Tr[:, 3, 3] = 1.0
            rr = rangefinder.measure_many(tunnel, Tr, rng_range)
            buf["rs"].append(stamps[sel])
            buf["rr"].append(rr)
            if zc is not None:
                # the logged Range is float32: correct with exactly what the log carries, and the pose as the
                # log carries it (the logged quaternion), so replay computes the same offsets
                offs = zc.update_range_many(np.array([M.f32_decimal(r_i) for r_i in rr]), ep[sel], eq[sel],
                                            rig.rangefinder.min_range_m, rig.rangefinder.max_range_m)
                z_hist.extend(zip(stamps[sel].tolist(), offs.tolist(), strict=True))
                z_off = zc.offset_m
        stats["range_s"].append(time.perf_counter() - toc)
        seg = np.linalg.norm(np.diff(np.vstack([true_log[k], sub_states[:, :3]]), axis=0), axis=1).sum()
        path_len += float(seg)
        true_log[k + 1] = state[:3]
        est_log[k + 1] = est_p if mm is None else mm.correct_point(est_p)
        # ---- inspection triggers, stamped on the odometry grid (the rig's hardware trigger is
        # sampled by the 200 Hz clock; jitter <= half an odometry period), so each capture uses the
        # exact state at its stamp: marking what the cameras sense (estimated pose), and images ----
        while trig_stamp(n_trig) <= stamps[-1]:
            ts_i = trig_stamp(n_trig)
            j = int(np.searchsorted(stamps, ts_i))  # stamps[j] == ts_i, or ts_i == t_ns (the tick's start)
            if ts_i < stamps[0]:
                st_j, ep_j, ea_j, eq_j = tick_state, tick_est_p, tick_est_att, tick_est_q
            else:
                st_j, ep_j, ea_j, eq_j = sub_states[j], ep[j], ea[j], eq[j]
            R_j = _R_one(st_j[6], st_j[7], st_j[8])
            T_true_j = _T_from(st_j[:3], R_j)
            z_j = next(z for t_z, z in reversed(z_hist) if t_z <= ts_i) if ts_i >= z_hist[0][0] else z_hist[0][1]
            if mm is None:
                T_est_j = _T_from(ep_j + (0.0, 0.0, z_j), _R_one(*ea_j))
            else:  # the attitude as /odometry carries it, as for the clouds
                T_est_j = mm.T @ _T_from(ep_j + (0.0, 0.0, z_j), quat_xyzw_to_matrix(eq_j))
            trig_log.append((ts_i, T_true_j, T_est_j, z_j, ep_j.copy()))
            if vmap is not None and world.inspection_gain is not None:
                tic = time.perf_counter()
                sensed_series.append((ts_i, world.inspection_gain.mark(vmap, T_est_j)))
                stats["mark_s"].append(time.perf_counter() - tic)
            if world.render is not None and img_every and n_trig % img_every == 0:
                tic = time.perf_counter()
                for name in cfg.cameras:
                    cam = rig.camera(name)
                    T_opt = T_true_j @ cam.mount.T_base_from_optical()
                    other.append(world.render(cam, T_opt, st_j[3:6].copy(), rng_img, ts_i))
                    other.append(M.CameraInfo(ts_i, name, *cam.scaled_size(cfg.image_scale),
                                              cam.K(cfg.image_scale), frame_id=f"{name}_optical_frame",
                                              topic=f"/cameras/{name}/camera_info"))
                stats["render_s"] += time.perf_counter() - tic
            n_trig += 1
        # ---- window flush: collision check, range batch, write ----
        last = k == n_ticks - 1 or last_tick_forced
        if (k + 1 - win_start_tick) >= win_ticks or last:
            w, crash_ev = _flush(cfg, tunnel, buf, other, odo.scale,
                                 rng_noise)
            sink.write_window(w)
            _count(counts, w)
            other = []
            buf = {kk: [] for kk in buf}
            win_start_tick = k + 1
            if progress is not None:
                progress((k + 1) * dt)
            if last_tick_forced:
                true_log, est_log = true_log[: k + 2], est_log[: k + 2]
                break
            if crash_ev is not None:
                events.append(crash_ev)
                crashed = True
                k_c = min(k + 1, int(crash_ev.stamp_ns // round(dt * 1e9)))
                true_log, est_log = true_log[: k_c + 1], est_log[: k_c + 1]
                break
    duration = (true_log.shape[0] - 1) * dt
    if crashed:  # the path flown up to the contact, at the MPC rate
        path_len = float(np.linalg.norm(np.diff(true_log, axis=0), axis=1).sum())
    wall = time.perf_counter() - wall0
    st = _summarise_stats(stats)
    if hasattr(world.planner, "stats"):
        st.update(world.planner.stats())
    if mm is not None:
        st["map_matching"] = mm.stats()
    t_end = int(round(duration * 1e9))
    trig_log = [x for x in trig_log if x[0] <= t_end]
    return FlightResult(duration, wall, path_len, int(crashed), events, counts, true_log, est_log, st, sensed_series,
                        np.array([x[0] for x in trig_log], dtype=np.int64),
                        np.array([x[1] for x in trig_log]).reshape(-1, 4, 4),
                        np.array([x[2] for x in trig_log]).reshape(-1, 4, 4),
                        np.array([x[3] for x in trig_log], dtype=float),
                        np.array([x[4] for x in trig_log], dtype=float).reshape(-1, 3))


def _yaw_rotate(v: np.ndarray, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _flush(cfg, tunnel, buf, other, odo_scale, rng_noise):
    ts = np.concatenate(buf["ts"])
    S = np.vstack(buf["tp"])
    ep = np.vstack(buf["ep"])
    roll, pitch, yaw = S[:, 6], S[:, 7], S[:, 8]
    R = _R_batch(roll, pitch, yaw)
    v_body = np.einsum("nji,nj->ni", R, S[:, 3:6])  # R^T v
    # body rates: roll/pitch rates by finite differences of the sampled attitude; yaw rate is a state
    dtn = 1.0 / cfg.odometry_rate_hz
    droll = np.gradient(roll, dtn) if len(roll) > 1 else np.zeros_like(roll)
    dpitch = np.gradient(pitch, dtn) if len(pitch) > 1 else np.zeros_like(pitch)
    dyaw = S[:, 9]
    w_body = np.column_stack([droll - np.sin(pitch) * dyaw,
                              np.cos(roll) * dpitch + np.sin(roll) * np.cos(pitch) * dyaw,
                              -np.sin(roll) * dpitch + np.cos(roll) * np.cos(pitch) * dyaw])
    q_true = _quat_batch(roll, pitch, yaw)
    dp = cfg.drift
    on = dp.enabled
    n = len(ts)
    q_est = np.vstack(buf["eq"])  # the attitude the onboard stack used
    w_est = w_body + rng_noise.standard_normal((n, 3)) * (dp.rate_noise_rad_s if on else 0.0)
    v_est = v_body * odo_scale + rng_noise.standard_normal((n, 3)) * (dp.velocity_noise_m_s if on else 0.0)
    # the VIO's velocity in its own (drifted) body frame equals the true one up to the scale error
    # ranges were measured in the loop at the rangefinder rate
    r_st = np.concatenate(buf["rs"]) if buf["rs"] else np.zeros(0, np.int64)
    ranges = np.concatenate(buf["rr"]) if buf["rr"] else np.zeros(0)
    # collision check on the true path: clearance to any surface smaller than the body radius,
    # or outside the lining (e.g. having crossed a wall between two samples)
    # (checked at 50 Hz: at <= 2 m/s the vehicle moves 4 cm between checks, far less than its radius,
    # so it cannot cross the lining unseen; the costlier inside test runs at 10 Hz as a backstop)
    every = max(1, len(ts) // max(1, int(round(len(ts) / cfg.odometry_rate_hz * 50))))
    clear = np.full(len(ts), np.inf)
    inside = np.ones(len(ts), dtype=bool)
    chk = np.arange(every - 1, len(ts), every)
    clear[chk] = tunnel.clearance(S[chk, :3])
    chk10 = chk[:: 5]
    inside[chk10] = tunnel.inside(S[chk10, :3])
    bad = np.flatnonzero((clear < cfg.body_radius_m) | ~inside)
    crash = None
    if len(bad):
        i = int(bad[0])
        detail = (f"collision at t={ts[i] / 1e9:.2f} s, position ({S[i, 0]:.2f}, {S[i, 1]:.2f}, {S[i, 2]:.2f}) m, "
                  f"clearance {clear[i]:.2f} m" + ("" if inside[i] else ", outside the lining"))
        crash = Event(int(ts[i]), "collision", detail)
        keep = ts <= ts[i]
        ts, S, ep, q_true, q_est, v_body, w_body, v_est, w_est = (
            a[keep] for a in (ts, S, ep, q_true, q_est, v_body, w_body, v_est, w_est))
        rk = r_st <= ts[-1]
        r_st, ranges = r_st[rk], ranges[rk]
        other = [m for m in other if getattr(m, "stamp_ns", 0) <= ts[-1]]
    cs = np.asarray(buf["cs"], dtype=np.int64)
    cm = np.vstack(buf["cm"])
    if crash is not None:
        ck = cs <= ts[-1]
        cs, cm = cs[ck], cm[ck]
    w = Window(int(ts[0]), ts, ep, q_est, v_est, w_est, S[:, :3].copy(), q_true, v_body, w_body,
               r_st, ranges, cs, cm, other)
    return w, crash


def _count(counts: dict[str, int], w: Window) -> None:
    def add(t, n):
        if n:
            counts[t] = counts.get(t, 0) + int(n)

    add("/odometry", len(w.odom_stamps))
    add("/ground_truth/odometry", len(w.odom_stamps))
    add("/range", len(w.range_stamps))
    add("/control/command", len(w.cmd_stamps))
    for m in w.other:
        topic = getattr(m, "topic", None)
        if isinstance(m, M.Image) and not topic:
            topic = f"/cameras/{m.camera}/image_raw" + ("/compressed" if m.data is not None else "")
        add(topic or type(m).__name__, 1)


def _summarise_stats(stats: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, name in (("mpc_step_s", "mpc_step"), ("planner_s", "planner"), ("depth_s", "depth"),
                      ("map_s", "map_integrate"), ("mark_s", "coverage_mark"), ("physics_s", "physics"),
                      ("range_s", "range"), ("mapmatch_s", "mapmatch")):
        a = np.asarray(stats[key])
        if a.size:
            out[f"{name}_ms_median"] = float(np.median(a) * 1e3)
            out[f"{name}_total_s"] = float(a.sum())
    out["render_total_s"] = float(stats["render_s"])
    return out
