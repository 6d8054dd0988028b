"""Rerun review recording (``.rrd``) of a flight: map, trajectory, camera frusta with images, series.

The only module that imports ``rerun``. Entity layout (hierarchical paths, ``static=True`` for what does
not change; timeline ``ros_time`` from header stamps):

- ``world``: ``ViewCoordinates.RIGHT_HAND_Z_UP`` (map frame: x along the tunnel, z up).
- ``world/map/sensing_distance``: surface voxels coloured by minimum sensing distance (Turbo, 0 m to
  2 x d_sensed; grey = never seen by an inspection camera). ``world/map/gsd``: the same voxels coloured
  by GSD (Equation 1 / cos incidence where known), hidden by default (a second colouring).
- ``world/trajectory/estimated`` (and ``/true`` when logged): line strips.
- ``world/drone``: the body pose over time; ``world/cameras/<cam>``: the optical-frame pose at each
  image, a ``Pinhole`` (frustum) and the image (``EncodedImage`` for JPEG/PNG, ``Image`` for raw).
- ``world/planner/goals``: logged planner goals; ``world/planner/tree`` when a result carries one.
- ``metrics/speed``, ``metrics/coverage`` (voxels sensed within d_sensed, cumulative), ``metrics/height``:
  scalar series sent as columns.

Sources: a replay result (the engine's ``ReplayResult``; duck-typed: ``coverage`` dict of columns,
``poses`` with ``stamp_ns`` / ``corrected_position`` / ``corrected_quat_xyzw`` / ``true_position``,
``captures`` with ``camera`` / ``stamp_ns`` / ``T_map_from_optical``, ``sensed_series``, ``summary``) plus,
for the images, the flight log; or a flight log alone (decoded here: odometry, camera_info, images,
depth clouds integrated into a voxel map, inspection rays cast at every image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport.errors import BadInput

TIMELINE = "ros_time"
APP_ID = "tunnelreport"
_NS = 1_000_000_000
_GREY = np.array([150, 150, 150], np.uint8)
_EDGE_NS = 50_000_000  # stamps this close outside the pose range use the end pose


@dataclass
class RecordingSummary:
    """What went into a recording: entity path -> rows logged (static entities count 1)."""

    path: Path
    rows: dict[str, int] = field(default_factory=dict)
    voxels: int = 0
    images: int = 0


# =============================================================================================
# Scene: what is drawn, independent of where it came from


@dataclass
class Scene:
    voxel_centres: np.ndarray  # (V, 3)
    voxel_dist_m: np.ndarray  # (V,) nan = never sensed
    voxel_gsd_mm: np.ndarray  # (V,) nan = never sensed
    voxel_size_m: float
    d_sensed_m: float
    pose_t: np.ndarray  # (N,) int64 ns
    pose_p: np.ndarray  # (N, 3)
    pose_q: np.ndarray  # (N, 4) xyzw
    true_p: np.ndarray | None = None  # (N, 3)
    cameras: dict[str, Any] = field(default_factory=dict)  # name -> (K (3,3), width, height)
    captures: list[tuple[str, int, np.ndarray]] = field(default_factory=list)  # (camera, stamp, T_map_from_optical)
    images: dict[tuple[str, int], Any] = field(default_factory=dict)  # (camera, stamp) -> messages.Image
    goals: list[tuple[int, np.ndarray]] = field(default_factory=list)
    coverage_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    coverage_n: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # cumulative
    tree: Any = None  # optional (E, 2, 3) segments


def _colormap(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(N,) -> (N, 3) uint8 Turbo colours (matplotlib), grey for nan."""
    from matplotlib import colormaps

    v = np.asarray(values, float)
    x = np.clip((v - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgb = (colormaps["turbo"](np.nan_to_num(x))[:, :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(v)] = _GREY
    return rgb


# =============================================================================================
# Sources


def _scene_from_result(res: Any, log: Path | None, image_stride: int = 1) -> Scene:
    cov = getattr(res, "coverage", None) or {}
    if cov and "x_m" in cov:
        c = np.column_stack([np.asarray(cov["x_m"], float), np.asarray(cov["y_m"], float),
                             np.asarray(cov["z_m"], float)])
        dist = np.asarray(cov.get("min_dist_m", np.full(len(c), np.nan)), float)
        g = cov.get("gsd_oblique_mm", cov.get("gsd_mm"))
        gsd = np.asarray(g, float) if g is not None else np.full(len(c), np.nan)
    else:
        c, dist, gsd = np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    summ = getattr(res, "summary", {}) or {}
    cfg = getattr(res, "config", {}) or {}
    d_sensed = float(summ.get("d_sensed_m") or cfg.get("d_sensed_m") or 2.5)
    vs = float(cfg.get("voxel_size_m", 0.2))
    poses = getattr(res, "poses", None)
    if poses is not None:
        pt = np.asarray(poses.stamp_ns, np.int64)
        pp = np.asarray(getattr(poses, "corrected_position", None) if getattr(poses, "corrected_position", None)
                        is not None else poses.raw_position, float)
        pq = np.asarray(getattr(poses, "corrected_quat_xyzw", None) if getattr(poses, "corrected_quat_xyzw", None)
                        is not None else poses.raw_quat_xyzw, float)
        tp = getattr(poses, "true_position", None)
        tp = None if tp is None else np.asarray(tp, float)
    else:
        pt, pp, pq, tp = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), None
    caps = [(str(k.camera), int(k.stamp_ns), np.asarray(k.T_map_from_optical, float))
            for k in (getattr(res, "captures", None) or [])]
    series = getattr(res, "sensed_series", None) or []
    cov_t = np.array([s for s, _ in series], np.int64)
    cov_n = np.cumsum(np.array([n for _, n in series], np.int64)) if series else np.zeros(0, np.int64)
    scene = Scene(c, dist, gsd, vs, d_sensed, pt, pp, pq, tp, captures=caps, coverage_t=cov_t, coverage_n=cov_n,
                  tree=getattr(res, "tree", None))
    if log is not None and not len(pt):
        _add_log_poses(scene, log)  # a replay folder has no poses: take them (and the frusta) from the log
    if log is not None:
        _add_log_images(scene, log, {(c, s) for c, s, _ in scene.captures} or None, image_stride)
    return scene


def _add_log_poses(scene: Scene, log: Path) -> None:
    from tunnelreport.gsd.flight import camera_pose, load_flight

    fc = load_flight(log)
    scene.pose_t, scene.pose_p, scene.pose_q = fc.est
    if fc.gt is not None:
        scene.true_p = _resample(fc.gt, scene.pose_t)
    for cam, st in fc.stamps.items():
        if cam not in fc.T_base_from_optical:
            continue
        T, ok = camera_pose(fc, cam, st, "est")
        scene.captures.extend((cam, int(s_), T[i]) for i, s_ in enumerate(st) if ok[i])


def _add_log_images(scene: Scene, log: Path, wanted: set[tuple[str, int]] | None, stride: int = 1) -> None:
    """Camera intrinsics, images (and goals) from the log; ``wanted`` limits the images."""
    from tunnelreport.replay import contract as C
    from tunnelreport.replay.reader import open_log

    with open_log(log) as lg:
        topics = [t.name for t in lg.topics() if t.count > 0]
        img_topics = [t for t in topics if t.startswith("/cameras/") and ("image_raw" in t)]
        info_topics = [t for t in topics if t.startswith("/cameras/") and t.endswith("camera_info")]
        count: dict[str, int] = {}
        for _, msg in lg.messages([*img_topics, *info_topics, C.PLANNER_GOAL]):
            if msg.topic == C.PLANNER_GOAL:
                scene.goals.append((int(msg.stamp_ns), np.asarray(msg.position, float)))
            elif msg.topic.endswith("camera_info"):
                scene.cameras.setdefault(msg.camera, (np.asarray(msg.K, float), int(msg.width), int(msg.height)))
            else:
                key = (msg.camera, int(msg.stamp_ns))
                if wanted is not None and key not in wanted:
                    continue
                n = count.get(msg.camera, 0)
                count[msg.camera] = n + 1
                if n % stride == 0:
                    scene.images[key] = msg


def _scene_from_log(log: Path, image_stride: int = 1, rays: tuple[int, int] = (20, 15),
                    d_sensed_m: float | None = None) -> Scene:
    """Decode a flight log: poses, clouds -> voxel map, inspection rays at every image, images."""
    from tunnelreport.gsd.flight import interp_poses, load_flight
    from tunnelreport.gsd.measure import PinholeCamera
    from tunnelreport.mapping.voxel_map import MapParams, VoxelMap, integrate_cloud, mark_inspected, to_arrays
    from tunnelreport.replay import contract as C
    from tunnelreport.replay.reader import open_log

    fc = load_flight(log)
    t, p, q = fc.est
    d_sensed = float(d_sensed_m or fc.config.get("d_sensed_m") or fc.metadata.get("d_sensed_m") or 2.5)
    vs = float(fc.config.get("voxel_size_m", 0.2))
    vmap = VoxelMap(MapParams(voxel_size_m=vs))
    names = sorted(fc.cameras)
    cam_idx = {n: i for i, n in enumerate(names)}
    ray_opt: dict[str, np.ndarray] = {}
    for n, pin in fc.cameras.items():
        uu, vv = np.meshgrid(np.linspace(0, pin.width_px - 1, rays[0]), np.linspace(0, pin.height_px - 1, rays[1]))
        ray_opt[n] = pin.rays_optical(np.column_stack([uu.ravel(), vv.ravel()]))
    scene = Scene(np.zeros((0, 3)), np.zeros(0), np.zeros(0), vs, d_sensed, t, p, q,
                  None if fc.gt is None else _resample(fc.gt, t),
                  cameras={n: (np.asarray(c.K, float), c.width_px, c.height_px) for n, c in fc.cameras.items()})

    def pose(stamp: int, T_bo: np.ndarray) -> np.ndarray | None:
        from tunnelreport.gsd.flight import T_batch

        if not len(t):
            return None
        # a sample just outside the pose range (the first trigger precedes the first odometry by one
        # period in simulated logs) takes the nearest pose
        st = int(np.clip(stamp, t[0], t[-1])) if min(abs(stamp - t[0]), abs(stamp - t[-1])) <= _EDGE_NS else stamp
        P, Q, ok = interp_poses(np.array([st]), t, p, q)
        return (T_batch(P, Q)[0] @ T_bo) if ok[0] else None

    T_bd = fc.T_base_from_optical["depth"]
    sensed_total = 0
    cov_t, cov_n = [], []
    count: dict[str, int] = {}
    with open_log(log) as lg:
        topics = [x.name for x in lg.topics() if x.count > 0]
        img_topics = [x for x in topics if x.startswith("/cameras/") and "image_raw" in x]
        for _, msg in lg.messages([C.DEPTH_POINTS, C.PLANNER_GOAL, *img_topics]):
            if msg.topic == C.DEPTH_POINTS:
                T = pose(msg.stamp_ns, T_bd)
                if T is None or len(msg.points) == 0:
                    continue
                pts = np.asarray(msg.points, float) @ T[:3, :3].T + T[:3, 3]
                integrate_cloud(vmap, pts, T[:3, 3], fc.depth_max_range_m)
            elif msg.topic == C.PLANNER_GOAL:
                scene.goals.append((int(msg.stamp_ns), np.asarray(msg.position, float)))
            else:
                cam = msg.camera
                if cam not in fc.T_base_from_optical or cam not in fc.cameras:
                    continue
                T = pose(msg.stamp_ns, fc.T_base_from_optical[cam])
                if T is None:
                    continue
                dirs = ray_opt[cam] @ T[:3, :3].T
                if cam != "thermal":
                    sensed_total += mark_inspected(vmap, T[:3, 3], dirs, 3.0 * d_sensed, d_sensed, cam_idx[cam],
                                                   near_m=fc.inspection_near_m)
                    cov_t.append(int(msg.stamp_ns))
                    cov_n.append(sensed_total)
                scene.captures.append((cam, int(msg.stamp_ns), T))
                n = count.get(cam, 0)
                count[cam] = n + 1
                if n % image_stride == 0:
                    scene.images[(cam, int(msg.stamp_ns))] = msg
    a = to_arrays(vmap)
    occ = a["state"] == 2
    scene.voxel_centres = a["centre_m"][occ]
    dist = a["min_dist_m"][occ].astype(float)
    camx = a["camera_idx"][occ]
    fx_native = np.array([float(PinholeCamera(fc.cameras[n].K, fc.cameras[n].width_px, fc.cameras[n].height_px,
                                              native_width_px=fc.cameras[n].native_width_px).K[0, 0]
                                * fc.cameras[n].scale_to_native) for n in names] + [np.nan])
    scene.voxel_dist_m = dist
    # Equation 1 at native resolution from the calibration: GSD = d / f_x (fronto-parallel)
    scene.voxel_gsd_mm = 1000.0 * dist / fx_native[np.where(camx >= 0, camx, len(names))]
    scene.coverage_t = np.asarray(cov_t, np.int64)
    scene.coverage_n = np.asarray(cov_n, np.int64)
    return scene


def _resample(src: tuple[np.ndarray, np.ndarray, np.ndarray], t: np.ndarray) -> np.ndarray:
    ts, ps, _ = src
    return np.column_stack([np.interp(t, ts, ps[:, k]) for k in range(3)])


# =============================================================================================
# Writing


def _blueprint(cameras: list[str]):
    import rerun.blueprint as rrb

    cam_views = [rrb.Spatial2DView(origin=f"/world/cameras/{c}", name=c) for c in cameras]
    right: list[Any] = []
    if cam_views:
        right.append(rrb.Grid(*cam_views))
    right.append(rrb.TimeSeriesView(origin="/metrics", name="speed, coverage, height"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="map and flight",
                              overrides={"world/map/gsd": rrb.EntityBehavior(visible=False)}),
            rrb.Vertical(*right, row_shares=[2, 1] if cam_views else None),
            column_shares=[3, 2]),
        collapse_panels=False)


def write_recording(source: Any, path: str | Path, *, log: str | Path | None = None, image_stride: int = 1,
                    recording_id: str | None = None, d_sensed_m: float | None = None) -> RecordingSummary:
    """Write a ``.rrd`` review recording (atomically) from a replay result or a flight log.

    Parameters
    ----------
    source : a replay result (duck-typed, see the module docstring) or a flight-log path.
    path : output ``.rrd``.
    log : the flight log of a replay result (images and intrinsics come from it; without it the
        recording has frusta but no images).
    image_stride : keep every n-th image per camera (long flights).
    recording_id : Rerun recording id (default: the output file's stem).
    """
    import rerun as rr

    from tunnelreport.atomic import atomic_path

    if image_stride < 1:
        raise BadInput(f"image_stride must be >= 1, got {image_stride}")
    if isinstance(source, (str, Path)):
        scene = _scene_from_log(Path(source), image_stride, d_sensed_m=d_sensed_m)
    else:
        scene = _scene_from_result(source, Path(log) if log is not None else None, image_stride)
        if d_sensed_m:
            scene.d_sensed_m = float(d_sensed_m)
    path = Path(path)
    cams = sorted({c for c, _, _ in scene.captures} | set(scene.cameras))
    summary = RecordingSummary(path)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(APP_ID, recording_id=recording_id or path.stem)
        rec.save(str(tmp), default_blueprint=_blueprint(cams))
        _log_scene(rec, scene, summary)
        rec.flush()
        rec.disconnect()
    return summary


def _times(t_ns: np.ndarray):
    import rerun as rr

    return rr.TimeColumn(TIMELINE, timestamp=np.asarray(t_ns, np.int64).astype("datetime64[ns]"))


def _log_scene(rec: Any, sc: Scene, summary: RecordingSummary) -> None:
    import rerun as rr

    rows = summary.rows
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    # --- voxel map, two colourings -------------------------------------------------------------------
    if len(sc.voxel_centres):
        half = [sc.voxel_size_m / 2] * 3
        dist_rgb = _colormap(sc.voxel_dist_m, 0.0, 2.0 * sc.d_sensed_m)
        g = sc.voxel_gsd_mm
        gf = g[np.isfinite(g)]
        g_hi = float(np.percentile(gf, 95)) if len(gf) else 1.0
        gsd_rgb = _colormap(g, 0.0, g_hi)
        solid = rr.components.FillMode.Solid
        rec.log("world/map/sensing_distance", rr.Boxes3D(centers=sc.voxel_centres, half_sizes=half,
                                                           colors=dist_rgb, fill_mode=solid), static=True)
        rec.log("world/map/gsd", rr.Boxes3D(centers=sc.voxel_centres, half_sizes=half, colors=gsd_rgb,
                                            fill_mode=solid), static=True)
        rec.log("world/map", rr.TextDocument(
            f"Voxels coloured by minimum sensing distance (Turbo 0-{2 * sc.d_sensed_m:.1f} m, grey: never "
            f"sensed; d_sensed = {sc.d_sensed_m:g} m) and, in world/map/gsd (hidden), by GSD "
            f"(0-{g_hi:.2f} mm)."), static=True)
        rows["/world/map/sensing_distance"] = rows["/world/map/gsd"] = 1
        summary.voxels = len(sc.voxel_centres)
    # --- trajectory and body pose --------------------------------------------------------------------
    if len(sc.pose_t):
        rec.log("world/trajectory/estimated", rr.LineStrips3D([sc.pose_p], radii=0.03, colors=[[255, 140, 0]]),
                static=True)
        rows["/world/trajectory/estimated"] = 1
        if sc.true_p is not None:
            rec.log("world/trajectory/true", rr.LineStrips3D([sc.true_p], radii=0.02, colors=[[0, 200, 80]]),
                    static=True)
            rows["/world/trajectory/true"] = 1
        rec.log("world/drone", rr.Boxes3D(half_sizes=[[0.45, 0.45, 0.17]], colors=[[255, 140, 0]]), static=True)
        rec.send_columns("world/drone", indexes=[_times(sc.pose_t)],
                         columns=rr.Transform3D.columns(translation=sc.pose_p, quaternion=sc.pose_q))
        rows["/world/drone"] = len(sc.pose_t)
        # speed from the poses (central differences), height above the take-off level
        ts = sc.pose_t.astype(float) / _NS
        if len(ts) > 2:
            v = np.linalg.norm(np.gradient(sc.pose_p, ts, axis=0), axis=1)
            rec.log("metrics/speed", rr.SeriesLines(names=["speed [m/s]"], colors=[[0, 128, 255]]), static=True)
            rec.send_columns("metrics/speed", indexes=[_times(sc.pose_t)], columns=rr.Scalars.columns(scalars=v))
            rec.log("metrics/height", rr.SeriesLines(names=["z [m]"], colors=[[120, 120, 120]]), static=True)
            rec.send_columns("metrics/height", indexes=[_times(sc.pose_t)],
                             columns=rr.Scalars.columns(scalars=sc.pose_p[:, 2]))
            rows["/metrics/speed"] = rows["/metrics/height"] = len(sc.pose_t)
    if len(sc.coverage_t):
        rec.log("metrics/coverage", rr.SeriesLines(names=["voxels sensed <= d_sensed"], colors=[[220, 50, 50]]),
                static=True)
        rec.send_columns("metrics/coverage", indexes=[_times(sc.coverage_t)],
                         columns=rr.Scalars.columns(scalars=sc.coverage_n.astype(float)))
        rows["/metrics/coverage"] = len(sc.coverage_t)
    # --- cameras: frustum pose per image, intrinsics, images -----------------------------------------
    from tunnelreport.geometry.se3 import matrix_to_quat_xyzw

    by_cam: dict[str, list[tuple[int, np.ndarray]]] = {}
    for cam, st, T in sc.captures:
        by_cam.setdefault(cam, []).append((st, T))
    for cam, items in by_cam.items():
        ent = f"world/cameras/{cam}"
        items.sort(key=lambda x: x[0])
        st = np.array([s for s, _ in items], np.int64)
        Ts = np.stack([T for _, T in items])
        quats = np.array([matrix_to_quat_xyzw(T[:3, :3]) for T in Ts])
        rec.send_columns(ent, indexes=[_times(st)],
                         columns=rr.Transform3D.columns(translation=Ts[:, :3, 3], quaternion=quats))
        rows["/" + ent] = len(st)
        if cam in sc.cameras:
            K, w, h = sc.cameras[cam]
            rec.log(ent, rr.Pinhole(focal_length=[float(K[0, 0]), float(K[1, 1])],
                                    principal_point=[float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5],
                                    width=int(w), height=int(h), image_plane_distance=0.5), static=True)
    n_img: dict[str, int] = {}
    for (cam, st), msg in sorted(sc.images.items(), key=lambda kv: kv[0][1]):
        rec.set_time(TIMELINE, timestamp=np.datetime64(int(st), "ns"))
        ent = f"world/cameras/{cam}"
        if msg.data is not None:
            fmt = (msg.format or "").lower()
            mt = "image/png" if "png" in fmt else "image/jpeg"
            rec.log(ent, rr.EncodedImage(contents=bytes(msg.data), media_type=mt))
        elif msg.pixels is not None:
            px = msg.pixels
            if msg.encoding == "bgr8":
                px = px[:, :, ::-1]
            cm = "RGB" if px.ndim == 3 else "L"
            rec.log(ent, rr.Image(np.ascontiguousarray(px), color_model=cm))
        else:
            continue
        n_img[cam] = n_img.get(cam, 0) + 1
        summary.images += 1
    rec.reset_time()
    # --- planner -------------------------------------------------------------------------------------
    if sc.goals:
        gt_ = np.array([t for t, _ in sc.goals], np.int64)
        gp = np.stack([p for _, p in sc.goals])
        rec.log("world/planner/goals", rr.Points3D(gp, radii=0.06, colors=[[200, 0, 200]]), static=True)
        rec.send_columns("world/planner/goal", indexes=[_times(gt_)],
                         columns=rr.Points3D.columns(positions=gp, radii=np.full(len(gp), 0.15)))
        rows["/world/planner/goals"] = 1
        rows["/world/planner/goal"] = len(gp)
    if sc.tree is not None:
        seg = np.asarray(sc.tree, float).reshape(-1, 2, 3)
        if len(seg) and math.isfinite(float(seg.sum())):
            rec.log("world/planner/tree", rr.LineStrips3D(seg, radii=0.01, colors=[[160, 0, 160]]), static=True)
            rows["/world/planner/tree"] = 1
    summary.rows.update({f"/world/cameras/{c}#images": n for c, n in n_img.items()})
