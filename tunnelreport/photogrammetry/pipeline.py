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
odometry's); ``sfm`` runs rig-aware global (default) or incremental mapping without priors (the rig's
lever arms give metric scale) and aligns the model to the logged trajectory with a similarity fitted to positions
and attitude, weighted by the odometry's growing uncertainty (:func:`align.drift_weights`). The
aligned SfM trajectory is the drift-corrected pose estimate.
"""

from __future__ import annotations

import dataclasses
import json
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
    """Alignment of the SfM model to the logged trajectory (see align.align_poses).

    The rig's lever arms make the SfM model metric, so by default the applied alignment is rigid
    (``with_scale=False``): a similarity would hand the odometry's scale error (T265-class: ~1-3 %)
    back to the model. The similarity is still fitted and its scale reported (``alignment.scale``:
    odometry scale / model scale, a check of the metric rig)."""

    arm_m: float = 2.0
    outlier_m: float = 0.5
    sigma0_m: float = 0.02
    rw_m_per_sqrt_m: float = 0.05
    with_scale: bool = False
    # 5 %: well above a T265-class odometry scale error (sim/sensors.py: sigma 0.4 %; real T265 ~1-2 %)
    max_scale_error: float = 0.05
    # when the rig cannot fix the scale: take it from the depth camera (pipeline.depth_scale), not the odometry.
    # Off by default: on the 60 s benchmark flight the depth ranges from the logged poses were 1.3 % short of
    # the truth (the wall beside a camera was mapped from ~5 m back, and the drift between the two poses is
    # not zero-mean over one flight), worse than the odometry's scale; on a 10 s flight it halved the drift.
    depth_scale: bool = False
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

    log = Path(log)
    out_dir = Path(out_dir)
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
    """(frame keys, SfM base poses (K,4,4), transform onto the logged trajectory) for a model: positions
    and attitude, drift-weighted (:func:`align.drift_weights`), outliers dropped."""
    from tunnelreport.photogrammetry import colmap as pcm

    sfm = pcm.frame_poses(rec, fs)
    keys = [f.key for f in fs.frames if f.key in sfm]
    logged = {f.key: f.T_world_from_base for f in fs.frames}
    T_src = np.stack([sfm[k] for k in keys])
    T_dst = np.stack([logged[k] for k in keys])
    w = A.drift_weights(np.stack([f.T_world_from_base for f in fs.frames]), opts.sigma0_m, opts.rw_m_per_sqrt_m)
    w_by_key = {f.key: w[i] for i, f in enumerate(fs.frames)}
    ww = np.array([w_by_key[k] for k in keys])
    return keys, T_src, A.align_poses(T_src, T_dst, ww, opts.arm_m, with_scale, iterations=3,
                                      outlier_m=opts.outlier_m)


def map_and_align(db: Path, image_dir: Path, work: Path, fs: FrameSet, opts: ReconstructOptions
                  ) -> tuple[Any, dict[str, np.ndarray], A.Sim3, dict[str, Any]]:
    """SfM, then the alignment onto the logged trajectory, applied to the model.

    Scale: the similarity fit's scale (odometry / model) is the check. Within ``max_scale_error`` of 1
    the rig made the model metric and the applied transform is rigid (``with_scale=False``). Beyond it
    the rig's cross-camera overlap was too weak to fix the scale (e.g. the paper's rig flying straight:
    left, up and right barely overlap), and a model with fixed metric lever arms but a wrong scene
    scale is also distorted (each camera displaced by scale error x lever arm); the mapping is then
    redone with the lever arms free (``refine_sensor_from_rig``) and the similarity applied, so the
    scale comes from the odometry (``scale_source: odometry``).

    Returns (model, corrected base poses by key, applied transform, info).
    """
    from tunnelreport.photogrammetry import colmap as pcm

    a = opts.alignment
    rec = pcm.map_sfm(db, image_dir, work / "sfm", opts.mapper)
    if rec is None or rec.num_reg_frames() < MIN_FRAMES:
        raise BadInput(f"{fs.log}: SfM registered fewer than {MIN_FRAMES} frames (too little texture or "
                       f"overlap); try --mode poses")
    keys, T_src, sim = fit_alignment(rec, fs, a, True)
    info: dict[str, Any] = {"scale": round(sim.scale, 6), "scale_source": "rig"}
    if abs(sim.scale - 1.0) > a.max_scale_error:
        info["scale_source"] = "odometry"
        rec2 = pcm.map_sfm(db, image_dir, work / "sfm_free_rig",
                           dataclasses.replace(opts.mapper, refine_sensor_from_rig=True))
        if rec2 is not None and rec2.num_reg_frames() >= MIN_FRAMES:
            rec = rec2
            keys, T_src, sim = fit_alignment(rec, fs, a, True)
            info["scale_free_rig"] = round(sim.scale, 6)
    elif not a.with_scale:
        keys, T_src, sim = fit_alignment(rec, fs, a, False)
    _transform(rec, sim)
    corrected = sim.apply_pose(T_src)
    if info["scale_source"] == "odometry" and a.depth_scale:
        # the odometry's scale error and the weighted fit's short early baseline both leak into the model's
        # scale: take it from the depth camera instead, about the drift-weighted centroid, then re-fit rigidly
        s_depth, dinfo = depth_scale(rec, fs)
        info["depth_scale"] = dinfo
        if s_depth is not None:
            w = A.drift_weights(corrected, a.sigma0_m, a.rw_m_per_sqrt_m)
            c = (w / w.sum()) @ corrected[:, :3, 3]
            S = A.Sim3(s_depth, np.eye(3), (1.0 - s_depth) * c)
            _transform(rec, S)
            keys, T_src2, rigid = fit_alignment(rec, fs, a, False)
            _transform(rec, rigid)
            corrected = rigid.apply_pose(T_src2)
            sim = sim.then(S).then(rigid)
            info["scale_source"] = "depth"
            dinfo["ratio"] = round(s_depth, 6)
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
        S, rinfo = A.register_to_surface(xyz, Tunnel(spec).closest_points)
        _transform(rec, S)
        corrected = S.apply_pose(corrected)
        sim = sim.then(S)
        info["surface_registration"] = rinfo
    info.update({"applied_scale": round(sim.scale, 6), "rotation_deg": round(sim.rotation_deg, 4),
                 "translation_m": [round(float(v), 4) for v in sim.t]})
    return rec, {k: corrected[i] for i, k in enumerate(keys)}, sim, info


def _transform(rec: Any, S: A.Sim3) -> None:
    """Apply ``S`` to a pycolmap model in place (points, frames, images)."""
    from tunnelreport.photogrammetry import colmap as pcm

    pc = pcm.pycolmap_module()
    rec.transform(pc.Sim3d(S.scale, pc.Rotation3d(np.ascontiguousarray(S.R)), np.asarray(S.t, float).reshape(3, 1)))


def depth_scale(rec: Any, fs: FrameSet, per_image: int = 40, min_rays: int = 50, seed: int = 0
                ) -> tuple[float | None, dict[str, Any]]:
    """Metric scale of an aligned model from the depth camera, independent of the odometry's scale.

    For a sample of each registered image's observations, the pixel's ray is cast from the *logged* camera
    pose into the surface mapped from the logged depth clouds (``gsd.flight.build_surface``: voxel ray cast,
    then a plane fit of the raw depth points), and that metric range is compared with the model's own
    range to the point along its ray. The logged pose and the depth map drift together, so the pair is
    locally consistent however far the odometry has drifted; only its range is used. Returns (the median
    ratio metric / model, or None with the reason), info with the ray count and the ratio's spread.
    """
    from tunnelreport.errors import LogError
    from tunnelreport.gsd.flight import build_surface, load_flight

    try:
        fc = load_flight(Path(fs.log))
    except (OSError, LogError) as e:
        return None, {"reason": f"log not readable: {e}"}
    if not fc.has_depth:
        return None, {"reason": "no depth topic"}
    t = fc.est[0]
    if len(t) < 2:
        return None, {"reason": "no odometry"}
    mid = int((int(t[0]) + int(t[-1])) // 2)
    try:
        surf = build_surface(fc, Path(fs.log), mid, (int(t[-1]) - int(t[0])) / 2e9 + 1.0)
    except LogError as e:
        return None, {"reason": str(e)}
    by_name = {f.images[c]: (f, c) for f in fs.frames for c in f.images}
    rng = np.random.default_rng(seed)
    pts = rec.points3D
    O, D, L = [], [], []
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        if im.name not in by_name:
            continue
        frame, cam = by_name[im.name]
        obs = im.get_observation_points2D()
        if not obs:
            continue
        pick = rng.choice(len(obs), size=min(per_image, len(obs)), replace=False)
        xy = np.array([obs[k].xy for k in pick], float)
        X = np.array([pts[obs[k].point3D_id].xyz for k in pick], float)
        T_cw = matrix(im.cam_from_world())
        C = -T_cw[:3, :3].T @ T_cw[:3, 3]
        rays_cam = np.asarray(im.camera.cam_from_img(xy), float)
        rays_cam = np.column_stack([rays_cam, np.ones(len(rays_cam))])
        T_log = fs.T_world_from_camera(frame, cam)
        d = rays_cam @ T_log[:3, :3].T
        O.append(np.broadcast_to(T_log[:3, 3], d.shape))
        D.append(d / np.linalg.norm(d, axis=1, keepdims=True))
        L.append(np.linalg.norm(X - C, axis=1))
    if not O:
        return None, {"reason": "no observations"}
    hits = surf.cast(np.vstack(O), np.vstack(D))
    model = np.concatenate(L)
    ok = np.isfinite(hits.t) & (model > 1e-6)
    r = hits.t[ok] / model[ok]
    if len(r) >= min_rays:  # robust: drop rays that hit another surface than the point (MAD, 3 sigma)
        med = float(np.median(r))
        mad = 1.4826 * float(np.median(np.abs(r - med)))
        r = r[np.abs(r - med) <= 3.0 * max(mad, 1e-4)]
    info = {"rays": int(ok.sum()), "inliers": int(len(r))}
    if len(r) < min_rays:
        return None, {**info, "reason": f"only {len(r)} depth rays agree (need {min_rays})"}
    info["ratio_iqr"] = [round(float(np.percentile(r, 25)), 5), round(float(np.percentile(r, 75)), 5)]
    return float(np.median(r)), info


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
    out = {}
    pts = rec.points3D
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        ids = [p.point3D_id for p in im.get_observation_points2D()]
        if not ids:
            continue
        xyz = np.array([pts[i].xyz for i in ids])
        T = matrix(im.cam_from_world())
        z = xyz @ T[:3, :3][2] + T[2, 3]
        out[im.name] = float(np.median(z))
    return out


def matrix(r: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = r.matrix()
    return T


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
                              arm_m=opts.alignment.arm_m, outlier_m=opts.alignment.outlier_m)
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
