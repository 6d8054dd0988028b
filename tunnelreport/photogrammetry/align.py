"""Pure maths of the reconstruction: similarity alignment, trajectory errors, image pairs from poses.

Alignment uses positions *and* attitude: along a nearly straight tunnel the camera centres lie close
to a line, which leaves the rotation about that line unconstrained (measured: 10-15 deg of roll
with positions only, shared/notes/colmap.md section 1). Each pose therefore contributes its centre
plus three virtual points ``C + L * axis_k`` on its body axes, which pins the roll to the logged
attitude (gravity keeps the logged roll and pitch good even when odometry drifts).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sim3:
    """x_dst = scale * R @ x_src + t."""

    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Points (N, 3) -> (N, 3)."""
        return self.scale * np.asarray(p) @ self.R.T + self.t

    def apply_pose(self, T_world_from_x: np.ndarray) -> np.ndarray:
        """Poses (..., 4, 4) of a rigid body: rotation composed, position mapped (scale on translation)."""
        T = np.array(T_world_from_x, dtype=float, copy=True)
        T[..., :3, :3] = self.R @ T[..., :3, :3]
        T[..., :3, 3] = self.scale * np.einsum("ij,...j->...i", self.R, T[..., :3, 3]) + self.t
        return T

    def then(self, after: Sim3) -> Sim3:
        """The transform ``after(self(x))``."""
        return Sim3(after.scale * self.scale, after.R @ self.R, after.scale * after.R @ self.t + after.t)

    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    @property
    def rotation_deg(self) -> float:
        return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(self.R) - 1.0) / 2.0))))


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = True) -> Sim3:
    """Weighted least-squares similarity dst ~ s R src + t (Umeyama 1991), points (N, 3), weights (N,)."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = float(w @ (xs**2).sum(axis=1))
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return Sim3(s, R, t)


def pose_points(T_world_from_x: np.ndarray, arm_m: float) -> np.ndarray:
    """(N, 4, 3): each pose's origin and the ends of its three axes scaled to ``arm_m``."""
    T = np.asarray(T_world_from_x, float)
    C = T[:, :3, 3]
    axes = np.swapaxes(T[:, :3, :3], 1, 2)  # rows = axis directions in world
    return np.concatenate([C[:, None, :], C[:, None, :] + arm_m * axes], axis=1)


def align_poses(T_src: np.ndarray, T_dst: np.ndarray, weights: np.ndarray | None = None, arm_m: float = 2.0,
                with_scale: bool = True, iterations: int = 3, outlier_m: float | None = None) -> Sim3:
    """Similarity taking the poses ``T_src`` (N,4,4) onto ``T_dst`` (N,4,4) using centres and attitude.

    The virtual axis points sit ``arm_m`` from each centre, so an attitude error of a rad weighs like a
    position error of ``arm_m * a``. With ``outlier_m``, poses whose centre residual exceeds it (or 3x
    the median residual) are dropped and the fit repeated (``iterations`` times).

    ``arm_m`` is in the *destination* units; source arms are scaled by the current scale estimate.
    """
    T_src = np.asarray(T_src, float)
    T_dst = np.asarray(T_dst, float)
    n = len(T_src)
    if n < 2:
        raise ValueError("align_poses needs at least 2 poses")
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    # initial scale from centres only (spread ratio), so the source arms match the destination arms
    cs, cd = T_src[:, :3, 3], T_dst[:, :3, 3]
    spread_s = np.sqrt(((cs - cs.mean(0)) ** 2).sum(1).mean())
    spread_d = np.sqrt(((cd - cd.mean(0)) ** 2).sum(1).mean())
    scale = spread_d / spread_s if spread_s > 1e-12 and with_scale else 1.0
    keep = np.ones(n, bool)
    sim = Sim3(1.0, np.eye(3), np.zeros(3))
    for _ in range(max(1, iterations)):
        pd = pose_points(T_dst[keep], arm_m).reshape(-1, 3)
        ww = np.repeat(w[keep], 4)
        # fixed point: the source arms must be arm_m / scale for the arms to correspond
        for _ in range(50):
            ps = pose_points(T_src[keep], arm_m / scale).reshape(-1, 3)
            sim = umeyama(ps, pd, ww, with_scale)
            done = abs(sim.scale - scale) <= 1e-12 * max(1.0, scale)
            scale = sim.scale
            if done:
                break
        res = np.linalg.norm(sim.apply(cs) - cd, axis=1)
        if outlier_m is None:
            break
        thr = max(outlier_m, 3.0 * float(np.median(res[keep])))
        new = res <= thr
        if new.sum() < max(3, n // 2) or (new == keep).all():
            break
        keep = new
    return sim


def drift_weights(T_world_from_base: np.ndarray, sigma0_m: float = 0.02,
                  rw_m_per_sqrt_m: float = 0.05) -> np.ndarray:
    """Alignment weights 1 / var for odometry that starts exact (odom == map at take-off) and drifts as a
    random walk in distance travelled: var = sigma0^2 + rw^2 * distance (T265-class drift grows with
    path length; DriftingOdometry in sim/sensors.py uses the same model)."""
    p = np.asarray(T_world_from_base, float)[:, :3, 3]
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    return 1.0 / (sigma0_m**2 + rw_m_per_sqrt_m**2 * dist)


def position_errors(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """(N,) distances between the centres of two pose series (N, 4, 4)."""
    return np.linalg.norm(np.asarray(T_a)[:, :3, 3] - np.asarray(T_b)[:, :3, 3], axis=1)


def rotation_errors_deg(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """(N,) angles (deg) of R_a^T R_b."""
    Ra, Rb = np.asarray(T_a)[:, :3, :3], np.asarray(T_b)[:, :3, :3]
    c = (np.einsum("nji,nji->n", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def rms(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt((x**2).mean())) if x.size else float("nan")


def select_pairs(frame_index: np.ndarray, camera: np.ndarray, T_world_from_cam: np.ndarray, overlap: int = 3,
                 max_distance_m: float = 2.0, max_angle_deg: float = 60.0, max_neighbors: int = 8) -> np.ndarray:
    """Image pairs to match, from the logged poses (hloc's pairs_from_poses pattern).

    - *sequential*: each image with the same camera's images in the next ``overlap`` frames;
    - *spatial*: up to ``max_neighbors`` nearest other images (any camera, any frame) whose centres are
      within ``max_distance_m`` and whose optical axes differ by less than ``max_angle_deg`` (views of
      the same lining from a revisit or from another camera of the rig).

    Parameters
    ----------
    frame_index : (N,) int frame of each image; camera : (N,) camera id of each image.
    T_world_from_cam : (N, 4, 4) camera poses.

    Returns
    -------
    (P, 2) int image indices i < j, unique, sorted.
    """
    fi = np.asarray(frame_index)
    cam = np.asarray(camera)
    C = T_world_from_cam[:, :3, 3]
    z = T_world_from_cam[:, :3, 2]
    n = len(fi)
    pairs: set[tuple[int, int]] = set()
    for c in np.unique(cam):
        idx = np.flatnonzero(cam == c)
        idx = idx[np.argsort(fi[idx], kind="stable")]
        for a in range(len(idx)):
            for b in range(a + 1, min(len(idx), a + 1 + overlap)):
                i, j = sorted((int(idx[a]), int(idx[b])))
                pairs.add((i, j))
    if max_neighbors > 0 and n > 1:
        from scipy.spatial import cKDTree

        tree = cKDTree(C)
        cos_max = math.cos(math.radians(max_angle_deg))
        k = min(n, max_neighbors * 4 + 1)
        dist, nb = tree.query(C, k=k, distance_upper_bound=max_distance_m)
        for i in range(n):
            taken = 0
            for d, j in zip(np.atleast_1d(dist[i]), np.atleast_1d(nb[i]), strict=True):
                if not np.isfinite(d) or j == i or j >= n:
                    continue
                if fi[j] == fi[i] and cam[j] == cam[i]:
                    continue
                if float(z[i] @ z[j]) < cos_max:
                    continue
                pairs.add((min(i, int(j)), max(i, int(j))))
                taken += 1
                if taken >= max_neighbors:
                    break
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    return np.array(sorted(pairs), dtype=np.int64)


def register_to_surface(points: np.ndarray, closest: Callable[[np.ndarray], np.ndarray], iterations: int = 30,
                        trim: float = 3.0, min_residual_m: float = 0.02, max_points: int = 8000,
                        seed: int = 0) -> tuple[Sim3, dict[str, float]]:
    """Similarity ICP of a point cloud onto a reference surface (the tunnel's design model).

    ``closest(P)`` returns the closest surface point of each row of P (N, 3). Each iteration matches every
    (sub-sampled) point to its closest surface point, keeps the matches within ``trim`` x the median
    residual (at least ``min_residual_m``), and composes the weighted Umeyama similarity. Along a straight
    tunnel the axis direction is unobservable (closest points pull across it, never along it), so the
    along-axis position stays where the trajectory alignment put it. Returns (transform, figures).
    """
    P0 = np.asarray(points, float).reshape(-1, 3)
    if len(P0) > max_points:
        P0 = P0[np.random.default_rng(seed).choice(len(P0), max_points, replace=False)]
    X = P0.copy()
    total = Sim3(1.0, np.eye(3), np.zeros(3))
    r0 = None
    for _ in range(max(1, iterations)):
        Y = closest(X)
        r = np.linalg.norm(X - Y, axis=1)
        if r0 is None:
            r0 = float(np.median(r))
        keep = r <= max(trim * float(np.median(r)), min_residual_m)
        if keep.sum() < 10:
            break
        S = umeyama(X[keep], Y[keep], None, True)
        X = S.apply(X)
        total = total.then(S)
    r1 = float(np.median(np.linalg.norm(X - closest(X), axis=1)))
    return total, {"median_residual_before_m": round(r0 or 0.0, 5), "median_residual_after_m": round(r1, 5),
                   "scale": round(total.scale, 6), "rotation_deg": round(total.rotation_deg, 4),
                   "translation_m": [round(float(v), 4) for v in total.t]}
