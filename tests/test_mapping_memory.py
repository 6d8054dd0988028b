"""Memory per mapped voxel, and the extrapolation to a 5 km curved tunnel at 0.2 m (must fit in 2 GB)."""

from __future__ import annotations

import math

import numpy as np

from tunnelreport import mapping as M
from tunnelreport.mapping import kernels as K

CURVE_RADIUS_M = 300.0  # a gently curved tunnel (the paper's is "gentle"; 300 m is a tight railway curve)
HALF_WIDTH_M = 3.5  # paper section 3: 7 m wide, 9 m high, horseshoe
SPRING_M = 5.5  # straight walls up to 5.5 m, then a semicircular arch of radius 3.5 m (top at 9 m)


def horseshoe_profile(step: float) -> np.ndarray:
    """(P, 2) points (lateral, height) on a 7 x 9 m horseshoe cross-section, ``step`` m apart."""
    floor = np.column_stack([np.arange(-HALF_WIDTH_M, HALF_WIDTH_M, step), np.zeros(int(7 / step))])
    z = np.arange(0.0, SPRING_M, step)
    left = np.column_stack([np.full(z.size, HALF_WIDTH_M), z])
    right = np.column_stack([np.full(z.size, -HALF_WIDTH_M), z])
    a = np.arange(0.0, math.pi, step / HALF_WIDTH_M)
    arch = np.column_stack([HALF_WIDTH_M * np.cos(a), SPRING_M + HALF_WIDTH_M * np.sin(a)])
    return np.concatenate([floor, left, right, arch])


def centreline(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point, tangent and left normal of an arc of radius CURVE_RADIUS_M at arc length s (m)."""
    a = s / CURVE_RADIUS_M
    p = np.column_stack([CURVE_RADIUS_M * np.sin(a), CURVE_RADIUS_M * (1 - np.cos(a)), np.zeros_like(s)])
    t = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(s)])
    n = np.column_stack([-np.sin(a), np.cos(a), np.zeros_like(s)])
    return p, t, n


def test_bytes_per_voxel():
    vmap = M.VoxelMap(M.MapParams(initial_blocks=4096))
    per_voxel = 1 + 1 + 4 + 2 + 1 + 1  # flags, hits, weight, min distance, camera, views
    assert per_voxel <= vmap.bytes_per_voxel() <= per_voxel + 0.2  # + block table, dirty list, hash table


def test_5km_curved_tunnel_fits_in_2_gb():
    """Map 40 m of a curved horseshoe tunnel from a flight along it (6 m depth range, every surface point
    within range is visible: the section is convex and the curve too gentle to occlude), count the
    blocks per metre in the middle 20 m and extrapolate to 5 km with the 1.5x growth slack."""
    length = 40.0
    s = np.arange(0.0, length, 0.1)
    prof = horseshoe_profile(0.1)
    p, _t, n = centreline(s)
    surf = (p[:, None, :] + prof[None, :, 0, None] * n[:, None, :]
            + prof[None, :, 1, None] * np.array([0.0, 0.0, 1.0])).reshape(-1, 3)
    vmap = M.VoxelMap()
    for s0 in np.arange(0.0, length + 0.1, 1.0):
        for lateral, height in ((-1.5, 2.0), (1.5, 4.5)):
            c, _tt, nn = centreline(np.array([s0]))
            o = c[0] + lateral * nn[0] + np.array([0.0, 0.0, height])
            near = surf[np.linalg.norm(surf - o, axis=1) <= 6.0]
            M.integrate_cloud(vmap, near, o, 6.0)
    nb = vmap.n_blocks
    centres = (vmap.blk[:nb, :3] + 0.5) * K.BLOCK_SIDE * vmap.voxel_size_m
    arc = np.arctan2(centres[:, 0], CURVE_RADIUS_M - centres[:, 1]) * CURVE_RADIUS_M
    middle = np.count_nonzero((arc >= 10.0) & (arc < 30.0))
    blocks_per_m = middle / 20.0
    bytes_5km = blocks_per_m * 5000.0 * K.BLOCK_VOXELS * vmap.bytes_per_voxel() * 1.5
    # a 7 x 9 m section needs at least its own area in blocks (1.6 m x 1.6 m per block face)
    assert blocks_per_m >= (7.0 * 9.0) / (1.6 * 1.6) / 1.6
    print(f"blocks/m {blocks_per_m:.1f}, est 5 km {bytes_5km / 1e9:.3f} GB, map {vmap.nbytes() / 1e6:.1f} MB")
    assert bytes_5km < 2e9, f"{bytes_5km / 1e9:.2f} GB for 5 km ({blocks_per_m:.1f} blocks/m)"
