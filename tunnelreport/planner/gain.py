"""Inspection-camera ray bundles and the paper's gain (Eq. 4-6) on the onboard voxel map.

Each camera's field of view is discretised into a grid of rays (``rays_x`` x ``rays_y``, pixel-centre
spacing over the FOV) in its optical frame, moved into ``base_link`` through the mount. A viewpoint
is a base_link position and yaw (roll and pitch ~ 0 in hover). The gain of a viewpoint is the number
of occupied, non-floor voxels first hit by a ray within d_sensed and not sensed before (Eq. 5-6);
the gain of a trajectory sums it over N points along it (Eq. 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tunnelreport.rig import CameraSpec


@dataclass(frozen=True)
class RayBundle:
    """All inspection rays of a rig in base_link: origins (R,3), unit dirs (R,3), camera index (R,), and
    the near limit (m) within which they count no hit (``Rig.inspection_near_m``)."""

    origins_base: np.ndarray
    dirs_base: np.ndarray
    camera_idx: np.ndarray
    names: tuple[str, ...]
    near_m: float = 0.0


def camera_rays_optical(cam: CameraSpec, nx: int, ny: int) -> np.ndarray:
    """(nx*ny, 3) unit rays over the camera's FOV in its optical frame (pixel-centre grid)."""
    K = cam.K(1.0)
    u = (np.arange(nx) + 0.5) / nx * cam.width_px - 0.5
    v = (np.arange(ny) + 0.5) / ny * cam.height_px - 0.5
    uu, vv = np.meshgrid(u, v)
    d = np.column_stack([(uu.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1], np.ones(uu.size)])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def make_bundle(cameras: tuple[CameraSpec, ...], rays_x: int = 16, rays_y: int = 12,
                near_m: float = 0.0) -> RayBundle:
    origins, dirs, idx = [], [], []
    for i, cam in enumerate(cameras):
        T = cam.mount.T_base_from_optical()
        d = camera_rays_optical(cam, rays_x, rays_y) @ T[:3, :3].T
        dirs.append(d)
        origins.append(np.broadcast_to(T[:3, 3], d.shape))
        idx.append(np.full(len(d), i, dtype=np.int64))
    return RayBundle(np.ascontiguousarray(np.vstack(origins)), np.ascontiguousarray(np.vstack(dirs)),
                     np.concatenate(idx), tuple(c.name for c in cameras), float(near_m))


# Marking rays per voxel footprint: spacing on a facing surface at d_sensed of voxel / 1.5, so that every
# voxel of a camera's footprint is hit (the camera senses every pixel; a sparser grid leaves gaps whose
# voxels stay "unsensed" and keep a visited viewpoint's gain positive, and tree planners then revisit).
COVERAGE_OVERSAMPLE = 1.5


def coverage_rays(cameras: tuple[CameraSpec, ...], d_sensed: float, voxel_size_m: float,
                  rays_x: int = 0, rays_y: int = 0) -> tuple[int, int]:
    """Rays per camera (x, y) for marking captures: ``rays_x``/``rays_y`` if given (> 0), else dense enough
    that neighbouring rays land at most ``voxel / COVERAGE_OVERSAMPLE`` apart on a wall facing the camera
    at ``d_sensed`` (the farthest distance that counts), for the widest camera of ``cameras``."""
    if rays_x > 0 and rays_y > 0:
        return int(rays_x), int(rays_y)
    nx = ny = 4
    for cam in cameras:
        K = cam.K(1.0)
        span_x = d_sensed * cam.width_px / K[0, 0]  # footprint width at d_sensed (m)
        span_y = d_sensed * cam.height_px / K[1, 1]
        nx = max(nx, math.ceil(COVERAGE_OVERSAMPLE * span_x / voxel_size_m))
        ny = max(ny, math.ceil(COVERAGE_OVERSAMPLE * span_y / voxel_size_m))
    return nx, ny


class InspectionGain:
    """Eq. 4-6 on a VoxelMap: ``viewpoint(p, yaw)`` and ``trajectory(a, b, yaw, n_points)``."""

    def __init__(self, bundle: RayBundle, d_sensed: float, p_sensed: float = 1.0, sensed_near_m: float = 0.0):
        self.bundle = bundle
        self.sensed_near_m = sensed_near_m
        self.d_sensed = d_sensed
        self.p_sensed = p_sensed
        self.evaluations = 0
        self._fast: dict[float, object] = {}  # voxel size -> mapping.YawedGain
        self._marks = None  # mapping.PosedMarks, made on the first mark

    def viewpoint(self, vmap, p: np.ndarray, yaw: float) -> float:
        """Eq. 5-6 at base_link ``p`` with ``yaw`` (level): rays to d_sensed + one voxel, count only."""
        fast = self._fast.get(vmap.voxel_size_m)
        if fast is None:  # (the import only here: this is the planner's hot path)
            from tunnelreport.mapping.voxel_map import YawedGain, near_steps

            fast = self._fast[vmap.voxel_size_m] = YawedGain(
                self.bundle.origins_base, self.bundle.dirs_base, self.bundle.camera_idx,
                self.d_sensed + vmap.voxel_size_m, self.d_sensed,
                near_steps(vmap, self.sensed_near_m), self.bundle.near_m)
        self.evaluations += 1
        return self.p_sensed * float(fast(vmap, p, yaw))

    def trajectory(self, vmap, a: np.ndarray, b: np.ndarray, yaw: float, n_points: int = 2) -> float:
        """Sum of viewpoint gains at ``n_points`` equally spaced points after ``a`` up to ``b`` (Eq. 4)."""
        g = 0.0
        for k in range(1, n_points + 1):
            g += self.viewpoint(vmap, a + (b - a) * (k / n_points), yaw)
        return g

    @property
    def marks(self):
        """The ``mapping.PosedMarks`` that :meth:`mark` records captures with (rays of ``max(4, d_sensed +
        0.5)`` m); after a mark it holds that capture's rays and first hits (the replay's coverage table)."""
        if self._marks is None:
            from tunnelreport.mapping.voxel_map import PosedMarks

            b = self.bundle
            self._marks = PosedMarks(b.origins_base, b.dirs_base, b.camera_idx, max(4.0, self.d_sensed + 0.5),
                                     self.d_sensed, b.near_m)
        return self._marks

    def mark(self, vmap, T_map_from_base: np.ndarray) -> int:
        """Record an actual inspection capture (all cameras) on the map; returns newly sensed voxels."""
        return self.marks(vmap, T_map_from_base)
