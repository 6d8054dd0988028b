"""Small synthetic flights for tests and benchmarks: a textured tunnel, known poses, a drifting estimate.

Independent of the simulator's renderer (``tunnelreport/sim/render.py``) so photogrammetry tests
stay small and fast: pixel rays are cast on the parametric tunnel's mesh (:meth:`Tunnel.cast`),
the hit's surface coordinates (s, u) index a multi-octave value-noise albedo (seeded), lit by a
light at the camera (Lambert). Optional dark round *marks* at known (s, u) let tests check where
things land. The log follows the topic contract: JPEG mono8 images, camera_info, ``/tf_static``
mounts, ``/odometry`` (drifting estimate, ``odom``), ``/ground_truth/odometry`` (``map``) and the
``tunnel_spec.json`` attachment.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tunnelreport.geometry.se3 import R_LINK_FROM_OPTICAL, make_T, matrix_to_quat_xyzw, rpy_to_matrix
from tunnelreport.geometry.tunnel import SegmentSpec, Tunnel, TunnelSpec
from tunnelreport.rig import CameraSpec, Mount


def straight_tunnel_spec(length_m: float = 20.0, width_m: float = 6.0, height_m: float = 6.0) -> TunnelSpec:
    """A straight horseshoe tunnel (convex from inside: no self-occlusion of the lining)."""
    from tunnelreport.geometry.tunnel import MeshSpec, ProfileSpec

    return TunnelSpec(name="synthetic", centreline=(SegmentSpec("straight", length_m),),
                      profile=ProfileSpec("horseshoe", width_m, height_m), mesh=MeshSpec(0.5, 0.05))


def ids_camera(name: str, xyz_m: tuple[float, float, float], rpy_deg: tuple[float, float, float]) -> CameraSpec:
    """An IDS UI-3251LE (paper's Table 1) at a given mount."""
    return CameraSpec(name, "IDS UI-3251LE-M-GL", 7.2, 5.4, 1600, 1200, 4.0, Mount(xyz_m, rpy_deg))


def test_rig() -> tuple[CameraSpec, ...]:
    """Two overlapping cameras 25 cm apart looking at the left wall (cross-camera matches fix scale)."""
    return (ids_camera("left", (0.0, 0.25, 0.05), (0.0, -10.0, 90.0)),
            ids_camera("upleft", (0.0, 0.05, 0.25), (0.0, -45.0, 90.0)))


@dataclass(frozen=True)
class Mark:
    """A dark round mark on the lining at chainage s_m, ring coordinate u_m, radius radius_m."""

    s_m: float
    u_m: float
    radius_m: float = 0.05


class Texture:
    """Value-noise albedo on (s, u): octaves of bilinear random grids (cell sizes in metres)."""

    def __init__(self, s_range: tuple[float, float], perimeter: float, seed: int = 0,
                 cells_m: tuple[float, ...] = (0.6, 0.15, 0.04), weights: tuple[float, ...] = (0.35, 0.35, 0.3)):
        rng = np.random.default_rng(seed)
        self.s0 = s_range[0]
        self.octaves = []
        for c, w in zip(cells_m, weights, strict=True):
            ns = int(math.ceil((s_range[1] - s_range[0]) / c)) + 2
            nu = int(math.ceil(perimeter / c)) + 2
            self.octaves.append((c, w, rng.uniform(0.0, 1.0, size=(ns, nu))))

    def __call__(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = np.zeros(np.shape(s))
        for c, w, g in self.octaves:
            x = np.clip((s - self.s0) / c, 0, g.shape[0] - 1.001)
            y = np.clip(u / c, 0, g.shape[1] - 1.001)
            i, j = np.floor(x).astype(int), np.floor(y).astype(int)
            a, b = x - i, y - j
            v = (g[i, j] * (1 - a) * (1 - b) + g[i + 1, j] * a * (1 - b) + g[i, j + 1] * (1 - a) * b
                 + g[i + 1, j + 1] * a * b)
            out += w * v
        return out


def render(tunnel: Tunnel, texture: Texture, camera: CameraSpec, T_world_from_optical: np.ndarray, scale: float,
           marks: tuple[Mark, ...] = (), supersample: int = 1, rng: np.random.Generator | None = None) -> np.ndarray:
    """A mono8 image (H, W) of the textured tunnel seen from ``T_world_from_optical`` (4x4)."""
    w, h = camera.scaled_size(scale)
    K = camera.K(scale)
    ss = supersample
    xs = (np.arange(w * ss) + 0.5) / ss - 0.5
    ys = (np.arange(h * ss) + 0.5) / ss - 0.5
    X, Y = np.meshgrid(xs, ys)
    d_cam = np.stack([(X - K[0, 2]) / K[0, 0], (Y - K[1, 2]) / K[1, 1], np.ones_like(X)], -1).reshape(-1, 3)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    R, t = T_world_from_optical[:3, :3], T_world_from_optical[:3, 3]
    d = d_cam @ R.T
    hits = tunnel.cast(np.broadcast_to(t, d.shape), d)
    ok = hits.hit & np.isfinite(hits.s)
    val = np.zeros(len(d))
    s, u = hits.s[ok], hits.u[ok]
    alb = texture(s, u)
    for mk in marks:
        inside = (s - mk.s_m) ** 2 + (u - mk.u_m) ** 2 <= mk.radius_m ** 2
        alb = np.where(inside, 0.03, alb)
    cosi = np.abs(np.einsum("ij,ij->i", hits.normal[ok], d[ok]))
    val[ok] = alb * (0.55 + 0.45 * cosi)
    img = val.reshape(h, ss, w, ss).mean(axis=(1, 3)) * 235.0 + 10.0
    if rng is not None:
        img = img + rng.normal(0.0, 1.0, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class SyntheticFlight:
    """A straight flight along the tunnel at a lateral offset, with attitude jitter and odometry drift.

    Drift (estimate = odom frame): position increments scaled by ``drift_scale`` and rotated by a yaw
    error growing ``drift_yaw_deg_per_m`` per metre travelled (both start at zero at take-off).
    """

    start_s_m: float = 3.0
    speed_m_s: float = 0.5
    duration_s: float = 4.0
    trigger_hz: float = 2.0
    lateral_m: float = 0.5  # to the left of the centreline
    height_m: float = 2.0
    jitter_deg: float = 3.0
    drift_scale: float = 1.03
    drift_yaw_deg_per_m: float = 0.5
    odometry_hz: float = 100.0
    scale: float = 0.2
    seed: int = 0
    marks: tuple[Mark, ...] = field(default_factory=tuple)

    def true_pose(self, t: np.ndarray, tunnel: Tunnel) -> np.ndarray:
        """(N, 4, 4) T_map_from_base at times t (s)."""
        t = np.atleast_1d(np.asarray(t, float))
        s = self.start_s_m + self.speed_m_s * t
        c, tan, n = tunnel.centreline.frame(s)
        p = c + self.lateral_m * n + np.array([0, 0, 1.0]) * (self.height_m + 0.1 * np.sin(0.9 * t))[:, None]
        j = math.radians(self.jitter_deg)
        heading = np.arctan2(tan[:, 1], tan[:, 0])
        T = np.empty((len(t), 4, 4))
        for k in range(len(t)):
            R = rpy_to_matrix(j * 0.5 * math.sin(1.3 * t[k]), j * 0.5 * math.sin(0.7 * t[k] + 1.0),
                              heading[k] + j * math.sin(0.5 * t[k] + 2.0))
            T[k] = make_T(R, p[k])
        return T

    def estimate(self, T_true: np.ndarray) -> np.ndarray:
        """The drifting odometry estimate of a dense true trajectory (N, 4, 4)."""
        p = T_true[:, :3, 3]
        dp = np.diff(p, axis=0, prepend=p[:1])
        dist = np.cumsum(np.linalg.norm(dp, axis=1))
        yaw = np.radians(self.drift_yaw_deg_per_m) * dist
        c, s = np.cos(yaw), np.sin(yaw)
        dpr = np.stack([c * dp[:, 0] - s * dp[:, 1], s * dp[:, 0] + c * dp[:, 1], dp[:, 2]], -1) * self.drift_scale
        est = T_true.copy()
        est[:, :3, 3] = p[0] + np.cumsum(dpr, axis=0)
        Rz = np.zeros((len(yaw), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        est[:, :3, :3] = Rz @ T_true[:, :3, :3]
        return est


def write_flight(path: str | Path, flight: SyntheticFlight, cameras: tuple[CameraSpec, ...] | None = None,
                 spec: TunnelSpec | None = None, corrupt: frozenset[tuple[int, str]] = frozenset(),
                 no_camera_info: frozenset[str] = frozenset(), odometry_from_s: float = 0.0,
                 depth_hz: float = 0.0, depth_mount: Mount | None = None) -> dict:
    """Render ``flight`` and write it as an MCAP flight log. Returns {"tunnel": Tunnel, "T_true": ...}.

    depth_hz : > 0 also writes ``/depth/points`` at this rate: the paper rig's depth camera (FOV, range) cast
        on the tunnel from the true pose, a 32 x 24 grid, exact ranges; mounted at ``depth_mount`` (default:
        the rig's, looking ahead), written to /tf_static as ``depth_optical_frame``.

    corrupt : (trigger index, camera) pairs whose image bytes are replaced by garbage.
    no_camera_info : cameras written without camera_info.
    odometry_from_s : odometry starts this late, so earlier triggers have no pose.
    """
    from tunnelreport import messages as M
    from tunnelreport.config import to_dict
    from tunnelreport.replay.writer import FlightLogWriter

    spec = spec or straight_tunnel_spec()
    cams = cameras or test_rig()
    tunnel = Tunnel(spec)
    tex = Texture((-2.0, tunnel.length + 2.0), tunnel.profile.perimeter, seed=flight.seed)
    rng = np.random.default_rng(flight.seed)
    t_odo = np.arange(0.0, flight.duration_s + 1e-9, 1.0 / flight.odometry_hz)
    T_true_dense = flight.true_pose(t_odo, tunnel)
    T_est_dense = flight.estimate(T_true_dense)
    t_trig = np.arange(0.0, flight.duration_s + 1e-9, 1.0 / flight.trigger_hz)
    T_trig = flight.true_pose(t_trig, tunnel)
    ns = 1_000_000_000
    base_ns = ns  # stamps start at 1 s
    q_opt = matrix_to_quat_xyzw(R_LINK_FROM_OPTICAL)
    tfs = []
    for c in cams:
        tfs.append(M.Transform(0, "base_link", f"{c.name}_link", np.array(c.mount.xyz_m),
                               matrix_to_quat_xyzw(c.mount.R_base_from_link())))
        tfs.append(M.Transform(0, f"{c.name}_link", f"{c.name}_optical_frame", np.zeros(3), q_opt))
    if depth_hz > 0:
        from tunnelreport.rig import load_rig

        dm = depth_mount or load_rig().depth.mount
        tfs.append(M.Transform(0, "base_link", "depth_link", np.array(dm.xyz_m),
                               matrix_to_quat_xyzw(dm.R_base_from_link())))
        tfs.append(M.Transform(0, "depth_link", "depth_optical_frame", np.zeros(3), q_opt))
    with FlightLogWriter(Path(path), {"source": "synthetic"}) as w:
        w.add_attachment("tunnel_spec.json", json.dumps(to_dict(spec)).encode(), "application/json")
        w.write(M.TFMessage(tuple(tfs), static=True, topic="/tf_static"), log_time_ns=0)
        # odometry in 0.5 s windows (the writer and reader reorder within about a second)
        for w0 in np.arange(0.0, flight.duration_s + 1e-9, 0.5):
            keep = (t_odo >= max(odometry_from_s, w0)) & (t_odo < w0 + 0.5 - 1e-9)
            if not keep.any():
                continue
            st = base_ns + np.round(t_odo[keep] * ns).astype(np.int64)
            zeros = np.zeros((int(keep.sum()), 3))
            w.write_odometry_batch("/odometry", st, T_est_dense[keep, :3, 3],
                                   matrix_to_quat_xyzw(T_est_dense[keep, :3, :3]), zeros, zeros, "odom", "base_link")
            w.write_odometry_batch("/ground_truth/odometry", st, T_true_dense[keep, :3, 3],
                                   matrix_to_quat_xyzw(T_true_dense[keep, :3, :3]), zeros, zeros, "map", "base_link")
        if depth_hz > 0:
            _write_depth(w, flight, tunnel, depth_hz, base_ns, dm)
        for k, t in enumerate(t_trig):
            stamp = base_ns + int(round(t * ns))
            for c in cams:
                T_opt = T_trig[k] @ c.mount.T_base_from_optical()
                img = render(tunnel, tex, c, T_opt, flight.scale, flight.marks, rng=rng)
                msg = M.Image(stamp, c.name, "mono8", pixels=img, frame_id=f"{c.name}_optical_frame")
                if (k, c.name) in corrupt:
                    msg = M.Image(stamp, c.name, "mono8", data=b"\xff\xd8\xff\xe0garbage", format="jpeg",
                                  frame_id=f"{c.name}_optical_frame")
                w.write(msg, log_time_ns=stamp)
                if c.name not in no_camera_info:
                    wpx, hpx = c.scaled_size(flight.scale)
                    w.write(M.CameraInfo(stamp, c.name, wpx, hpx, c.K(flight.scale),
                                         frame_id=f"{c.name}_optical_frame",
                                         topic=f"/cameras/{c.name}/camera_info"), log_time_ns=stamp)
    return {"tunnel": tunnel, "T_true": T_trig, "t_trig": t_trig}


def _write_depth(w, flight: SyntheticFlight, tunnel: Tunnel, rate_hz: float, base_ns: int, mount: Mount) -> None:
    from tunnelreport import messages as M
    from tunnelreport.mapping.voxel_map import fov_ray_grid
    from tunnelreport.rig import load_rig

    dep = load_rig().depth
    rays = fov_ray_grid(dep.hfov_deg, dep.vfov_deg, 32, 24)
    T_bo = mount.T_base_from_optical()
    t_d = np.arange(0.0, flight.duration_s + 1e-9, 1.0 / rate_hz)
    for t, T in zip(t_d, flight.true_pose(t_d, tunnel), strict=True):
        T_wo = T @ T_bo
        hits = tunnel.cast(np.broadcast_to(T_wo[:3, 3], rays.shape), rays @ T_wo[:3, :3].T)
        ok = hits.hit & (hits.t <= dep.max_range_m)
        pts = (rays[ok] * hits.t[ok, None]).astype(np.float32)
        stamp = base_ns + int(round(t * 1e9))
        w.write(M.PointCloud(stamp, pts), log_time_ns=stamp)
