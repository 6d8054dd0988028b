"""Pure maths of the reconstruction: similarity alignment, trajectory errors, image pairs from poses.

Alignment uses positions *and* attitude: along a nearly straight tunnel the camera centres lie close
to a line, which leaves the rotation about that line unconstrained (measured: 10-15 deg of roll
with positions only, shared/notes/colmap.md section 1). :func:`gravity_align` (the drift correction)
takes the tilt from every pose's logged attitude (gravity keeps the logged roll and pitch good however
far the odometry drifts) and the yaw and position from the poses weighted by the odometry's growing
uncertainty; :func:`align_poses` (an unweighted similarity, for comparisons against ground truth)
gives each pose its centre plus three virtual points ``C + L * axis_k`` on its body axes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit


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


@dataclass(frozen=True)
class OdometryNoise:
    """How the logged odometry's error grows: the weights of :func:`gravity_align`.

    VIO starts exact (odom == map at take-off) and drifts as a random walk in distance travelled d:
    position variance ``sigma0^2 + rw^2 d`` per axis, yaw variance ``att^2 + yaw_rw^2 d``. Roll and pitch
    do not drift (the IMU sees gravity), so they are not weighted by distance at all. Defaults are
    T265-class and deliberately 2-2.5x looser than the simulator's drift (sim/sensors.py OdometryDrift:
    0.02 m/sqrt(m), 0.0015 rad/sqrt(m), 0.002 rad), so a simulated benchmark does not reward knowing it.
    """

    position_sigma0_m: float = 0.02
    position_rw_m_per_sqrt_m: float = 0.05
    attitude_sigma_rad: float = 0.003
    yaw_rw_rad_per_sqrt_m: float = 0.003


def path_distance(T_world_from_base: np.ndarray) -> np.ndarray:
    """(N,) distance travelled along the pose centres (time order), 0 at the first pose."""
    p = np.asarray(T_world_from_base, float)[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def rotation_mean(R: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations (N, 3, 3): the rotation closest to their sum."""
    U, _, Vt = np.linalg.svd(np.asarray(R, float).sum(axis=0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def tilt_to_z(v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the unit vector ``v`` onto +z."""
    v = np.asarray(v, float) / np.linalg.norm(v)
    c = float(v[2])
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    a = np.cross(v, [0.0, 0.0, 1.0])
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


class RandomWalkWhitener:
    """``L^-1 r`` for the lower Cholesky factor L of ``sigma0^2 I + rw^2 min(d_i, d_j)`` in O(n), no n x n matrix.

    That covariance is the one of y_i = b(d_i) + w_i: white noise w (sigma0) on a random walk b in the
    distance d (non-decreasing, b(0) = 0). Its Cholesky-whitened residuals are the innovations of the
    scalar Kalman filter of that model taken in order (the prediction-error decomposition), whose gains
    depend on d alone: they are computed once here, and each call runs the O(n) recurrence. (A dense
    factor is 100 MB and an O(n^2) solve per residual evaluation at 3500 frames, a 1750 s flight at 2 Hz.)
    """

    def __init__(self, d: np.ndarray, sigma0: float, rw: float) -> None:
        d = np.asarray(d, float)
        if d.ndim != 1 or len(d) == 0 or d[0] < 0 or np.any(np.diff(d) < 0) or not sigma0 > 0:
            raise ValueError("RandomWalkWhitener: d must be non-negative and non-decreasing, sigma0 > 0")
        n = len(d)
        self.inv_sqrt_s = np.empty(n)
        self.gain = np.empty(n)
        P = rw * rw * float(d[0])
        for i in range(n):
            if i:
                P += rw * rw * float(d[i] - d[i - 1])
            S = P + sigma0 * sigma0
            self.inv_sqrt_s[i] = 1.0 / math.sqrt(S)
            self.gain[i] = P / S
            P = P * sigma0 * sigma0 / S

    def __call__(self, r: np.ndarray) -> np.ndarray:
        """(n,) or (n, k) residuals -> the same shape, whitened column by column."""
        r = np.asarray(r, float)
        out = _rw_innovations(r.reshape(len(r), -1), self.gain, self.inv_sqrt_s)
        return out.reshape(r.shape)


@njit(cache=True)
def _rw_innovations(r, gain, inv_sqrt_s):
    n, k = r.shape
    out = np.empty_like(r)
    for c in range(k):
        m = 0.0
        for i in range(n):
            e = r[i, c] - m
            out[i, c] = e * inv_sqrt_s[i]
            m += gain[i] * e
    return out


def gravity_align(T_src: np.ndarray, T_dst: np.ndarray, noise: OdometryNoise = OdometryNoise(),
                  with_scale: bool = False, huber_sigma: float = 3.0) -> Sim3:
    """Transform taking model poses ``T_src`` (N,4,4, time order) onto drifting odometry poses ``T_dst``.

    The VIO-style alignment (the 4-DoF gauge of visual-inertial odometry; 5 with ``with_scale``):

    1. *Tilt* from every pose, unweighted: roll and pitch of the odometry are referenced to gravity and
       do not drift, so the rotation's tilt part is that of the chordal mean of ``R_dst R_src^T``.
       (A position-only fit along a straight tunnel leaves the roll free, and an attitude fit weighted
       towards take-off takes the tilt from a handful of noisy poses: 0.5 deg of roll and 0.2 deg of
       pitch on the 60 s benchmark flight, 0.3 m at its end.)
    2. *Yaw, translation* (and scale): generalised least squares on the centres and the yaws, each error
       a random walk in the distance travelled on top of white noise (``noise``), Huber loss at
       ``huber_sigma`` on the whitened residuals (the odometry's innovations: a jump is down-weighted).
       The fit is anchored where the odometry is still good, near take-off, and the rest of the
       flight adds what its independent increments say about the yaw.
    """
    from scipy.optimize import least_squares

    from tunnelreport.geometry.se3 import matrix_to_rpy, rot_z, wrap_angle

    T_src = np.asarray(T_src, float)
    T_dst = np.asarray(T_dst, float)
    n = len(T_src)
    if n < 2:
        raise ValueError("gravity_align needs at least 2 poses")
    Rm = rotation_mean(np.einsum("nij,nkj->nik", T_dst[:, :3, :3], T_src[:, :3, :3]))
    Rt = tilt_to_z(Rm.T @ np.array([0.0, 0.0, 1.0]))  # world up, seen in the source frame -> +z
    p1 = T_src[:, :3, 3] @ Rt.T
    ys = matrix_to_rpy(np.einsum("ij,njk->nik", Rt, T_src[:, :3, :3]))[:, 2]
    yd = matrix_to_rpy(T_dst[:, :3, :3])[:, 2]
    pd = T_dst[:, :3, 3]
    d = path_distance(T_dst)
    # the odometry's error is a random walk in distance: samples are correlated, cov_ij = s0^2 delta_ij +
    # rw^2 min(d_i, d_j). Whitening the residuals with that covariance's Cholesky factor (generalised least
    # squares) turns them into independent innovations: an independent-sample weighting would count a
    # drift once per later pose and let the far end pull the yaw.
    Wp = RandomWalkWhitener(d, noise.position_sigma0_m, noise.position_rw_m_per_sqrt_m)
    Wy = RandomWalkWhitener(d, noise.attitude_sigma_rad, noise.yaw_rw_rad_per_sqrt_m)
    c = p1.mean(axis=0)
    yaw0 = float(wrap_angle(yd[0] - ys[0]))
    spread_s = np.sqrt(((p1 - c) ** 2).sum(1).mean())
    spread_d = np.sqrt(((pd - pd.mean(0)) ** 2).sum(1).mean())
    ls0 = math.log(spread_d / spread_s) if with_scale and spread_s > 1e-12 and spread_d > 1e-12 else 0.0
    t0 = pd[0] - (math.exp(ls0) * (p1[0] - c) @ rot_z(yaw0).T) - c

    def parts(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        return math.exp(x[4]) if with_scale else 1.0, rot_z(x[0]), x[1:4]

    def residuals(x: np.ndarray) -> np.ndarray:
        s, Rz, t = parts(x)
        q = s * (p1 - c) @ Rz.T + c + t
        ry = wrap_angle(ys + x[0] - yd)
        return np.concatenate([Wp(q - pd).ravel(), Wy(ry)])

    x0 = np.array([yaw0, *t0, ls0])
    sol = least_squares(residuals, x0 if with_scale else x0[:4], loss="huber", f_scale=huber_sigma)
    x = np.append(sol.x, 0.0) if not with_scale else sol.x
    s, Rz, t = parts(x)
    return Sim3(s, Rz @ Rt, c + t - s * Rz @ c)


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
                        seed: int = 0, with_scale: bool = True) -> tuple[Sim3, dict[str, float]]:
    """Similarity ICP of a point cloud onto a reference surface (the tunnel's design model).

    ``closest(P)`` returns the closest surface point of each row of P (N, 3). Each iteration matches every
    (sub-sampled) point to its closest surface point, keeps the matches within ``trim`` x the median
    residual (at least ``min_residual_m``), and composes the Umeyama similarity (rigid without ``with_scale``:
    when the scale is already metric). Along a straight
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
        S = umeyama(X[keep], Y[keep], None, with_scale)
        X = S.apply(X)
        total = total.then(S)
    r1 = float(np.median(np.linalg.norm(X - closest(X), axis=1)))
    return total, {"median_residual_before_m": round(r0 or 0.0, 5), "median_residual_after_m": round(r1, 5),
                   "scale": round(total.scale, 6), "rotation_deg": round(total.rotation_deg, 4),
                   "translation_m": [round(float(v), 4) for v in total.t]}
