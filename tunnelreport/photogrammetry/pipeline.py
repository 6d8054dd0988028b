"""The ``reconstruct`` chain: frames -> database + features -> pairs + matches -> model -> outputs.

Output folder layout (re-running resumes: the frame manifest, the images, the database's features and
matches are reused; the model stage is recomputed)::

    DIR/images/<camera>/<frame key>.png   extracted frames (lossless)
    DIR/frames.json                       frame manifest: poses, cameras, skipped counts
    DIR/database.db  DIR/pairs.txt        COLMAP database (rig, priors, features, matches), pairs
    DIR/sparse/                           COLMAP model (cameras/images/points3D/rigs/frames .bin)
    DIR/points.ply                        point cloud (map frame)
    DIR/trajectory_tum.txt                base_link poses (TUM: t x y z qx qy qz qw); corrected in sfm mode
    DIR/summary.json                      figures (see :func:`summarise`)

Modes: ``poses`` holds the logged poses fixed and triangulates (fast; its accuracy is the
odometry's); ``sfm`` runs rig-aware global (default) or incremental mapping without priors, takes the
metric scale from the depth camera (or the rig's lever arms), and aligns the model to the logged
trajectory: tilt from gravity, yaw and position weighted by the odometry's growing uncertainty
(:func:`align.gravity_align`). The aligned SfM trajectory is the drift-corrected pose estimate.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import invert_T, matrix_to_quat_xyzw
from tunnelreport.photogrammetry import align as A
from tunnelreport.photogrammetry.colmap import FeatureOptions, MapperOptions, MatchOptions
from tunnelreport.photogrammetry.frames import FRAMES_FILE, FrameOptions, FrameSet

MIN_FRAMES = 3


@dataclass(frozen=True)
class AlignOptions:
    """Alignment of the SfM model to the logged trajectory (see :func:`map_and_align`).

    The model's scale comes from the depth camera or the rig, so by default the applied alignment is rigid
    (``with_scale=False``): a similarity would hand the odometry's scale error (T265-class: ~1-3 %)
    back to the model. The similarity is still fitted and its scale reported (``alignment.scale``:
    odometry scale / model scale, a check of the metric rig)."""

    # weights of the trajectory alignment (align.gravity_align): how the odometry's error grows
    noise: A.OdometryNoise = field(default_factory=A.OdometryNoise)
    with_scale: bool = False
    # 5 %: well above a T265-class odometry scale error (sim/sensors.py: sigma 0.4 %; real T265 ~1-2 %)
    max_scale_error: float = 0.05
    # scale from the depth camera's ranges (pipeline.depth_scale) when the log has depth clouds: drift-free,
    # and far tighter than the rig's lever arms or the odometry (0.01 % vs 0.35 % on the 60 s benchmark)
    depth_scale: bool = True
    # for the ground-truth figures only (the model's shape accuracy): attitude arm and outlier gate
    gt_arm_m: float = 2.0
    gt_outlier_m: float = 0.5
    # "tunnel": after the trajectory alignment, register the points onto the tunnel's design surface
    # (similarity ICP, align.register_to_surface): scale and cross-section position from the as-built
    # geometry instead of the drifting odometry. ``tunnel``: preset or TOML (default: the log's tunnel spec).
    register: Literal["odometry", "tunnel"] = "odometry"
    tunnel: str | None = None


@dataclass(frozen=True)
class ReconstructOptions:
    mode: Literal["poses", "sfm"] = "sfm"
    frames: FrameOptions = field(default_factory=FrameOptions)
    features: FeatureOptions = field(default_factory=FeatureOptions)
    matching: MatchOptions = field(default_factory=MatchOptions)
    mapper: MapperOptions = field(default_factory=MapperOptions)
    alignment: AlignOptions = field(default_factory=AlignOptions)
    pose_source: Literal["odometry", "ground_truth"] = "odometry"  # poses mode: which poses are held fixed
    completeness_radius_m: float = 0.01
    rig: str = "paper"


def _jsonable(o: Any) -> Any:
    from tunnelreport.config import to_dict

    return to_dict(o)


def load_or_extract_frames(log: Path, out_dir: Path, opts: ReconstructOptions,
                           on_progress: Callable[[float], None] | None = None) -> FrameSet:
    """The frame manifest of ``out_dir`` when it was made with the same frame options, else extract."""
    from tunnelreport.photogrammetry.frames import extract_frames

    manifest = out_dir / FRAMES_FILE
    want = dataclasses.asdict(opts.frames)
    if manifest.exists():
        try:
            fs = FrameSet.load(manifest)
            if json.loads(json.dumps(fs.options)) == json.loads(json.dumps(want)) and fs.log == str(log):
                return fs
        except (KeyError, ValueError, TypeError):
            pass
    fs = extract_frames(log, out_dir / "images", opts.frames, rig=opts.rig, on_progress=on_progress)
    fs.save(manifest)
    return fs


def check_usable(fs: FrameSet) -> None:
    if len(fs.frames) < MIN_FRAMES:
        c = fs.counts
        raise BadInput(f"{fs.log}: only {len(fs.frames)} usable frame(s), need {MIN_FRAMES} "
                       f"({c.get('triggers', 0)} triggers; skipped: {c.get('skipped_no_pose', 0)} images without "
                       f"pose, {c.get('skipped_no_camera_info', 0)} without camera_info, "
                       f"{c.get('skipped_undecodable', 0)} undecodable)")


def reconstruct(log: str | Path, out_dir: str | Path, opts: ReconstructOptions = ReconstructOptions(),
                on_stage: Callable[[str, float], None] | None = None) -> dict[str, Any]:
    """Run the chain (module doc) and return the summary (also written to ``out_dir/summary.json``)."""
    from tunnelreport.atomic import write_json
    from tunnelreport.photogrammetry import colmap as pcm
    from tunnelreport.replay.reader import open_log

    log = Path(log)
    out_dir = Path(out_dir)
    with open_log(log):  # a missing or unreadable log fails here, before the output folder exists
        pass
    out_dir.mkdir(parents=True, exist_ok=True)

    def stage(name: str, frac: float = 0.0) -> None:
        if on_stage is not None:
            on_stage(name, frac)

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    stage("frames")
    fs = load_or_extract_frames(log, out_dir, opts, lambda f: stage("frames", f))
    timings["frames_s"] = time.perf_counter() - t0
    check_usable(fs)
    if opts.mode == "poses" and opts.pose_source == "ground_truth" and not fs.has_ground_truth:
        raise BadInput(f"{log}: --pose-source ground_truth needs /ground_truth/odometry")
    image_dir = out_dir / "images"
    db = out_dir / "database.db"
    stage("features")
    feat = pcm.build_database(db, image_dir, fs, opts.features, opts.mapper)
    timings["extract_s"] = feat["extract_s"]
    stage("matching")
    mt = pcm.match(db, fs, out_dir, opts.matching)
    timings["match_s"] = mt["match_s"]
    stage(opts.mode)
    t1 = time.perf_counter()
    sim: A.Sim3 | None = None
    align_info: dict[str, Any] | None = None
    if opts.mode == "poses":
        fs_fixed = fs if opts.pose_source == "odometry" else _with_true_poses(fs)
        rec = pcm.triangulate_known(db, image_dir, out_dir / "work" / "poses", fs_fixed, opts.mapper)
        est = {f.key: f.T_world_from_base for f in fs_fixed.frames}
    else:
        rec, est, sim, align_info = map_and_align(db, image_dir, out_dir / "work", fs, opts)
    timings["model_s"] = time.perf_counter() - t1
    stage("outputs")
    write_model(rec, out_dir / "sparse")
    xyz, err, tl = pcm.points(rec)
    write_ply(out_dir / "points.ply", xyz, _colors(rec))
    write_tum(out_dir / "trajectory_tum.txt", fs, est)
    summary = summarise(fs, rec, est, xyz, err, tl, opts, sim, align_info)
    summary["pairs"] = mt["pairs"]
    summary["verified_pairs"] = mt["verified_pairs"]
    summary["features_extracted_this_run"] = feat["extracted"]
    n_img = max(1, len(fs.image_names()))
    timings["total_s"] = time.perf_counter() - t0
    summary["timing"] = {k: round(v, 3) for k, v in timings.items()}
    summary["s_per_image_extract"] = round(timings["extract_s"] / n_img, 4) if feat["extracted"] else None
    summary["s_per_image_match"] = round(timings["match_s"] / n_img, 4)
    summary["config"] = _jsonable(opts)
    write_json(out_dir / "summary.json", summary)
    return summary


def _with_true_poses(fs: FrameSet) -> FrameSet:
    frames = [dataclasses.replace(f, T_world_from_base=f.T_world_from_base if f.T_world_from_base_true is None
                                  else f.T_world_from_base_true) for f in fs.frames]
    return dataclasses.replace(fs, frames=frames)


def fit_alignment(rec: Any, fs: FrameSet, opts: AlignOptions, with_scale: bool
                  ) -> tuple[list[str], np.ndarray, A.Sim3]:
    """(frame keys, SfM base poses (K,4,4), transform onto the logged trajectory) for a model: tilt from
    gravity, yaw and position weighted by the odometry's growing uncertainty (:func:`align.gravity_align`)."""
    from tunnelreport.photogrammetry import colmap as pcm

    sfm = pcm.frame_poses(rec, fs)
    keys = [f.key for f in fs.frames if f.key in sfm]
    logged = {f.key: f.T_world_from_base for f in fs.frames}
    T_src = np.stack([sfm[k] for k in keys])
    T_dst = np.stack([logged[k] for k in keys])
    return keys, T_src, A.gravity_align(T_src, T_dst, opts.noise, with_scale)


def map_and_align(db: Path, image_dir: Path, work: Path, fs: FrameSet, opts: ReconstructOptions
                  ) -> tuple[Any, dict[str, np.ndarray], A.Sim3, dict[str, Any]]:
    """SfM, then the alignment onto the logged trajectory, applied to the model.

    Scale, best source first:

    - ``depth``: the depth camera's ranges against the model, each cloud placed with the SfM pose of its
      instant (:func:`depth_scale`; drift-free; measured 0.01 % off on the 60 s benchmark flight);
    - ``rig``: the lever arms, when the similarity fit's scale (odometry / model, reported as
      ``alignment.scale``) is within ``max_scale_error`` of 1;
    - ``odometry``: beyond that the rig's cross-camera overlap was too weak to fix the scale (e.g. the
      paper's rig flying straight: left, up and right barely overlap), and a model with fixed metric lever
      arms but a wrong scene scale is also distorted (each camera displaced by scale error x lever arm);
      the mapping is then redone with the lever arms free (``refine_sensor_from_rig``) and the odometry's
      scale taken, unless the depth camera gives it.

    The model, scaled, is then aligned to the odometry by :func:`align.gravity_align` (scale fixed unless
    it came from the odometry), and optionally registered onto the tunnel's design surface.
    Returns (model, corrected base poses by key, applied transform, info).
    """
    from tunnelreport.photogrammetry import colmap as pcm

    a = opts.alignment
    rec = pcm.map_sfm(db, image_dir, work / "sfm", opts.mapper)
    if rec is None or rec.num_reg_frames() < MIN_FRAMES:
        raise BadInput(f"{fs.log}: SfM registered fewer than {MIN_FRAMES} frames (too little texture or "
                       f"overlap); try --mode poses")
    one_camera = len(fs.recon_cameras) == 1  # no lever arm: the model's scale is arbitrary
    pre = A.Sim3(1.0, np.eye(3), np.zeros(3))  # what is applied to the model before the final alignment
    if one_camera:
        s0 = _centre_scale(rec, fs)
        info: dict[str, Any] = {"scale": round(s0, 6), "scale_source": "odometry"}
    else:
        keys, T_src, sim = fit_alignment(rec, fs, a, True)
        rig_ok = abs(sim.scale - 1.0) <= a.max_scale_error
        info = {"scale": round(sim.scale, 6), "scale_source": "rig" if rig_ok else "odometry"}
        s0 = 1.0
        if not rig_ok:
            rec2 = pcm.map_sfm(db, image_dir, work / "sfm_free_rig",
                               dataclasses.replace(opts.mapper, refine_sensor_from_rig=True))
            if rec2 is not None and rec2.num_reg_frames() >= MIN_FRAMES:
                rec = rec2
            s0 = _centre_scale(rec, fs)
            info["scale_free_rig"] = round(s0, 6)
    if s0 != 1.0:
        # bring a model of arbitrary scale near metric first (from the camera centres, which need no lever
        # arm): the base poses and the depth camera are placed with the logged metric mounts
        pre = A.Sim3(s0, np.eye(3), np.zeros(3))
        _transform(rec, pre)
    # a rig-fixed model a little off scale is a little distorted (each camera off by scale error x lever arm:
    # 5 mm for 2 % and 0.25 m); re-mapping it with free lever arms changed the corrected drift by 1 % on a
    # benchmark flight whose rig scale was 2.2 % off, for a second mapping's time, so it is not done
    s_depth, dinfo = depth_scale(rec, fs) if a.depth_scale else (None, {})
    if a.depth_scale:
        info["depth_scale"] = dinfo
        if s_depth is not None:
            dinfo["ratio"] = round(s_depth, 6)
            S = A.Sim3(s_depth, np.eye(3), np.zeros(3))
            _transform(rec, S)
            pre = pre.then(S)
            if info["scale_source"] == "odometry":
                # the depth camera measures the scale of the points, the odometry (through the camera centres)
                # that of the trajectory: far apart, the model is distorted
                gap = s_depth - 1.0
                if abs(gap) > a.max_scale_error:
                    info["warning"] = (f"the model's point scale (depth camera) and trajectory scale (odometry) "
                                       f"differ by {100 * gap:+.1f} %: the model is distorted; use more cameras "
                                       f"or --mode poses")
            info["scale_source"] = "depth"
    with_scale = info["scale_source"] == "odometry" or (info["scale_source"] == "rig" and a.with_scale)
    keys, T_src, sim = fit_alignment(rec, fs, a, with_scale)
    sim_total = pre.then(sim)
    _transform(rec, sim)
    corrected = sim.apply_pose(T_src)
    if a.register == "tunnel":
        from tunnelreport.config import load_dataclass
        from tunnelreport.geometry.tunnel import Tunnel, TunnelSpec, load_tunnel_spec

        if a.tunnel:
            spec = load_tunnel_spec(a.tunnel)
        elif fs.tunnel_spec is not None:
            spec = load_dataclass(TunnelSpec, fs.tunnel_spec, "tunnel_spec.json")
        else:
            raise BadInput(f"{fs.log}: --register tunnel needs a tunnel model (--tunnel PRESET|TOML); the log has none")
        xyz, _, _ = pcm.points(rec)
        S, rinfo = A.register_to_surface(xyz, Tunnel(spec).closest_points,
                                         with_scale=info["scale_source"] == "odometry")
        _transform(rec, S)
        corrected = S.apply_pose(corrected)
        sim_total = sim_total.then(S)
        info["surface_registration"] = rinfo
    info.update({"applied_scale": round(sim_total.scale, 6), "rotation_deg": round(sim_total.rotation_deg, 4),
                 "translation_m": [round(float(v), 4) for v in sim_total.t]})
    return rec, {k: corrected[i] for i, k in enumerate(keys)}, sim_total, info


def _centre_scale(rec: Any, fs: FrameSet) -> float:
    """metric / model scale from the spread of the reference camera's centres, logged against model (no lever
    arm is involved, so it holds for a model of any scale)."""
    cam = fs.recon_cameras[0]
    by_name = {f.images[cam]: f for f in fs.frames if cam in f.images}
    model, logged = [], []
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        f = by_name.get(im.name)
        if f is None:
            continue
        model.append(np.asarray(im.projection_center(), float).reshape(3))
        logged.append(fs.T_world_from_camera(f, cam)[:3, 3])
    if len(model) < 2:
        return 1.0
    M, L = np.array(model), np.array(logged)
    sm = float(np.sqrt(((M - M.mean(0)) ** 2).sum(1).mean()))
    sl = float(np.sqrt(((L - L.mean(0)) ** 2).sum(1).mean()))
    return sl / sm if sm > 1e-12 and sl > 1e-12 else 1.0


def _transform(rec: Any, S: A.Sim3) -> None:
    """Apply ``S`` to a pycolmap model in place (points, frames, images)."""
    from tunnelreport.photogrammetry import colmap as pcm

    pc = pcm.pycolmap_module()
    rec.transform(pc.Sim3d(S.scale, pc.Rotation3d(np.ascontiguousarray(S.R)), np.asarray(S.t, float).reshape(3, 1)))


def depth_scale(rec: Any, fs: FrameSet, max_dt_s: float = 0.06, radius_m: float = 8.0, max_angle_deg: float = 2.0,
                min_pairs: int = 50, min_cos: float = 0.2) -> tuple[float | None, dict[str, Any]]:
    """Metric scale of a model (metric / model units) from the depth camera, free of the odometry's drift.

    Each depth cloud logged within ``max_dt_s`` of a registered frame is placed with that frame's *SfM*
    pose (plus the depth mount, plus the odometry's motion over those few ms): the model points near it
    are expressed in the depth camera's frame in model units, and the cloud gives their metric range,
    interpolated on the plane of the 4 cloud points around each point's ray (no more than
    ``max_angle_deg`` away). Every quantity except the cloud's range comes from the model itself, so the
    ratio is the model's scale error alone; the depth camera need not see what the inspection cameras
    see at that instant (the SfM points of the wall ahead were seen by them later or earlier). Returns
    (median ratio, or None with the reason), info with the pair count and the ratio's spread.
    """
    from scipy.spatial import cKDTree

    from tunnelreport.errors import LogError
    from tunnelreport.gsd.flight import T_batch, interp_poses, load_flight
    from tunnelreport.photogrammetry import colmap as pcm
    from tunnelreport.replay import contract as C
    from tunnelreport.replay.reader import open_log

    try:
        fc = load_flight(Path(fs.log))
    except (OSError, LogError) as e:
        return None, {"reason": f"log not readable: {e}"}
    if not fc.has_depth:
        return None, {"reason": "no depth topic"}
    if "depth" not in fc.T_base_from_optical:
        return None, {"reason": "no depth camera mount in /tf_static"}
    t, p, q = fc.est
    sfm = pcm.frame_poses(rec, fs)
    frames = [f for f in fs.frames if f.key in sfm]
    if len(t) < 2 or not frames or len(rec.points3D) == 0:
        return None, {"reason": "no odometry, registered frame or model point"}
    stamps = np.array([f.stamp_ns for f in frames], np.int64)
    xyz = np.array([pt.xyz for pt in rec.points3D.values()], float)
    tree = cKDTree(xyz)
    # the search radius is in model units: take the model's scale from the odometry's (a few % off at most)
    steps = np.linalg.norm(np.diff(np.stack([sfm[f.key][:3, 3] for f in frames]), axis=0), axis=1)
    logged = np.linalg.norm(np.diff(np.stack([f.T_world_from_base[:3, 3] for f in frames]), axis=0), axis=1)
    model_per_m = float(steps.sum() / logged.sum()) if logged.sum() > 1e-6 else 1.0
    T_bd = fc.T_base_from_optical["depth"]
    max_range = 1.2 * fc.depth_max_range_m  # beyond: no-return rays published for free space, not surface
    max_chord = math.radians(max_angle_deg)  # neighbours are searched among unit vectors: chord ~ angle
    ratios, clouds = [], 0
    with open_log(Path(fs.log)) as log:
        for _, msg in log.messages([C.DEPTH_POINTS], start_ns=int(stamps[0]) - int(max_dt_s * 1e9),
                                   end_ns=int(stamps[-1]) + int(max_dt_s * 1e9)):
            k = int(np.argmin(np.abs(stamps - msg.stamp_ns)))
            if abs(int(stamps[k]) - msg.stamp_ns) > max_dt_s * 1e9:
                continue
            cloud = np.asarray(msg.points, float).reshape(-1, 3)
            r_c = np.linalg.norm(cloud, axis=1)
            ret = np.isfinite(r_c) & (r_c > 1e-6) & (r_c < max_range)
            cloud, r_c = cloud[ret], r_c[ret]
            if len(cloud) < 8:
                continue
            P, Q, ok = interp_poses(np.array([stamps[k], msg.stamp_ns]), t, p, q)
            if not ok.all():
                continue
            T_k, T_d = T_batch(P, Q)
            motion = invert_T(T_k) @ T_d  # base(frame) <- base(depth stamp), metric: a few cm at most
            motion[:3, 3] *= model_per_m
            T_md = sfm[frames[k].key] @ motion @ _scaled(T_bd, model_per_m)  # the depth camera in the model
            X = xyz[tree.query_ball_point(T_md[:3, 3], radius_m * model_per_m)]
            if len(X) == 0:
                continue
            T_dm = invert_T(T_md)
            Xd = X @ T_dm[:3, :3].T + T_dm[:3, 3]
            Xd = Xd[Xd[:, 2] > 1e-6]
            clouds += 1
            r_x = np.linalg.norm(Xd, axis=1)
            u = Xd / r_x[:, None]
            dist, j = cKDTree(cloud / r_c[:, None]).query(u, k=4, distance_upper_bound=max_chord)
            m = np.isfinite(dist).all(axis=1)
            if not m.any():
                continue
            nb = cloud[j[m]]  # (M, 4, 3): a plane through the 4 cloud points around each ray
            c = nb.mean(axis=1)
            evals, evecs = np.linalg.eigh(np.einsum("mki,mkj->mij", nb - c[:, None], nb - c[:, None]))
            nrm = evecs[:, :, 0]
            cos = np.einsum("mi,mi->m", nrm, u[m])
            good = (evals[:, 0] < 0.05 * np.maximum(evals[:, 1], 1e-12)) & (np.abs(cos) > min_cos)
            rng = np.einsum("mi,mi->m", nrm[good], c[good]) / cos[good]
            ratios.append(rng / r_x[m][good])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    r = r[np.isfinite(r) & (r > 0)]
    info: dict[str, Any] = {"clouds": clouds, "pairs": int(len(r))}
    if len(r) >= min_pairs:  # robust: drop pairs on another surface than the point (MAD, 3 sigma)
        med = float(np.median(r))
        mad = 1.4826 * float(np.median(np.abs(r - med)))
        r = r[np.abs(r - med) <= 3.0 * max(mad, 1e-4)]
    info["inliers"] = int(len(r))
    if len(r) < min_pairs:
        return None, {**info, "reason": f"only {len(r)} depth pairs agree (need {min_pairs})"}
    info["ratio_iqr"] = [round(float(np.percentile(r, 25)), 5), round(float(np.percentile(r, 75)), 5)]
    return float(np.median(r)), info


def _scaled(T: np.ndarray, s: float) -> np.ndarray:
    """A rigid transform with its translation scaled (a metric mount in model units)."""
    T = np.array(T, float, copy=True)
    T[:3, 3] *= s
    return T


# ----------------------------------------------------------------------------------------------
# Outputs


def write_model(rec: Any, path: Path) -> None:
    """COLMAP binary model into ``path`` (written beside it, then swapped in)."""
    tmp = path.with_name(path.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    old = path.with_name(path.name + ".old")
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)


def _colors(rec: Any) -> np.ndarray:
    pts = rec.points3D
    if len(pts) == 0:
        return np.zeros((0, 3), np.uint8)
    return np.array([p.color for p in pts.values()], np.uint8).reshape(-1, 3)


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of points (N, 3) with optional colours (N, 3) uint8, atomically."""
    from tunnelreport.atomic import atomic_open

    n = len(xyz)
    rgb = np.full((n, 3), 200, np.uint8) if rgb is None or len(rgb) != n else rgb
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    if n:
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rec["r"], rec["g"], rec["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with atomic_open(path, "wb") as f:
        f.write(head.encode())
        f.write(rec.tobytes())


def read_ply(path: Path) -> np.ndarray:
    """Points (N, 3) of a PLY written by :func:`write_ply`."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec = np.frombuffer(data[end:], dtype=dt)
    return np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(float)


def write_tum(path: Path, fs: FrameSet, poses: dict[str, np.ndarray]) -> None:
    """TUM trajectory ``stamp_s x y z qx qy qz qw`` of base_link, frames in time order."""
    from tunnelreport.atomic import atomic_open

    with atomic_open(path) as f:
        for fr in fs.frames:
            T = poses.get(fr.key)
            if T is None:
                continue
            q = matrix_to_quat_xyzw(T[:3, :3])
            p = T[:3, 3]
            f.write(f"{fr.stamp_ns / 1e9:.9f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                    f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps_ns (N,), T_world_from_base (N,4,4)) of a TUM trajectory file (for ``--poses FILE``)."""
    from tunnelreport.geometry.se3 import quat_xyzw_to_matrix

    rows = []
    for i, line in enumerate(Path(path).read_text().splitlines()):
        if not line.strip() or line.startswith("#"):
            continue
        v = line.split()
        if len(v) != 8:
            raise BadInput(f"{path}:{i + 1}: a TUM line has 8 numbers, got {len(v)}")
        rows.append([float(x) for x in v])
    a = np.array(rows).reshape(-1, 8)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quat_xyzw_to_matrix(a[:, 4:8])
    T[:, :3, 3] = a[:, 1:4]
    return np.round(a[:, 0] * 1e9).astype(np.int64), T


# ----------------------------------------------------------------------------------------------
# Figures


def image_depths(rec: Any) -> dict[str, float]:
    """Image name -> median depth (m) of the points it observes."""
    from tunnelreport.photogrammetry import colmap as pcm

    out = {}
    pts = rec.points3D
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        ids = [p.point3D_id for p in im.get_observation_points2D()]
        if not ids:
            continue
        xyz = np.array([pts[i].xyz for i in ids])
        T = pcm.matrix(im.cam_from_world())
        z = xyz @ T[:3, :3][2] + T[2, 3]
        out[im.name] = float(np.median(z))
    return out


def summarise(fs: FrameSet, rec: Any, est: dict[str, np.ndarray], xyz: np.ndarray, err: np.ndarray, tl: np.ndarray,
              opts: ReconstructOptions, sim: A.Sim3 | None, align_info: dict[str, Any] | None = None
              ) -> dict[str, Any]:
    """summary.json: the contract keys of issue 5 plus details.

    gsd_mm : Equation 1 at each registered image's median point depth d, GSD = d / f_px (the same as
        S_w d / (I_w f) with the pixel pitch S_w / I_w), median over images; ``gsd_best_mm`` the smallest.
    Simulated flights (tunnel spec and ground truth in the log):
    median_surface_error_mm : median distance of the points (map frame, as delivered) to the true lining;
    median_surface_error_gt_aligned_mm : the same after aligning the model to the ground-truth trajectory
        (the model's own shape accuracy, free of the odometry's drift);
    drift_raw_m / drift_corrected_m : RMS position error of the logged / delivered trajectory against the
        ground truth over the frames (``*_final_m``: at the last frame).
    """
    n_frames = len(fs.frames)
    names = fs.image_names()
    reg_names = {rec.image(i).name for i in rec.reg_image_ids()}
    depths = image_depths(rec) if len(xyz) else {}
    fx = {c: fs.cameras[c].K[0, 0] for c in fs.recon_cameras}
    gsd = [d * 1000.0 / fx[n.split("/", 1)[0]] for n, d in depths.items()]
    out: dict[str, Any] = {
        "log": fs.log,
        "mode": opts.mode,
        "cameras": list(fs.recon_cameras),
        "frames": n_frames,
        "registered_frames": len(est),
        "registered_pct": round(100.0 * len(est) / max(1, n_frames), 2),
        "images": len(names),
        "registered_images": len(reg_names),
        "points": int(len(xyz)),
        "mean_reprojection_error_px": round(float(err.mean()), 4) if len(err) else None,
        "mean_track_length": round(float(tl.mean()), 3) if len(tl) else None,
        "gsd_mm": round(float(np.median(gsd)), 3) if gsd else None,
        "gsd_best_mm": round(float(np.min(gsd)), 3) if gsd else None,
        "skipped": {k: v for k, v in fs.counts.items() if k.startswith("skipped")},
        "counts": fs.counts,
    }
    if align_info is not None:
        out["alignment"] = align_info
    if fs.tunnel_spec is not None and fs.has_ground_truth:
        out.update(_ground_truth_figures(fs, rec, est, xyz, opts, sim))
    return out


def _ground_truth_figures(fs: FrameSet, rec: Any, est: dict[str, np.ndarray], xyz: np.ndarray,
                          opts: ReconstructOptions, sim: A.Sim3 | None, align_info: dict[str, Any] | None = None
              ) -> dict[str, Any]:
    from tunnelreport.config import load_dataclass
    from tunnelreport.geometry.tunnel import Tunnel, TunnelSpec

    tunnel = Tunnel(load_dataclass(TunnelSpec, fs.tunnel_spec, "tunnel_spec.json"))
    out: dict[str, Any] = {}
    T_gt = {f.key: f.T_world_from_base_true for f in fs.frames if f.T_world_from_base_true is not None}
    T_log = {f.key: f.T_world_from_base for f in fs.frames}
    keys = [f.key for f in fs.frames if f.key in est and f.key in T_gt]
    allk = [f.key for f in fs.frames if f.key in T_gt]
    raw = A.position_errors(np.stack([T_log[k] for k in allk]), np.stack([T_gt[k] for k in allk]))
    out["drift_raw_m"] = round(A.rms(raw), 4)
    out["drift_raw_final_m"] = round(float(raw[-1]), 4)
    if keys:
        cor = A.position_errors(np.stack([est[k] for k in keys]), np.stack([T_gt[k] for k in keys]))
        out["drift_corrected_m"] = round(A.rms(cor), 4)
        out["drift_corrected_final_m"] = round(float(cor[-1]), 4)
        rot = A.rotation_errors_deg(np.stack([est[k] for k in keys]), np.stack([T_gt[k] for k in keys]))
        out["rotation_error_corrected_deg"] = round(float(np.median(rot)), 4)
    if len(xyz):
        d = tunnel.clearance(xyz)
        out["median_surface_error_mm"] = round(float(np.median(d)) * 1000, 3)
        out["p90_surface_error_mm"] = round(float(np.percentile(d, 90)) * 1000, 3)
        if len(keys) >= 3:
            g = A.align_poses(np.stack([est[k] for k in keys]), np.stack([T_gt[k] for k in keys]),
                              arm_m=opts.alignment.gt_arm_m, outlier_m=opts.alignment.gt_outlier_m)
            out["median_surface_error_gt_aligned_mm"] = round(float(np.median(tunnel.clearance(g.apply(xyz))))
                                                              * 1000, 3)
        out["completeness_pct"] = round(completeness(fs, tunnel, xyz, opts.completeness_radius_m), 3)
    return out


def completeness(fs: FrameSet, tunnel: Any, xyz: np.ndarray, radius_m: float, rays: tuple[int, int] = (16, 12),
                 max_range_m: float = 6.0) -> float:
    """% of the inspected surface (a grid of rays of each image from its true pose, hits within
    ``max_range_m``) that has a reconstructed point within ``radius_m``."""
    from scipy.spatial import cKDTree

    samples = []
    for f in fs.frames:
        for c in fs.recon_cameras:
            if c not in f.images or f.T_world_from_base_true is None:
                continue
            cam = fs.cameras[c]
            T = fs.T_world_from_camera(f, c, true=True)
            xs = (np.arange(rays[0]) + 0.5) * cam.width / rays[0]
            ys = (np.arange(rays[1]) + 0.5) * cam.height / rays[1]
            X, Y = np.meshgrid(xs, ys)
            d = np.stack([(X - cam.K[0, 2]) / cam.K[0, 0], (Y - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(X)],
                         -1).reshape(-1, 3)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            dw = d @ T[:3, :3].T
            h = tunnel.cast_distance(np.broadcast_to(T[:3, 3], dw.shape), dw)
            ok = np.isfinite(h) & (h <= max_range_m)
            samples.append(T[:3, 3] + dw[ok] * h[ok, None])
    if not samples or not len(xyz):
        return 0.0
    S = np.vstack(samples)
    dist, _ = cKDTree(xyz).query(S, k=1, distance_upper_bound=radius_m)
    return 100.0 * float(np.isfinite(dist).mean())


_ = invert_T
