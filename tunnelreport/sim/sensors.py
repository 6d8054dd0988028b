"""Mapping and localisation sensors: depth camera, downward rangefinder, drifting odometry.

- Depth camera (Orbbec Astra class, structured light): pixel rays cast on the tunnel mesh; depth
  noise sigma_z = a * z^2 along the optical axis (Khoshelham & Elberink 2012, "Accuracy and
  resolution of Kinect depth data", Sensors 12:1437 — a in 1.4e-3..2.85e-3 /m for that class);
  pixels without a return inside [min, max] range give no point (PointCloud2 ``is_dense``).
- Rangefinder (TeraRanger Evo 15 m): one ray along the link's x axis; +inf when no return (REP 117).
- Odometry (RealSense T265 class): the estimate integrates the true motion with a scale error,
  a yaw random walk, a position random walk and a z bias, all per metre travelled — the T265's
  published drift is of the order of 1 % of the distance travelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tunnelreport.rig import DepthSpec, RangefinderSpec

# ----------------------------------------------------------------------------------------------
# Depth camera and rangefinder
# ----------------------------------------------------------------------------------------------


def pixel_rays_optical(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit ray directions (H*W, 3) in the optical frame for pixel centres (row-major)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u.ravel() - K[0, 2]) / K[0, 0]
    y = (v.ravel() - K[1, 2]) / K[1, 1]
    d = np.column_stack([x, y, np.ones_like(x)])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


class DepthCamera:
    """Renders depth clouds (points in the optical frame, float32) from the tunnel mesh."""

    def __init__(self, spec: DepthSpec, width: int | None = None, height: int | None = None):
        self.spec = spec
        self.width = width or spec.width_px
        self.height = height or spec.height_px
        fx = self.width / 2 / math.tan(math.radians(spec.hfov_deg) / 2)
        fy = self.height / 2 / math.tan(math.radians(spec.vfov_deg) / 2)
        self.K = np.array([[fx, 0, self.width / 2 - 0.5], [0, fy, self.height / 2 - 0.5], [0, 0, 1.0]])
        self.rays_optical = pixel_rays_optical(self.K, self.width, self.height)
        self.T_base_from_optical = spec.mount.T_base_from_optical()
        self._rays_z = np.ascontiguousarray(self.rays_optical[:, 2])
        self._rays_unit_z = self.rays_optical / self.rays_optical[:, 2:3]  # pixel rays scaled to z = 1
        # No return: a point at the far clip along the pixel's ray (what a Gazebo depth camera publishes),
        # beyond max_range, so the map clears free space up to max_range along it (Voxblox allow_clear);
        # without these the open tunnel ahead is never observed free and tree planners cannot enter it.
        self._far_pts = (self._rays_unit_z * spec.far_clip_m).astype(np.float32)
        # the farthest hit along a pixel ray that is still within max_range in depth (z), with a margin:
        # a ray cast against the mesh near the camera only (Tunnel.cast_distance max_dist)
        self._cast_max_m = spec.max_range_m / float(self._rays_z.min()) + 0.05

    def capture(self, tunnel, T_map_from_base: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One depth frame: (N, 3) float32 points in the optical frame (only valid returns)."""
        T = T_map_from_base @ self.T_base_from_optical
        dirs = self.rays_optical @ T[:3, :3].T
        nth = 1 if len(dirs) <= 20000 else 0
        t = tunnel.cast_distance(T[:3, 3][None], dirs, nthreads=nth, max_dist=self._cast_max_m)
        z = t * self._rays_z  # depth along the optical axis
        ok = np.isfinite(z) & (z >= self.spec.min_range_m) & (z <= self.spec.max_range_m)
        far = ~ok & ~(z < self.spec.min_range_m)  # no return within range (open tunnel ahead, out of range)
        zr = z[ok]
        z_noisy = zr + rng.standard_normal(zr.size) * self.spec.noise_a_per_m * zr * zr
        n_ok = zr.size
        far_pts = self._far_pts[far]
        out = np.empty((n_ok + len(far_pts), 3), np.float32)
        np.multiply(self._rays_unit_z[ok], z_noisy[:, None], out=out[:n_ok], casting="same_kind")
        out[n_ok:] = far_pts
        return out


class Rangefinder:
    def __init__(self, spec: RangefinderSpec):
        self.spec = spec
        self.T_base_from_link = np.eye(4)
        self.T_base_from_link[:3, :3] = spec.mount.R_base_from_link()
        self.T_base_from_link[:3, 3] = spec.mount.xyz_m

    def measure_many(self, tunnel, T_map_from_base: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranges (N,) for a batch of body poses (N,4,4); +inf for no return, -inf too close."""
        T = T_map_from_base @ self.T_base_from_link
        o = T[:, :3, 3]
        d = T[:, :3, 0]
        t = tunnel.cast_distance(o, d, nthreads=1).astype(np.float64)
        r = t + rng.standard_normal(t.size) * self.spec.noise_sigma_m
        r = np.where(t > self.spec.max_range_m, np.inf, r)
        r = np.where(t < self.spec.min_range_m, -np.inf, r)
        return r


# ----------------------------------------------------------------------------------------------
# Odometry drift
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OdometryDrift:
    """Visual-inertial odometry drift per metre travelled (T265 class: ~1 % of distance).

    scale_sigma: 1-sigma of the per-flight scale error (dimensionless).
    position_rw_m_per_sqrt_m: position random walk, m per sqrt(m travelled), per axis.
    yaw_rw_rad_per_sqrt_m: yaw random walk, rad per sqrt(m travelled).
    z_bias_sigma_m_per_m: 1-sigma of the per-flight vertical bias rate, m per m travelled.
    """

    scale_sigma: float = 0.004
    position_rw_m_per_sqrt_m: float = 0.02
    yaw_rw_rad_per_sqrt_m: float = 0.0015
    z_bias_sigma_m_per_m: float = 0.004
    attitude_noise_rad: float = 0.002  # white noise on the logged roll/pitch/yaw (VIO output jitter)
    rate_noise_rad_s: float = 0.005  # white noise on the logged body rates (BMI055-class gyro, T265)
    velocity_noise_m_s: float = 0.01  # white noise on the logged velocity
    enabled: bool = True


class DriftingOdometry:
    """Turns true poses into drifting estimates; vectorised over batches of consecutive samples.

    The estimate starts equal to the truth (odom == map at take-off). Increments of the true
    position are rotated by the accumulated yaw error, scaled, and perturbed per metre travelled.
    """

    def __init__(self, params: OdometryDrift, rng: np.random.Generator):
        self.p = params
        self.rng = rng
        self.scale = 1.0 + rng.standard_normal() * params.scale_sigma if params.enabled else 1.0
        self.z_rate = rng.standard_normal() * params.z_bias_sigma_m_per_m if params.enabled else 0.0
        self._last_true: np.ndarray | None = None
        self._est = np.zeros(3)
        self._dyaw = 0.0
        self._normals: np.ndarray | None = None
        self._k = 0

    @property
    def yaw_error(self) -> float:
        return self._dyaw

    def update(self, p_true: np.ndarray, yaw_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Estimated positions (N,3) and yaws (N,) for consecutive true samples (N,3), (N,)."""
        from tunnelreport.sim.kernels import drift_update_kernel

        p_true = np.ascontiguousarray(np.atleast_2d(p_true), dtype=np.float64)
        n = len(p_true)
        if self._last_true is None:
            self._last_true = p_true[0].copy()
            self._est = p_true[0].copy()
        if not self.p.enabled:
            est = self._est + np.cumsum(p_true - np.vstack([self._last_true, p_true[:-1]]), axis=0)
            self._est, self._last_true = est[-1].copy(), p_true[-1].copy()
            return est, np.asarray(yaw_true, float).copy()
        # normal draws come from a pre-drawn block (one RNG call per 4096 samples, same stream)
        if self._normals is None or self._k + n > len(self._normals):
            self._normals = self.rng.standard_normal((max(4096, n), 4))
            self._k = 0
        normals = self._normals[self._k: self._k + n]
        self._k += n
        est = np.empty((n, 3))
        dyaws = np.empty(n)
        self._dyaw = float(drift_update_kernel(self._last_true, self._est, self._dyaw, p_true, normals, self.scale,
                                               self.z_rate, self.p.position_rw_m_per_sqrt_m,
                                               self.p.yaw_rw_rad_per_sqrt_m, est, dyaws))
        return est, np.asarray(yaw_true, float) + dyaws
