"""Measurement on a logged flight: cameras, poses and depth clouds read from the log, for the pure core
:mod:`tunnelreport.gsd.measure` (the paper's Table 6, two methods).

:func:`measure_flight` reads the log (poses, camera_info, /tf_static, depth clouds around the image, the
attachments of a simulated log); :func:`load_flight`, :func:`camera_pose` and :func:`interp_poses` are shared
with the defect pipeline and the Rerun bridge.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

PAPER_D_SENSED_M = 2.52  # Table 6: the Basler image was taken from d_sensed = 2.52 m
PAPER_CAMERA = "right"  # the Basler acA4112-20um looks right (Table 1)
_NS = 1_000_000_000


# =============================================================================================
# Stage


@dataclass
class FlightCameras:
    """What the measurement needs from a log, except the depth clouds (read per image)."""

    cameras: dict[str, Any]  # name -> PinholeCamera (first camera_info)
    stamps: dict[str, np.ndarray]  # name -> (N,) int64 image stamps (camera_info)
    T_base_from_optical: dict[str, np.ndarray]  # name -> (4, 4), incl. "depth"
    est: tuple[np.ndarray, np.ndarray, np.ndarray]  # stamps, positions (N,3), quats (N,4)
    gt: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    metadata: dict[str, str] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    has_depth: bool = False
    depth_max_range_m: float = 6.0
    inspection_near_m: float = 0.0  # the rig's near limit of inspection rays (Rig.inspection_near_m)


@dataclass
class MeasureResult:
    measurement: Any  # gsd.measure.Measurement
    element_name: str | None
    surface: str
    T_map_from_optical_est: np.ndarray
    T_map_from_optical_true: np.ndarray | None = None


def interp_poses(tq: np.ndarray, t: np.ndarray, p: np.ndarray, q: np.ndarray,
                 max_gap_ns: int = _NS // 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at stamps ``tq`` (M,) by linear / slerp interpolation -> positions (M,3), quats (M,4), ok (M,).

    ``ok`` is False outside the sampled range or across gaps longer than ``max_gap_ns``.
    """
    import numpy as np

    tq = np.asarray(tq, np.int64).reshape(-1)
    n = len(t)
    if n == 0:
        return np.full((len(tq), 3), np.nan), np.full((len(tq), 4), np.nan), np.zeros(len(tq), bool)
    i1 = np.clip(np.searchsorted(t, tq, side="left"), 0, n - 1)
    exact = t[i1] == tq
    i0 = np.clip(i1 - 1, 0, n - 1)
    i1 = np.where(exact, i1, i1)
    i0 = np.where(exact, i1, i0)
    t0, t1 = t[i0], t[i1]
    ok = exact | ((t0 <= tq) & (tq <= t1) & (t1 - t0 <= max_gap_ns) & (t1 > t0))
    a = np.where(t1 > t0, (tq - t0) / np.maximum(t1 - t0, 1), 0.0)
    P = p[i0] + a[:, None] * (p[i1] - p[i0])
    q0, q1 = q[i0], q[i1]
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where((dot < 0)[:, None], -q1, q1)
    dot = np.abs(dot)
    th = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(th)
    small = s < 1e-6
    w0 = np.where(small, 1 - a, np.sin((1 - a) * th) / np.where(small, 1, s))
    w1 = np.where(small, a, np.sin(a * th) / np.where(small, 1, s))
    Q = w0[:, None] * q0 + w1[:, None] * q1
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    return P, Q, ok


def T_batch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    import numpy as np

    from tunnelreport.geometry.se3 import quat_xyzw_to_matrix

    T = np.tile(np.eye(4), (len(P), 1, 1))
    for i in range(len(P)):
        T[i, :3, :3] = quat_xyzw_to_matrix(Q[i])
    T[:, :3, 3] = P
    return T


def _tf_chain(transforms: list[Any], rig: Any) -> dict[str, np.ndarray]:
    """base_link -> <cam>_optical_frame for every camera (and "depth") from /tf_static, else the rig."""
    import numpy as np

    from tunnelreport.geometry.se3 import quat_xyzw_to_matrix

    edges = {}
    for tr in transforms:
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix(np.asarray(tr.quat_xyzw, float))
        T[:3, 3] = tr.translation
        edges[tr.child] = (tr.parent, T)

    def resolve(frame: str) -> np.ndarray | None:
        T = np.eye(4)
        seen = 0
        while frame != "base_link":
            if frame not in edges or seen > 16:
                return None
            parent, Tp = edges[frame]
            T = Tp @ T
            frame = parent
            seen += 1
        return T

    out: dict[str, np.ndarray] = {}
    for cam in rig.cameras:
        T = resolve(f"{cam.name}_optical_frame")
        out[cam.name] = T if T is not None else cam.mount.T_base_from_optical()
    T = resolve("depth_optical_frame")
    out["depth"] = T if T is not None else rig.depth.mount.T_base_from_optical()
    for child in edges:
        if child.endswith("_optical_frame") and child.removesuffix("_optical_frame") not in out:
            T = resolve(child)
            if T is not None:
                out[child.removesuffix("_optical_frame")] = T
    return out


def load_flight(flight: Path, poses_file: Path | None = None) -> FlightCameras:
    """Pass 1 over the log: odometry (and ground truth), camera_info, /tf_static, metadata, attachments."""
    import numpy as np

    from tunnelreport.errors import LogError
    from tunnelreport.gsd.measure import PinholeCamera
    from tunnelreport.replay import contract as C
    from tunnelreport.replay.reader import open_log
    from tunnelreport.rig import load_rig

    rig = load_rig("paper")
    with open_log(flight) as log:
        topics = {t.name: t for t in log.topics() if t.count > 0}
        info_topics = [t for t in topics if t.startswith("/cameras/") and t.endswith("/camera_info")]
        if not info_topics:
            raise LogError(f"{flight}: no camera_info topic; present: {', '.join(sorted(topics)) or 'none'}")
        if poses_file is None:
            log.require_topics([C.ODOMETRY])
        md = log.metadata()
        meta = md.get("tunnelreport", {})
        try:
            cfg = json.loads(meta.get("config", "{}"))
        except json.JSONDecodeError:
            cfg = {}
        att = {a.name: log.attachment(a.name) for a in log.attachments()
               if a.name in ("tunnel_spec.json", "ground_truth_defects.json")}
        want = [C.ODOMETRY, C.GROUND_TRUTH_ODOMETRY, C.TF_STATIC, *info_topics]
        est_t, est_p, est_q, gt_t, gt_p, gt_q = [], [], [], [], [], []
        cams: dict[str, Any] = {}
        stamps: dict[str, list[int]] = {}
        tfs: list[Any] = []
        native = {c.name: (c.width_px, c.height_px) for c in rig.cameras}
        for _, msg in log.messages(want):
            tp = msg.topic
            if tp == C.ODOMETRY:
                est_t.append(msg.stamp_ns)
                est_p.append(msg.position)
                est_q.append(msg.quat_xyzw)
            elif tp == C.GROUND_TRUTH_ODOMETRY:
                gt_t.append(msg.stamp_ns)
                gt_p.append(msg.position)
                gt_q.append(msg.quat_xyzw)
            elif tp == C.TF_STATIC:
                tfs.extend(msg.transforms)
            else:
                name = msg.camera
                if name not in cams:
                    nw, nh = native.get(name, (0, 0))
                    # the rig's native width only applies when the logged image is a scaled copy of that
                    # sensor's image (same aspect, not larger); otherwise the logged image is the native one
                    same = nh > 0 and abs(nw / nh - msg.width / msg.height) < 0.01 and nw >= msg.width
                    cams[name] = PinholeCamera(np.asarray(msg.K, float), int(msg.width), int(msg.height),
                                               np.asarray(msg.D, float), nw if same else None)
                stamps.setdefault(name, []).append(int(msg.stamp_ns))

    def arrays(t, p, q):
        t = np.asarray(t, np.int64)
        order = np.argsort(t, kind="stable")
        t = t[order]
        keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
        P = np.asarray(p, float).reshape(-1, 3)[order][keep]
        return t[keep], P, np.asarray(q, float).reshape(-1, 4)[order][keep]

    if poses_file is not None:
        from tunnelreport.replay.engine import read_tum

        est = read_tum(poses_file)
    else:
        est = arrays(est_t, est_p, est_q)
    gt = arrays(gt_t, gt_p, gt_q) if gt_t else None
    return FlightCameras(
        cameras=cams, stamps={k: np.unique(np.asarray(v, np.int64)) for k, v in stamps.items()},
        T_base_from_optical=_tf_chain(tfs, rig), est=est, gt=gt, metadata=meta, config=cfg, attachments=att,
        has_depth=C.DEPTH_POINTS in topics, depth_max_range_m=float(rig.depth.max_range_m),
        inspection_near_m=float(rig.inspection_near_m))


def camera_pose(fc: FlightCameras, camera: str, stamps: np.ndarray, which: str = "est"
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(M, 4, 4) map-from-optical poses at ``stamps`` and the ok mask."""
    import numpy as np

    t, p, q = fc.est if which == "est" else fc.gt  # type: ignore[misc]
    P, Q, ok = interp_poses(stamps, t, p, q)
    T = T_batch(np.where(ok[:, None], P, 0.0), np.where(ok[:, None], Q, [0.0, 0.0, 0.0, 1.0]))
    return T @ fc.T_base_from_optical[camera], ok


def resolve_image(fc: FlightCameras, text: str) -> tuple[str, int]:
    """``CAMERA@STAMP`` -> (camera, exact stamp in the log); BadInput for an unknown camera or stamp."""
    import numpy as np

    from tunnelreport.errors import BadInput
    from tunnelreport.gsd.measure import parse_image_ref

    cam, st = parse_image_ref(text)
    if cam not in fc.cameras:
        raise BadInput(f"--image {text!r}: unknown camera {cam!r}; the log has images from "
                       f"{', '.join(sorted(fc.cameras)) or 'no camera'}")
    s = fc.stamps[cam]
    target = int(round(st * _NS)) if isinstance(st, float) else int(st)
    i = int(np.argmin(np.abs(s - target)))
    tol = _NS // 2000 if isinstance(st, float) else 0  # seconds typed by hand: within 0.5 ms
    if abs(int(s[i]) - target) > tol:
        raise BadInput(f"--image {text!r}: no {cam} image at {target} ns; nearest is {cam}@{int(s[i])} "
                       f"({s[i] / _NS:.3f} s); images span {s[0] / _NS:.3f}-{s[-1] / _NS:.3f} s")
    return cam, int(s[i])


def load_tunnel(fc: FlightCameras, tunnel: str | None) -> Any:
    from tunnelreport.geometry.tunnel import Tunnel

    if tunnel:
        return Tunnel.from_preset(tunnel)
    if "tunnel_spec.json" in fc.attachments:
        from tunnelreport.config import load_dataclass
        from tunnelreport.geometry.tunnel import TunnelSpec

        spec = load_dataclass(TunnelSpec, json.loads(fc.attachments["tunnel_spec.json"]),
                              "attachment tunnel_spec.json")
        return Tunnel(spec)
    return None


def reference_element(fc: FlightCameras, name: str, tunnel: Any) -> tuple[np.ndarray, float]:
    """End points (2, 3) in the map frame and true length of a recorded reference element."""
    import numpy as np

    from tunnelreport.errors import BadInput
    from tunnelreport.sim.defects import DefectSet

    if "ground_truth_defects.json" not in fc.attachments:
        raise BadInput(f"--element {name!r}: the log has no ground_truth_defects.json (not a simulated log); "
                       "give end pixels 'u1,v1 u2,v2'")
    text = fc.attachments["ground_truth_defects.json"]
    ds = DefectSet.from_json(text)  # validates the document
    refs = {r.name: r for r in ds.references}
    if name not in refs:
        raise BadInput(f"--element {name!r}: unknown reference element; the log has "
                       f"{', '.join(sorted(refs)) or 'none'}")
    doc = json.loads(text)
    pm = next((r.get("points_map") for r in doc["references"] if r["name"] == name), None)
    if pm is not None:
        pts = np.asarray(pm, float).reshape(2, 3)
    elif tunnel is not None:
        r = refs[name]
        pts = tunnel.surface_point(np.array([r.a_su[0], r.b_su[0]]), np.array([r.a_su[1], r.b_su[1]]))
    else:
        raise BadInput(f"--element {name!r}: no map points recorded and no tunnel model")
    return pts, refs[name].length_m


def choose_image(fc: FlightCameras, ends_map: np.ndarray, tunnel: Any, camera: str | None = None,
                 target_d_m: float = PAPER_D_SENSED_M, max_range_m: float = 6.0) -> tuple[str, int, float]:
    """The image (camera, stamp) that sees both ends (true pose) with d_sensed closest to ``target_d_m``
    (ties broken towards the element at the image centre).

    Both ends must lie in the image, unoccluded, within ``max_range_m`` (the depth camera's 6 m range:
    farther, the map has no surface and the pixels are too coarse to click).

    The Basler ("right") camera is preferred, as in the paper; other visual cameras only if it never
    sees the whole element. d_sensed here is true (the optical axis cast on the tunnel model with the
    true pose), so the choice does not depend on the drift being measured. Returns the true distance too.
    """
    import numpy as np

    from tunnelreport.errors import BadInput
    from tunnelreport.gsd.measure import ModelSurface, project_ends

    if fc.gt is None:
        raise BadInput("--element NAME without --image needs /ground_truth/odometry (a simulated log)")
    order = [camera] if camera else [PAPER_CAMERA] + sorted(c for c in fc.cameras if c != PAPER_CAMERA)
    model = ModelSurface(tunnel) if tunnel is not None else None
    for cam in order:
        if cam not in fc.cameras or cam == "thermal":
            continue
        pin = fc.cameras[cam]
        st = fc.stamps[cam]
        T, ok = camera_pose(fc, cam, st, "gt")
        best: tuple[float, int, float] | None = None
        margin = 0.01 * pin.width_px
        for i in np.flatnonzero(ok):
            uv, vis, depth = project_ends(ends_map, pin, T[i], margin)
            if not vis or depth.max() > max_range_m:
                continue
            o = T[i][:3, 3]
            if model is not None:
                rays = ends_map - o
                rng = np.linalg.norm(rays, axis=1)
                h = model.cast(np.broadcast_to(o, (2, 3)), rays / rng[:, None])
                if not np.all(np.abs(h.t - rng) < 0.05):
                    continue  # occluded
                d = float(model.cast(o[None], T[i][:3, 2][None]).t[0])
            else:
                d = float(depth.mean())
            if not math.isfinite(d):
                continue
            # closest to the target distance; between images within a few cm, the element nearer the
            # image centre (as an inspector frames it): 2 cm per half image width of offset
            off = np.abs(uv.mean(axis=0) - [pin.K[0, 2], pin.K[1, 2]]) / [pin.width_px / 2, pin.height_px / 2]
            score = abs(d - target_d_m) + 0.02 * float(np.hypot(*off))
            if best is None or score < best[0]:
                best = (score, int(st[i]), d)
        if best is not None:
            return cam, best[1], best[2]
    raise BadInput(f"no logged image sees the whole element within {max_range_m:g} m (true pose); "
                   "pass --image CAMERA@STAMP")


def build_surface(fc: FlightCameras, flight: Path, stamp_ns: int, window_s: float, voxel_size_m: float | None = None,
                  which: str = "est") -> Any:
    """Mapped surface from the depth clouds within ``window_s`` of ``stamp_ns``, placed with the poses."""
    import numpy as np

    from tunnelreport.errors import LogError
    from tunnelreport.gsd.measure import MappedSurface
    from tunnelreport.mapping.voxel_map import MapParams, VoxelMap, integrate_cloud
    from tunnelreport.replay import contract as C
    from tunnelreport.replay.reader import open_log

    vs = float(voxel_size_m or fc.config.get("voxel_size_m", 0.2))
    vmap = VoxelMap(MapParams(voxel_size_m=vs))
    w = int(window_s * _NS)
    lo, hi = stamp_ns - w, stamp_ns + w
    t, p, q = fc.est if which == "est" else fc.gt  # type: ignore[misc]
    T_bd = fc.T_base_from_optical["depth"]
    chunks = []
    with open_log(flight) as log:
        for _, msg in log.messages([C.DEPTH_POINTS], start_ns=lo - _NS, end_ns=hi + _NS):
            if not lo <= msg.stamp_ns <= hi or len(msg.points) == 0:
                continue
            P, Q, ok = interp_poses(np.array([msg.stamp_ns]), t, p, q)
            if not ok[0]:
                continue
            T = T_batch(P, Q)[0] @ T_bd
            pts = np.asarray(msg.points, float) @ T[:3, :3].T + T[:3, 3]
            integrate_cloud(vmap, pts, T[:3, 3], fc.depth_max_range_m)
            chunks.append(pts)
    if not chunks:
        raise LogError(f"{flight}: no depth cloud with a pose within {window_s:g} s of {stamp_ns} ns; "
                       "use --surface model")
    return MappedSurface(vmap, np.vstack(chunks))


def measure_flight(flight: str | Path, image: str | None = None, element: str = "", reference_m: float | None = None,
                   poses_file: str | Path | None = None, surface: str = "auto", tunnel: str | None = None,
                   window_s: float = 10.0, fc: FlightCameras | None = None) -> MeasureResult:
    """Measure one element in one image of a flight log (see the ``measure`` command)."""
    import numpy as np

    from tunnelreport.errors import BadInput
    from tunnelreport.gsd.measure import ModelSurface, measure_element, parse_element, project_ends

    flight = Path(flight)
    if surface not in ("auto", "map", "model"):
        raise BadInput(f"--surface must be auto, map or model, got {surface!r}")
    fc = fc or load_flight(flight, Path(poses_file) if poses_file else None)
    is_name = bool(element) and "," not in element
    uv = None if is_name else parse_element(element)
    tmodel = load_tunnel(fc, tunnel) if (is_name or surface in ("auto", "model")) else None
    name = element if is_name else None
    ends_map = None
    ref = reference_m
    if is_name:
        ends_map, true_len = reference_element(fc, element, tmodel)
        ref = true_len if ref is None else ref
    if image is None:
        if not is_name:
            raise BadInput("--image CAMERA@STAMP is required with end pixels")
        cam, stamp, _ = choose_image(fc, ends_map, tmodel)
    else:
        cam, stamp = resolve_image(fc, image)
    T_est, ok = camera_pose(fc, cam, np.array([stamp]), "est")
    if not ok[0]:
        raise BadInput(f"no pose at {cam}@{stamp} (poses cover {fc.est[0][0] / _NS:.3f}-"
                       f"{fc.est[0][-1] / _NS:.3f} s)" if len(fc.est[0]) else "no poses")
    T_true = None
    if fc.gt is not None:
        Tt, okt = camera_pose(fc, cam, np.array([stamp]), "gt")
        T_true = Tt[0] if okt[0] else None
    pin = fc.cameras[cam]
    if is_name:
        Tp = T_true if T_true is not None else T_est[0]
        uv, vis, _ = project_ends(ends_map, pin, Tp)
        if not vis:
            raise BadInput(f"reference element {element!r} is not wholly in {cam}@{stamp}")
    kind = surface
    if kind == "auto":
        kind = "map" if fc.has_depth else "model"
    if kind == "map":
        if not fc.has_depth:
            raise BadInput(f"{flight}: --surface map needs depth clouds; use --surface model")
        surf = build_surface(fc, flight, stamp, window_s)
    else:
        tm = tmodel if tmodel is not None else load_tunnel(fc, tunnel)
        if tm is None:
            raise BadInput(f"{flight}: --surface model needs --tunnel (the log has no tunnel_spec.json)")
        surf = ModelSurface(tm)
    m = measure_element(uv, pin, T_est[0], surf, reference_m=ref, camera_name=cam, stamp_ns=stamp)
    return MeasureResult(m, name, kind, T_est[0], T_true)
