"""Inspection coverage of a tunnel model: per surface cell, the best sensing distance and GSD.

The lining is divided into cells of ``cell_m`` x ``cell_m`` in surface coordinates (chainage s, ring
coordinate u; see geometry/tunnel.py). For every capture, a grid of pixel rays of each camera is
cast on the model; each hit updates its cell: minimum distance, the incidence angle and GSD
(Equation 1, fronto-parallel and corrected by 1/cos(incidence)) at that minimum, the camera that
achieved it, the capture index, and the number of views. This is the ground-truth counterpart of
the onboard map's "inspected" voxels: exact in simulation (true poses, true surface), and the model
used for real flights without a depth topic (``replay --tunnel``).

Conventions for the paper's figures:
- "sensed" = a cell seen from a distance <= d_sensed by a visual camera;
- "wall" excludes floor and ceiling (Region.WALL); "half tunnel" is the right half of the lining
  (u <= u_crown), the paper's one side when the tunnel is sliced along its axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tunnelreport.geometry.tunnel import Region, Tunnel
from tunnelreport.gsd.equation import gsd_mm
from tunnelreport.gsd.kernels import merge_hits
from tunnelreport.rig import CameraSpec


@dataclass
class SurfaceCoverage:
    """Per-cell coverage arrays over an (n_s, n_u) grid of the lining."""

    cell_m: float
    s_edges: np.ndarray
    u_edges: np.ndarray
    region: np.ndarray  # (n_u,) Region of each ring cell
    min_dist_m: np.ndarray  # (n_s, n_u), inf where never seen
    incidence_rad: np.ndarray
    gsd_mm: np.ndarray  # fronto-parallel GSD at the best view
    gsd_oblique_mm: np.ndarray  # along-slope GSD at the best view
    best_camera: np.ndarray  # (n_s, n_u) int, -1 where never seen
    best_capture: np.ndarray  # index of the capture that achieved the minimum
    n_views: np.ndarray
    camera_names: tuple[str, ...]

    @classmethod
    def empty(cls, tunnel: Tunnel, cameras: tuple[CameraSpec, ...], cell_m: float = 0.2,
              s_range: tuple[float, float] | None = None) -> SurfaceCoverage:
        s0, s1 = s_range or (0.0, tunnel.length)
        n_s = max(1, int(math.ceil((s1 - s0) / cell_m)))
        n_u = max(1, int(math.ceil(tunnel.profile.perimeter / cell_m)))
        s_edges = s0 + np.arange(n_s + 1) * (s1 - s0) / n_s
        u_edges = np.arange(n_u + 1) * tunnel.profile.perimeter / n_u
        u_mid = 0.5 * (u_edges[:-1] + u_edges[1:])
        shape = (n_s, n_u)
        return cls(cell_m, s_edges, u_edges, tunnel.region_at_u(u_mid).astype(np.int64),
                   np.full(shape, np.inf), np.zeros(shape), np.full(shape, np.nan), np.full(shape, np.nan),
                   np.full(shape, -1, dtype=np.int64), np.full(shape, -1, dtype=np.int64),
                   np.zeros(shape, dtype=np.int64), tuple(c.name for c in cameras))

    @property
    def shape(self) -> tuple[int, int]:
        return self.min_dist_m.shape

    def cell_area_m2(self) -> np.ndarray:
        ds = np.diff(self.s_edges)[:, None]
        du = np.diff(self.u_edges)[None, :]
        return ds * du

    def mask(self, region: str = "lining", half: bool = False, u_crown: float | None = None) -> np.ndarray:
        """Cells of a region: ``lining`` (wall + ceiling), ``wall``, ``ceiling``, ``floor``, ``all``."""
        r = self.region
        sel = {"lining": (r == Region.WALL) | (r == Region.CEILING), "wall": r == Region.WALL,
               "ceiling": r == Region.CEILING, "floor": r == Region.FLOOR, "all": np.ones_like(r, bool)}[region]
        if half:
            if u_crown is None:
                raise ValueError("half=True needs u_crown")
            u_mid = 0.5 * (self.u_edges[:-1] + self.u_edges[1:])
            sel = sel & (u_mid <= u_crown)
        return np.broadcast_to(sel, self.shape)

    def pct_within(self, d_m: float, region: str = "wall", half: bool = False, u_crown: float | None = None,
                   s_mask: np.ndarray | None = None) -> float:
        m = self.mask(region, half, u_crown)
        if s_mask is not None:
            m = m & s_mask[:, None]
        area = self.cell_area_m2()
        tot = float((area * m).sum())
        return 100.0 * float((area * (m & (self.min_dist_m <= d_m))).sum()) / tot if tot > 0 else 0.0


def pixel_grid_rays(cam: CameraSpec, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (nx*ny, 3) in the optical frame over the full FOV, and the distance-to-GSD factor."""
    from tunnelreport.planner.gain import camera_rays_optical

    return camera_rays_optical(cam, nx, ny), np.array(
        gsd_mm(1.0, cam.sensor_width_mm, cam.width_px, cam.focal_length_mm))


def observe(cov: SurfaceCoverage, tunnel: Tunnel, cameras: tuple[CameraSpec, ...],
            T_map_from_base: np.ndarray, capture_ids: np.ndarray | None = None, rays_x: int = 32,
            rays_y: int = 24, max_range_m: float = 15.0) -> None:
    """Update ``cov`` with captures at body poses (K, 4, 4): every camera, a grid of pixel rays."""
    T_map_from_base = np.asarray(T_map_from_base, float).reshape(-1, 4, 4)
    K = len(T_map_from_base)
    ids = np.arange(K) if capture_ids is None else np.asarray(capture_ids)
    last = np.empty(cov.shape, np.int64)  # merge_hits' scratch
    for ci, cam in enumerate(cameras):
        rays, g1 = pixel_grid_rays(cam, rays_x, rays_y)
        T_bo = cam.mount.T_base_from_optical()
        T = T_map_from_base @ T_bo  # (K, 4, 4)
        dirs = np.einsum("kij,rj->kri", T[:, :3, :3], rays).reshape(-1, 3)
        orig = np.repeat(T[:, :3, 3], len(rays), axis=0)
        cap = np.repeat(ids, len(rays))
        for a in range(0, len(dirs), 400_000):  # bounded memory
            sl = slice(a, a + 400_000)
            hits = tunnel.cast(orig[sl], dirs[sl])
            merge_hits(cov, hits.t, hits.s, hits.u, hits.normal, dirs[sl], cap[sl], max_range_m, float(g1), ci,
                       last)


def cumulative_pct_by_distance(cov: SurfaceCoverage, region: str = "wall", max_m: float = 6.0,
                               step_m: float = 0.25, half: bool = False, u_crown: float | None = None,
                               s_mask: np.ndarray | None = None) -> list[list[float]]:
    """[[d, % of the region seen from <= d], ...] (the paper's Figure 11b)."""
    return [[round(float(d), 3), round(cov.pct_within(float(d), region, half, u_crown, s_mask), 3)]
            for d in np.arange(step_m, max_m + 1e-9, step_m)]
