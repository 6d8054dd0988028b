"""pycolmap adapter (4.2.1): database with rig and pose priors, SIFT, matching, triangulation, mapping.

Each stage takes paths and a :class:`~tunnelreport.photogrammetry.frames.FrameSet` and is resumable:
COLMAP skips images that already have features and pairs that already have matches, and the rig and
priors are written only when the database lacks them. Traps handled here (shared/notes/colmap.md):
image ids do not follow name order (everything maps by name); principal point +0.5 px; calibrated
intrinsics are locked; ``sensor_from_rig`` is kept exact (``ba_refine_sensor_from_rig=False``);
quaternions are xyzw.

**Import order**: ``cv2`` must be imported before ``pycolmap`` (with pycolmap first, OpenCV's PNG
encoder crashes in ``deflateEnd`` on a zlib clash); :func:`pycolmap_module` does that.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport.geometry.se3 import invert_T
from tunnelreport.photogrammetry.align import select_pairs
from tunnelreport.photogrammetry.frames import FrameSet


def pycolmap_module():
    import cv2  # noqa: F401 - must precede pycolmap (see module doc)
    import pycolmap

    return pycolmap


@dataclass(frozen=True)
class FeatureOptions:
    """CPU SIFT. ``first_octave=0``: the default -1 upsamples 2x and is 3-4x slower for ~2x keypoints
    (notes/colmap.md, run1 vs run2); ``max_image_size`` caps the Basler (4096 px) cost."""

    max_num_features: int = 4096
    first_octave: int = 0
    max_image_size: int = 1600
    num_threads: int = 2


@dataclass(frozen=True)
class MatchOptions:
    """Pairs from the logged poses (sequential in time per camera + spatial), matched and verified.

    ``rig_verification`` (generalised relative pose over whole frames) is off by default: on 2 loaded
    cores it made matching 33x slower (106 s vs 3.2 s for 77 pairs of 320x240 images, measured with
    pycolmap 4.2.1); plain two-view verification already feeds a rig-aware mapper."""

    overlap: int = 4
    max_distance_m: float = 1.5
    max_angle_deg: float = 60.0
    max_neighbors: int = 6
    num_threads: int = 2
    rig_verification: bool = False


@dataclass(frozen=True)
class MapperOptions:
    """``sfm`` mapper: ``global`` (GLOMAP: rotation averaging + global positioning over every verified
    pair, so the rig's cross-camera pairs fix the metric scale) or ``incremental``. Measured on the
    2-camera synthetic test flight: global 7.9 s, camera steps 0.252-0.257 m for a true 0.25 m (metric);
    incremental 23 s with only 23 of 1226 points seen by both cameras, steps 0.108 m (scale 2.3x off:
    its two-view initialisation fixes an arbitrary scale that the constant rig cannot correct)."""

    mapper: str = "global"
    refine_sensor_from_rig: bool = False  # lever arms free (the scale then comes from the alignment)
    num_threads: int = 2
    prior_sigma_m: float = 0.5  # pose-prior position sigma written to the database (T265-class drift)
    init_min_tri_angle_deg: float = 8.0  # COLMAP's 16 deg rarely occurs between close inspection frames
    min_num_matches: int = 15
    random_seed: int = 0


def camera_ids_by_sensor(db: Any) -> dict[str, int]:
    """Sensor name (image folder) -> COLMAP camera id, from the images already in the database."""
    out: dict[str, int] = {}
    for im in db.read_all_images():
        out.setdefault(im.name.split("/", 1)[0], im.camera_id)
    return out


def build_database(db_path: Path, image_dir: Path, fs: FrameSet, options: FeatureOptions = FeatureOptions(),
                   mapper: MapperOptions = MapperOptions()) -> dict[str, Any]:
    """Cameras, images and SIFT features (per sensor), the rig (logged mounts), pose priors.

    Returns {"extracted": images newly extracted, "extract_s": seconds, "images": total}.
    """
    pc = pycolmap_module()
    db_path = Path(db_path)
    db_path.parent.mkdir(parents=True, exist_ok=True)
    cams = fs.recon_cameras
    with pc.Database.open(str(db_path)) as db:
        have = {im.name for im in db.read_all_images() if db.num_keypoints_for_image(im.image_id) > 0}
        cam_ids = camera_ids_by_sensor(db)
        rig_done = db.num_rigs() == 1 and db.num_frames() == len(fs.frames)
    if rig_done and len(have) < len(fs.image_names()):
        raise RuntimeError(f"{db_path}: rig applied but features incomplete; delete the database to restart")
    eo = pc.FeatureExtractionOptions(num_threads=options.num_threads, max_image_size=options.max_image_size)
    eo.sift.first_octave = options.first_octave
    eo.sift.max_num_features = options.max_num_features
    n_new = 0
    t0 = time.perf_counter()
    for c in cams:
        names = [n for n in fs.image_names((c,)) if n not in have]
        if not names:
            continue
        model, params = fs.cameras[c].colmap_camera()
        ro = pc.ImageReaderOptions(camera_model=model, camera_params=params)
        if c in cam_ids:
            ro.existing_camera_id = cam_ids[c]
        pc.extract_features(str(db_path), str(image_dir), image_names=names, camera_mode=pc.CameraMode.SINGLE,
                            reader_options=ro, extraction_options=eo, device=pc.Device.cpu)
        n_new += len(names)
    extract_s = time.perf_counter() - t0
    with pc.Database.open(str(db_path)) as db:
        if not (db.num_rigs() == 1 and db.num_frames() == len(fs.frames)):
            apply_rig(db, fs)
        if db.num_pose_priors() == 0:
            write_priors(db, fs, mapper.prior_sigma_m)
        n_images = db.num_images()
    return {"extracted": n_new, "extract_s": extract_s, "images": n_images}


def apply_rig(db: Any, fs: FrameSet) -> None:
    """One rig: the first reconstruction camera is the reference sensor; the others get
    ``cam_from_rig`` from the logged mounts. Images group into frames by their ``<frame key>`` suffix."""
    pc = pycolmap_module()
    cams = fs.recon_cameras
    T_base_ref = fs.cameras[cams[0]].T_base_from_optical
    cfg_cams = [pc.RigConfigCamera(ref_sensor=True, image_prefix=f"{cams[0]}/")]
    for c in cams[1:]:
        T_cam_from_rig = invert_T(fs.cameras[c].T_base_from_optical) @ T_base_ref
        cfg_cams.append(pc.RigConfigCamera(image_prefix=f"{c}/", cam_from_rig=rigid(T_cam_from_rig)))
    pc.apply_rig_config([pc.RigConfig(cameras=cfg_cams)], db)


def rigid(T: np.ndarray):
    """4x4 -> pycolmap.Rigid3d."""
    pc = pycolmap_module()
    return pc.Rigid3d(pc.Rotation3d(np.ascontiguousarray(T[:3, :3])), np.ascontiguousarray(T[:3, 3]).reshape(3, 1))


def matrix(r: Any) -> np.ndarray:
    """pycolmap.Rigid3d -> 4x4."""
    T = np.eye(4)
    T[:3, :4] = r.matrix()
    return T


def write_priors(db: Any, fs: FrameSet, sigma_m: float) -> None:
    """Position priors: each image's camera centre from the logged body pose and its mount."""
    pc = pycolmap_module()
    by_name = {im.name: im for im in db.read_all_images()}
    for f in fs.frames:
        for c in fs.recon_cameras:
            name = f.images.get(c)
            if name is None or name not in by_name:
                continue
            C = fs.T_world_from_camera(f, c)[:3, 3]
            db.write_pose_prior(pc.PosePrior(position=C.reshape(3, 1), position_covariance=np.eye(3) * sigma_m**2,
                                             coordinate_system=pc.PosePriorCoordinateSystem.CARTESIAN,
                                             corr_data_id=by_name[name].data_id))


def image_table(fs: FrameSet) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(names, frame index (N,), camera index (N,), T_world_from_cam (N,4,4)) of the reconstruction images."""
    names, fi, ci, T = [], [], [], []
    for f in fs.frames:
        for k, c in enumerate(fs.recon_cameras):
            if c in f.images:
                names.append(f.images[c])
                fi.append(f.index)
                ci.append(k)
                T.append(fs.T_world_from_camera(f, c))
    return names, np.array(fi, int), np.array(ci, int), np.array(T).reshape(-1, 4, 4)


def match(db_path: Path, fs: FrameSet, work_dir: Path, options: MatchOptions = MatchOptions()) -> dict[str, Any]:
    """Select pairs from the poses (:func:`align.select_pairs`), match and verify them (rig-aware).

    Returns {"pairs": n, "match_s": seconds, "verified_pairs": n}.
    """
    pc = pycolmap_module()
    from tunnelreport.atomic import atomic_open

    names, fi, ci, T = image_table(fs)
    pairs = select_pairs(fi, ci, T, options.overlap, options.max_distance_m, options.max_angle_deg,
                         options.max_neighbors)
    pairs_path = Path(work_dir) / "pairs.txt"
    with atomic_open(pairs_path) as f:
        for i, j in pairs:
            f.write(f"{names[i]} {names[j]}\n")
    mo = pc.FeatureMatchingOptions(num_threads=options.num_threads)
    mo.rig_verification = options.rig_verification
    po = pc.ImportedPairingOptions()
    po.match_list_path = str(pairs_path)
    t0 = time.perf_counter()
    pc.match_image_pairs(str(db_path), matching_options=mo, pairing_options=po, device=pc.Device.cpu)
    dt = time.perf_counter() - t0
    with pc.Database.open(str(db_path)) as db:
        nv = db.num_verified_image_pairs()
    return {"pairs": int(len(pairs)), "match_s": dt, "verified_pairs": int(nv)}


def _pipeline_options(m: MapperOptions) -> Any:
    pc = pycolmap_module()
    o = pc.IncrementalPipelineOptions(num_threads=m.num_threads, random_seed=m.random_seed)
    o.ba_refine_focal_length = False
    o.ba_refine_principal_point = False
    o.ba_refine_extra_params = False
    o.ba_refine_sensor_from_rig = m.refine_sensor_from_rig
    o.min_num_matches = m.min_num_matches
    o.mapper.init_min_tri_angle = m.init_min_tri_angle_deg
    o.mapper.num_threads = m.num_threads
    return o


def triangulate_known(db_path: Path, image_dir: Path, out_dir: Path, fs: FrameSet,
                      options: MapperOptions = MapperOptions()) -> Any:
    """``poses`` mode: the logged poses held fixed (rig from the database), points triangulated."""
    pc = pycolmap_module()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = pc.Reconstruction()
    ref = fs.recon_cameras[0]
    key_of = {}
    with pc.Database.open(str(db_path)) as db:
        for cam in db.read_all_cameras():
            rec.add_camera(cam)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        images = {im.image_id: im for im in db.read_all_images()}
        frame_of_key = {f.key: f for f in fs.frames}
        for im in images.values():
            key_of[im.frame_id] = im.name.split("/", 1)[1].rsplit(".", 1)[0]
        frames = db.read_all_frames()
        for fr in frames:
            f = frame_of_key[key_of[fr.frame_id]]
            fr.rig_from_world = rigid(invert_T(fs.T_world_from_camera(f, ref)))
            rec.add_frame(fr)
        for im in images.values():
            rec.add_image(im)
        for fr in frames:
            rec.register_frame(fr.frame_id)
    o = _pipeline_options(options)
    o.ba_refine_sensor_from_rig = False  # the logged mounts are the truth here
    return pc.triangulate_points(rec, str(db_path), str(image_dir), str(out_dir), clear_points=True, options=o,
                                 refine_intrinsics=False)


def map_sfm(db_path: Path, image_dir: Path, out_dir: Path, options: MapperOptions = MapperOptions()) -> Any:
    """``sfm`` mode with ``options.mapper``; the largest model or None."""
    if options.mapper == "incremental":
        return map_incremental(db_path, image_dir, out_dir, options)
    if options.mapper != "global":
        from tunnelreport.errors import BadInput

        raise BadInput(f"unknown mapper '{options.mapper}'; valid: global, incremental")
    return map_global(db_path, image_dir, out_dir, options)


def map_global(db_path: Path, image_dir: Path, out_dir: Path, options: MapperOptions = MapperOptions()) -> Any:
    """Rig-aware global mapping (GLOMAP in pycolmap 4.2.1), CPU only, rig and intrinsics held fixed."""
    pc = pycolmap_module()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    g = pc.GlobalPipelineOptions(num_threads=options.num_threads, random_seed=options.random_seed,
                                 min_num_matches=options.min_num_matches)
    m = g.mapper
    m.num_threads = options.num_threads
    m.random_seed = options.random_seed
    r = options.refine_sensor_from_rig
    m.refine_sensor_from_rig = r
    m.rotation_averaging.refine_sensor_from_rig = r
    m.global_positioning.refine_sensor_from_rig = r
    m.global_positioning.use_gpu = False
    m.bundle_adjustment.refine_sensor_from_rig = r
    m.bundle_adjustment.refine_focal_length = False
    m.bundle_adjustment.refine_principal_point = False
    m.bundle_adjustment.refine_extra_params = False
    m.bundle_adjustment.ceres.use_gpu = False
    recs = pc.global_mapping(str(db_path), str(image_dir), str(out_dir), g)
    if not recs:
        return None
    return max(recs.values(), key=lambda r: r.num_reg_images())


def map_incremental(db_path: Path, image_dir: Path, out_dir: Path, options: MapperOptions = MapperOptions()) -> Any:
    """``sfm`` mode: rig-aware incremental mapping without priors (the rig fixes the metric scale).
    Returns the largest model (most registered images) or None."""
    pc = pycolmap_module()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    recs = pc.incremental_mapping(str(db_path), str(image_dir), str(out_dir), options=_pipeline_options(options))
    if not recs:
        return None
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    # The mapper normalises the scene during bundle adjustment, which scales the rigs' lever arms as
    # well (measured: 0.283 m came back as 0.697 m). Restore the logged (metric) lever arms; this is
    # what makes the rig's scale metric without priors.
    if options.refine_sensor_from_rig:
        return rec
    orig = pc.RigMap()
    with pc.Database.open(str(db_path)) as db:
        for rig in db.read_all_rigs():
            orig[rig.rig_id] = rig
    # False when no registered frame has two cameras (e.g. a one-camera reconstruction): there is no lever arm
    # to take the scale from, and map_and_align takes it from the camera centres and the depth camera
    pc.align_reconstruction_to_orig_rig_scales(orig, rec)
    return rec


def frame_poses(rec: Any, fs: FrameSet) -> dict[str, np.ndarray]:
    """Frame key -> T_world_from_base (4x4) for every registered frame of ``rec`` (via the reference
    camera's mount; a frame whose reference image failed still has the rig pose)."""
    T_base_ref = fs.cameras[fs.recon_cameras[0]].T_base_from_optical
    out = {}
    for fid in rec.reg_frame_ids():
        fr = rec.frame(fid)
        key = None
        for iid in fr.image_ids:
            im = rec.image(iid.id if hasattr(iid, "id") else iid)
            key = im.name.split("/", 1)[1].rsplit(".", 1)[0]
            break
        if key is None:
            continue
        T_world_from_rig = invert_T(matrix(fr.rig_from_world))
        out[key] = T_world_from_rig @ invert_T(T_base_ref)
    return out


def points(rec: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (N,3), reprojection error (N,), track length (N,)) of the model's 3D points."""
    pts = rec.points3D
    if len(pts) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, int)
    xyz = np.array([p.xyz for p in pts.values()])
    err = np.array([p.error for p in pts.values()])
    tl = np.array([p.track.length() for p in pts.values()])
    return xyz, err, tl
