"""Stage 1: synchronised frames from a flight log (one frame = every camera at one trigger).

Reads the log twice, streaming: first the small topics (``/odometry``, ``/ground_truth/odometry``,
``/tf_static``, ``camera_info``), then the images. Images of one trigger share a stamp (within
``sync_tolerance_ns``); a trigger becomes a frame when its estimated pose can be interpolated from
odometry and the drone moved ``min_spacing_m`` or turned ``min_rotation_deg`` since the last kept
frame (SfM needs parallax, not 15 Hz duplicates). Only kept frames are decoded and written, as
lossless PNG files ``<camera>/<frame key>.png`` under the image folder (COLMAP's rig naming: the
same suffix groups images into one frame).

Skipped and counted: images without a pose (outside or in a gap of the odometry), images of a
camera without camera_info, undecodable images. A camera without a mount on ``/tf_static`` takes
its mount from the rig preset (counted in ``mounts_from_preset``).

Poses: ``T_world_from_base`` (4x4) with world = the log's ``odom`` frame for the estimate (odom ==
map at take-off, DESIGN.md section 3) and ``map`` for the ground truth.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport.errors import BadInput
from tunnelreport.geometry.se3 import invert_T, make_T, quat_xyzw_to_matrix

FRAMES_FILE = "frames.json"
_NS = 1_000_000_000


@dataclass(frozen=True)
class FrameOptions:
    """Which triggers become frames.

    cameras : cameras to reconstruct (None: every visual camera with images in the log).
    extra_cameras : further cameras extracted for the mosaic only (thermal by default, when present).
    min_spacing_m : keep a trigger once the estimated position moved this far since the last kept
        frame. 0.3 m at 2.5 m from the wall keeps ~90 % overlap for the IDS cameras (84 deg HFOV).
    min_rotation_deg : ... or the attitude turned this much.
    max_frames : stop after this many frames (None: all).
    sync_tolerance_ns : images within this of the first image of a trigger belong to it.
    max_pose_gap_s : no pose is interpolated across an odometry gap longer than this.
    """

    cameras: tuple[str, ...] | None = None
    extra_cameras: tuple[str, ...] | None = ("thermal",)
    min_spacing_m: float = 0.3
    min_rotation_deg: float = 10.0
    max_frames: int | None = None
    sync_tolerance_ns: int = 2_000_000
    max_pose_gap_s: float = 0.1


@dataclass
class CameraModel:
    """One camera as the log describes it. ``K`` uses the ROS/OpenCV pixel-centre convention."""

    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    D: np.ndarray  # (n,) plumb_bob distortion
    T_base_from_optical: np.ndarray  # (4, 4)
    thermal: bool = False

    def colmap_camera(self) -> tuple[str, str]:
        """(COLMAP model name, comma-separated parameters), principal point shifted by +0.5 px because
        COLMAP puts the centre of the top-left pixel at (0.5, 0.5)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2] + 0.5, self.K[1, 2] + 0.5
        d = np.zeros(4) if self.D.size == 0 else np.pad(self.D, (0, max(0, 4 - self.D.size)))[:4]
        if np.allclose(d, 0.0):
            return "PINHOLE", ",".join(repr(float(v)) for v in (fx, fy, cx, cy))
        return "OPENCV", ",".join(repr(float(v)) for v in (fx, fy, cx, cy, *d))

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "width": self.width, "height": self.height, "K": self.K.tolist(),
                "D": self.D.tolist(), "T_base_from_optical": self.T_base_from_optical.tolist(),
                "thermal": self.thermal}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> CameraModel:
        return cls(d["name"], int(d["width"]), int(d["height"]), np.array(d["K"], float), np.array(d["D"], float),
                   np.array(d["T_base_from_optical"], float), bool(d["thermal"]))


@dataclass
class Frame:
    """One trigger: its stamp, estimated (and true) body pose, and image names per camera."""

    index: int
    key: str  # zero-padded, so name order = time order (COLMAP's sequential tools sort by name)
    stamp_ns: int
    T_world_from_base: np.ndarray  # (4, 4) estimated (odometry)
    T_world_from_base_true: np.ndarray | None  # (4, 4) ground truth, simulation only
    images: dict[str, str] = field(default_factory=dict)  # camera -> name relative to the image folder

    def to_json(self) -> dict[str, Any]:
        return {"index": self.index, "key": self.key, "stamp_ns": self.stamp_ns,
                "T_world_from_base": self.T_world_from_base.tolist(),
                "T_world_from_base_true": None if self.T_world_from_base_true is None
                else self.T_world_from_base_true.tolist(), "images": self.images}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Frame:
        gt = d.get("T_world_from_base_true")
        return cls(int(d["index"]), d["key"], int(d["stamp_ns"]), np.array(d["T_world_from_base"], float),
                   None if gt is None else np.array(gt, float), dict(d["images"]))


@dataclass
class FrameSet:
    """The frames of a flight, the cameras, what was skipped, and the simulation's tunnel spec."""

    log: str
    cameras: dict[str, CameraModel]
    frames: list[Frame]
    recon_cameras: tuple[str, ...]
    counts: dict[str, int]
    tunnel_spec: dict[str, Any] | None = None
    options: dict[str, Any] = field(default_factory=dict)

    def image_names(self, cameras: tuple[str, ...] | None = None) -> list[str]:
        cams = self.recon_cameras if cameras is None else cameras
        return [f.images[c] for f in self.frames for c in cams if c in f.images]

    def T_world_from_camera(self, frame: Frame, camera: str, true: bool = False) -> np.ndarray:
        T = frame.T_world_from_base_true if true else frame.T_world_from_base
        if T is None:
            raise BadInput(f"{self.log}: frame {frame.key} has no ground-truth pose")
        return T @ self.cameras[camera].T_base_from_optical

    @property
    def has_ground_truth(self) -> bool:
        return any(f.T_world_from_base_true is not None for f in self.frames)

    def to_json(self) -> dict[str, Any]:
        return {"log": self.log, "cameras": {k: v.to_json() for k, v in self.cameras.items()},
                "recon_cameras": list(self.recon_cameras), "counts": self.counts,
                "tunnel_spec": self.tunnel_spec, "options": self.options,
                "frames": [f.to_json() for f in self.frames]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> FrameSet:
        return cls(d["log"], {k: CameraModel.from_json(v) for k, v in d["cameras"].items()},
                   [Frame.from_json(f) for f in d["frames"]], tuple(d["recon_cameras"]), dict(d["counts"]),
                   d.get("tunnel_spec"), dict(d.get("options", {})))

    def save(self, path: Path) -> None:
        from tunnelreport.atomic import write_json

        write_json(path, self.to_json())

    @classmethod
    def load(cls, path: Path) -> FrameSet:
        return cls.from_json(json.loads(Path(path).read_text()))


# ----------------------------------------------------------------------------------------------
# Pure helpers


def slerp_xyzw(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical interpolation of xyzw quaternions, row-wise: (N,4), (N,4), (N,) -> (N,4) unit."""
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    st = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / st)
    w1 = np.where(small, a, np.sin(a * theta) / st)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate_poses(t_query_ns: np.ndarray, t_ns: np.ndarray, p: np.ndarray, q_xyzw: np.ndarray,
                      max_gap_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Poses at query stamps from a pose series (linear position, slerp attitude).

    Parameters
    ----------
    t_query_ns : (M,) int query stamps.
    t_ns : (N,) int increasing stamps; p : (N, 3) positions; q_xyzw : (N, 4) attitudes.

    Returns
    -------
    valid : (M,) bool, False outside the series or across a gap longer than ``max_gap_s``.
    T : (M, 4, 4) poses (identity where not valid).
    """
    tq = np.asarray(t_query_ns, np.int64)
    T = np.tile(np.eye(4), (len(tq), 1, 1))
    valid = np.zeros(len(tq), bool)
    if len(t_ns) == 0 or len(tq) == 0:
        return valid, T
    t = np.asarray(t_ns, np.int64)
    i1 = np.clip(np.searchsorted(t, tq, side="left"), 0, len(t) - 1)
    i0 = np.clip(i1 - 1, 0, len(t) - 1)
    exact = t[i1] == tq
    i0 = np.where(exact, i1, i0)
    gap = (t[i1] - t[i0]).astype(float)
    valid = (tq >= t[0]) & (tq <= t[-1]) & (gap <= max_gap_s * _NS)
    a = np.where(gap > 0, (tq - t[i0]) / np.where(gap > 0, gap, 1.0), 0.0)
    pos = p[i0] + a[:, None] * (p[i1] - p[i0])
    q = slerp_xyzw(q_xyzw[i0], q_xyzw[i1], a)
    T[:, :3, :3] = quat_xyzw_to_matrix(q)
    T[:, :3, 3] = pos
    T[~valid] = np.eye(4)
    return valid, T


def select_keyframes(T_world_from_base: np.ndarray, min_spacing_m: float, min_rotation_deg: float) -> np.ndarray:
    """Indices (K,) of poses (N,4,4) kept greedily: the first, then each one that moved or turned enough
    since the last kept."""
    keep: list[int] = []
    for i in range(len(T_world_from_base)):
        if not keep:
            keep.append(i)
            continue
        A, B = T_world_from_base[keep[-1]], T_world_from_base[i]
        dist = float(np.linalg.norm(B[:3, 3] - A[:3, 3]))
        c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0
        ang = math.degrees(math.acos(max(-1.0, min(1.0, c))))
        if dist >= min_spacing_m or ang >= min_rotation_deg:
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def _compose_mount(tf: dict[tuple[str, str], np.ndarray], camera: str) -> np.ndarray | None:
    """T_base_from_optical by chaining static transforms base_link -> ... -> <camera>_optical_frame."""
    target = f"{camera}_optical_frame"
    parent_of = {child: parent for (parent, child) in tf}
    chain = []
    node = target
    for _ in range(16):
        if node == "base_link":
            T = np.eye(4)
            for parent, child in reversed(chain):
                T = T @ tf[(parent, child)]
            return T
        if node not in parent_of:
            return None
        chain.append((parent_of[node], node))
        node = parent_of[node]
    return None


# ----------------------------------------------------------------------------------------------
# The stage


def extract_frames(log_path: str | Path, image_dir: Path, options: FrameOptions = FrameOptions(),
                   rig: str = "paper", on_progress: Callable[[float], None] | None = None) -> FrameSet:
    """Read ``log_path`` and write the kept frames' images under ``image_dir``. See the module doc.

    Raises :class:`BadInput` when the log has no images or no odometry.
    """
    import cv2

    from tunnelreport import messages as M
    from tunnelreport.atomic import atomic_path
    from tunnelreport.replay import contract as C
    from tunnelreport.replay.reader import decode_image, open_log

    image_dir = Path(image_dir)
    counts = {"images_read": 0, "skipped_no_pose": 0, "skipped_no_camera_info": 0, "skipped_undecodable": 0,
              "triggers": 0, "triggers_not_kept": 0, "mounts_from_preset": 0, "frames": 0}
    with open_log(log_path) as log:
        topics = {t.name: t for t in log.topics() if t.count > 0}
        img_topics: dict[str, str] = {}
        for name in topics:
            cam = C.camera_from_topic(name)
            if cam and "/image_raw" in name:
                img_topics.setdefault(cam, name)
                if name.endswith("/compressed"):
                    img_topics[cam] = name
        if not img_topics:
            raise BadInput(f"{log_path}: no camera images (/cameras/<name>/image_raw[/compressed])")
        if C.ODOMETRY not in topics:
            raise BadInput(f"{log_path}: no {C.ODOMETRY}; frames need poses")
        from tunnelreport.rig import load_rig

        rig_spec = load_rig(rig)
        thermal_names = {c.name for c in rig_spec.cameras if c.thermal} | {"thermal"}
        if options.cameras is None:
            recon = tuple(c for c in img_topics if c not in thermal_names)
        else:
            recon = tuple(options.cameras)
            missing = [c for c in recon if c not in img_topics]
            if missing:
                raise BadInput(f"{log_path}: no images for camera(s) {', '.join(missing)}; "
                               f"cameras with images: {', '.join(sorted(img_topics))}")
        extra = tuple(c for c in (options.extra_cameras or ()) if c in img_topics and c not in recon)
        wanted = recon + extra
        if not recon:
            raise BadInput(f"{log_path}: no visual camera images to reconstruct from")

        # ---- pass 1: poses, mounts, intrinsics ------------------------------------------------
        odo: dict[str, list] = {C.ODOMETRY: [], C.GROUND_TRUTH_ODOMETRY: []}
        tf: dict[tuple[str, str], np.ndarray] = {}
        infos: dict[str, M.CameraInfo] = {}
        small = [C.ODOMETRY, C.GROUND_TRUTH_ODOMETRY, C.TF_STATIC] + [C.camera_info_topic(c) for c in wanted]
        for _, msg in log.messages(topics=[t for t in small if t in topics]):
            if isinstance(msg, M.Odometry):
                odo[msg.topic].append((msg.stamp_ns, msg.position, msg.quat_xyzw))
            elif isinstance(msg, M.TFMessage):
                for tr in msg.transforms:
                    tf[(tr.parent, tr.child)] = make_T(quat_xyzw_to_matrix(tr.quat_xyzw), tr.translation)
            elif isinstance(msg, M.CameraInfo) and msg.camera not in infos:
                infos[msg.camera] = msg
        series = {}
        for topic, rows in odo.items():
            if rows:
                rows.sort(key=lambda r: r[0])
                series[topic] = (np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows]),
                                 np.array([r[2] for r in rows]))
        cameras: dict[str, CameraModel] = {}
        for c in wanted:
            info = infos.get(c)
            if info is None:
                continue
            T = _compose_mount(tf, c)
            if T is None:
                try:
                    T = rig_spec.camera(c).mount.T_base_from_optical()
                except BadInput:
                    continue
                counts["mounts_from_preset"] += 1
            thermal = c in thermal_names
            cameras[c] = CameraModel(c, int(info.width), int(info.height), np.asarray(info.K, float),
                                     np.asarray(info.D, float), T, thermal)
        tunnel_spec = None
        if any(a.name == "tunnel_spec.json" for a in log.attachments()):
            tunnel_spec = json.loads(log.attachment("tunnel_spec.json"))

        # ---- pass 2: triggers -> frames ---------------------------------------------------------
        t_odo, p_odo, q_odo = series[C.ODOMETRY]
        gt = series.get(C.GROUND_TRUTH_ODOMETRY)
        frames: list[Frame] = []
        last_kept: np.ndarray | None = None
        duration = max(1, (log.end_ns or 1) - (log.start_ns or 0))
        t_first = log.start_ns or 0
        group: list[M.Image] = []

        def flush(group: list[M.Image]) -> None:
            nonlocal last_kept
            if not group:
                return
            counts["triggers"] += 1
            stamp = group[0].stamp_ns
            usable = []
            for im in group:
                if im.camera not in cameras:
                    counts["skipped_no_camera_info"] += 1
                else:
                    usable.append(im)
            ok, T = interpolate_poses(np.array([stamp]), t_odo, p_odo, q_odo, options.max_pose_gap_s)
            if not ok[0]:
                counts["skipped_no_pose"] += len(usable)
                return
            if not any(im.camera in recon for im in usable):
                counts["triggers_not_kept"] += 1
                return
            if options.max_frames is not None and len(frames) >= options.max_frames:
                counts["triggers_not_kept"] += 1
                return
            if last_kept is not None:
                kept = select_keyframes(np.stack([last_kept, T[0]]), options.min_spacing_m,
                                        options.min_rotation_deg)
                if len(kept) < 2:
                    counts["triggers_not_kept"] += 1
                    return
            T_true = None
            if gt is not None:
                okg, Tg = interpolate_poses(np.array([stamp]), *gt, max_gap_s=options.max_pose_gap_s)
                T_true = Tg[0] if okg[0] else None
            key = f"f{len(frames):06d}"
            names: dict[str, str] = {}
            for im in usable:
                try:
                    px = decode_image(im)
                except BadInput:
                    counts["skipped_undecodable"] += 1
                    continue
                cam = cameras[im.camera]
                if px.shape[:2] != (cam.height, cam.width):
                    counts["skipped_undecodable"] += 1
                    continue
                if px.ndim == 3:
                    px = cv2.cvtColor(px, cv2.COLOR_RGB2GRAY)
                rel = f"{im.camera}/{key}.png"
                dst = image_dir / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(dst) as tmp:
                    ok_w, buf = cv2.imencode(".png", px)
                    tmp.write_bytes(buf.tobytes())
                names[im.camera] = rel
            if not any(c in names for c in recon):
                return
            frames.append(Frame(len(frames), key, stamp, T[0], T_true, names))
            last_kept = T[0]

        for _, msg in log.messages(topics=[img_topics[c] for c in wanted]):
            if not isinstance(msg, M.Image):
                continue
            counts["images_read"] += 1
            if group and abs(msg.stamp_ns - group[0].stamp_ns) > options.sync_tolerance_ns:
                flush(group)
                group = []
                if on_progress is not None:
                    on_progress(min(1.0, (msg.stamp_ns - t_first) / duration))
            if not any(g.camera == msg.camera for g in group):
                group.append(msg)
        flush(group)
        counts["frames"] = len(frames)
    return FrameSet(str(log_path), cameras, frames, tuple(c for c in recon if c in cameras), counts, tunnel_spec,
                    asdict(options))


def camera_centres(fs: FrameSet, camera: str, true: bool = False) -> np.ndarray:
    """(N, 3) world positions of ``camera`` in each frame holding its image."""
    return np.array([fs.T_world_from_camera(f, camera, true)[:3, 3] for f in fs.frames if camera in f.images])


_ = invert_T
