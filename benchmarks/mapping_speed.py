"""Voxel-map speed: depth integration vs Open3D VoxelBlockGrid (same frames, same run), gain evaluation.

Protocol (after /work/shared/notes/mapping.md section 4): a straight tunnel (cylinder r = 4 m along +x,
40 m long) rendered analytically into 640x480 (fx = fy = 525) and 64x48 (fx = fy = 52.5) depth frames,
mm-quantised, 6 m range (farther hits invalid); 12 poses along the axis, 1 m off-centre, yaw +-55 deg,
pitch -10..0 deg. Each repetition builds fresh maps for every method and feeds the 12 frames with the
methods interleaved frame by frame in rotating order; the figure of merit is the median of same-frame
ratios. One core: OMP_NUM_THREADS = NUMBA_NUM_THREADS = 1, set before the imports, and the process pinned to
one CPU (``TR_BENCH_ALL_CORES=1`` leaves it free, and Open3D then uses a second thread).

Methods: ``ours_depth`` = ``integrate_depth`` (back-projection fused into the bundling pass, whose keys are
float32 (mapping/kernels.py ``_REL_OFF``; the float64 pass it replaced is timed beside it), full
free-space carving, hit counts and weights); ``ours_cloud`` = ``integrate_sensor_cloud`` of the
optical-frame cloud (the PointCloud2 of a log; transform fused into the kernel); Open3D VBG (tsdf +
weight, float32, block resolution 16 and 8, truncation 4 voxels) = ``compute_unique_block_coordinates``
+ ``integrate``.

Gain: 4 cameras (front/left/up IDS 84x68 deg, right Basler 83x65 deg, paper Table 1), each discretised
into 24 x 18 rays at the pixel centres of a 24 x 18 image (at d_sensed = 2.5 m neighbouring rays land
about one 0.2 m voxel apart: 2 * 2.5 * tan(42 deg) / 24 = 0.19 m), ``count_only=True``, on the map after
the 640x480 sequence, 400 random viewpoints, for d_sensed = 1.5 / 2.5 / 3.5 m (paper scenarios I-III; the
JSON headline is 2.5 m, the scenario the discretisation is sized for).

Usage: ``.venv/bin/python benchmarks/mapping_speed.py [--reps 9]``; the last line is JSON.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
# one core for everything: Open3D's VoxelBlockGrid ignores OMP_NUM_THREADS and runs a second worker thread
# when it can (1.0 ms per 640 x 480 frame unpinned on this 2-core machine, 1.9 ms pinned to one core)
if hasattr(os, "sched_setaffinity") and os.environ.get("TR_BENCH_ALL_CORES") != "1":
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from tunnelreport import mapping as M  # noqa: E402

RADIUS_M = 4.0
LENGTH_M = 40.0
RANGE_M = 6.0
VOXEL_M = 0.2


def camera_pose(x: float, yaw: float, pitch: float, y_off: float = 1.0, z_off: float = 0.0) -> np.ndarray:
    """world_from_optical (4, 4): optical z forward, x right, y down; pitch > 0 looks down."""
    fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    left = np.cross([0.0, 0.0, 1.0], fwd)
    left /= np.linalg.norm(left)
    up = np.cross(fwd, left)
    T = np.eye(4)
    T[:3, 0] = -left
    T[:3, 1] = -up
    T[:3, 2] = fwd
    T[:3, 3] = [x, y_off, z_off]
    return T


def render_cylinder_depth(K: np.ndarray, W: int, H: int, T: np.ndarray) -> np.ndarray:
    """Depth (H, W) uint16 mm of the inside of the cylinder y^2 + z^2 = R^2, 0 where invalid."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d = dc @ T[:3, :3].T
    o = T[:3, 3]
    a = d[..., 1] ** 2 + d[..., 2] ** 2
    b = 2 * (o[1] * d[..., 1] + o[2] * d[..., 2])
    c = o[1] ** 2 + o[2] ** 2 - RADIUS_M**2
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    x_hit = o[0] + s * d[..., 0]
    rng = s * np.linalg.norm(dc, axis=-1)
    ok = np.isfinite(s) & (s > 0) & (rng <= RANGE_M) & (x_hit >= 0) & (x_hit <= LENGTH_M)
    return np.where(ok, np.round(s * 1000.0), 0).astype(np.uint16)


def make_frames(W: int, H: int, f: float) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    poses, depths = [], []
    for n in range(12):
        x = 8.0 + 2.0 * n
        yaw = math.radians(55.0 * math.sin(n * 1.3))
        pitch = math.radians(-10.0 * ((n * 7) % 11) / 10.0)
        T = camera_pose(x, yaw, pitch)
        poses.append(T)
        depths.append(render_cylinder_depth(K, W, H, T))
    return K, poses, depths


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    z = depth.astype(np.float64) / 1000.0
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    return pts[z.reshape(-1) > 0]


class Open3DVBG:
    def __init__(self, block_resolution: int) -> None:
        import open3d as o3d
        import open3d.core as o3c

        self.o3d, self.o3c = o3d, o3c
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
            voxel_size=VOXEL_M, block_resolution=block_resolution, block_count=4000, device=o3c.Device("CPU:0"))

    def integrate(self, depth_img, intr, extr) -> None:
        fr = self.vbg.compute_unique_block_coordinates(depth_img, intr, extr, 1000.0, RANGE_M, 4.0)
        self.vbg.integrate(fr, depth_img, intr, extr, 1000.0, RANGE_M, 4.0)


def bench_integration(W: int, H: int, f: float, reps: int) -> dict:
    import open3d as o3d
    import open3d.core as o3c

    K, poses, depths = make_frames(W, H, f)
    intr = o3c.Tensor(K, o3c.float64)
    extrs = [o3c.Tensor(np.linalg.inv(T), o3c.float64) for T in poses]
    imgs = [o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d))) for d in depths]
    clouds_cam = [backproject(d, K) for d in depths]
    methods = ["ours_depth", "ours_cloud", "vbg16", "vbg8"]
    times: dict[str, list[list[float]]] = {m: [] for m in methods}
    stats = None
    for rep in range(reps + 1):  # rep 0 = warm-up (JIT, allocator)
        ours_d, ours_c = M.VoxelMap(), M.VoxelMap()
        vbg = {"vbg16": Open3DVBG(16), "vbg8": Open3DVBG(8)}
        row = {m: [] for m in methods}
        for n in range(12):
            order = methods[n % 4:] + methods[: n % 4]
            for m in order:
                t0 = time.perf_counter()
                if m == "ours_depth":
                    st = M.integrate_depth(ours_d, depths[n], K, poses[n], RANGE_M, depth_scale=1e-3)
                elif m == "ours_cloud":
                    M.integrate_sensor_cloud(ours_c, clouds_cam[n], poses[n], RANGE_M)
                else:
                    vbg[m].integrate(imgs[n], intr, extrs[n])
                row[m].append(time.perf_counter() - t0)
                if m == "ours_depth" and rep == 1 and n == 11:
                    stats = st
        if rep > 0:
            for m in methods:
                times[m].append(row[m])
    arr = {m: np.array(times[m]) * 1e3 for m in methods}  # (reps, 12) ms
    same = M.maps_equal(ours_d, ours_c)
    out = {"W": W, "H": H, "valid_px": int(np.mean([np.count_nonzero(d) for d in depths]))}
    for m in methods:
        a = arr[m].reshape(-1)
        out[m] = {"p10_ms": float(np.percentile(a, 10)), "median_ms": float(np.median(a)),
                  "p90_ms": float(np.percentile(a, 90))}
    for m in ("ours_depth", "ours_cloud", "vbg8"):
        out[f"ratio_{m}_vs_vbg16"] = float(np.median(arr[m] / arr["vbg16"]))
    out["depth_path_equals_cloud_path"] = bool(same)
    out["last_frame_stats"] = stats.__dict__ if stats else None
    out["map_voxels_observed"] = int(M.to_arrays(ours_d)["state"].astype(bool).sum())
    out["map"] = ours_d
    return out


def fov_dirs(hfov_deg: float, vfov_deg: float, nu: int = 24, nv: int = 18) -> np.ndarray:
    """(nu*nv, 3) optical-frame unit rays at the pixel centres of an nu x nv image of that FOV."""
    tx = math.tan(math.radians(hfov_deg) / 2)
    ty = math.tan(math.radians(vfov_deg) / 2)
    u = ((np.arange(nu) + 0.5) / nu * 2 - 1) * tx
    v = ((np.arange(nv) + 0.5) / nv * 2 - 1) * ty
    uu, vv = np.meshgrid(u, v)
    d = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def rig_dirs_body() -> tuple[np.ndarray, np.ndarray]:
    """Body-frame (FLU) rays of 4 inspection cameras and their camera index (front, left, up, right)."""
    def R_body_from_optical(fwd, up):
        fwd = np.asarray(fwd, float)
        up = np.asarray(up, float)
        left = np.cross(up, fwd)
        return np.stack([-left, -up, fwd], axis=1)

    cams = [(R_body_from_optical([1, 0, 0], [0, 0, 1]), fov_dirs(84, 68)),
            (R_body_from_optical([0, 1, 0], [0, 0, 1]), fov_dirs(84, 68)),
            (R_body_from_optical([0, 0, 1], [-1, 0, 0]), fov_dirs(84, 68)),
            (R_body_from_optical([0, -1, 0], [0, 0, 1]), fov_dirs(83, 65))]
    dirs = np.concatenate([d @ R.T for R, d in cams])
    idx = np.concatenate([np.full(len(d), c) for c, (_, d) in enumerate(cams)]).astype(np.int64)
    return dirs, idx


def bench_gain(vmap: M.VoxelMap, n_views: int = 400, seed: int = 7, d_sensed: float = 3.5) -> dict:
    rng = np.random.default_rng(seed)
    dirs_b, cam_idx = rig_dirs_body()
    pos = np.column_stack([rng.uniform(8, 30, n_views), rng.uniform(-2.5, 2.5, n_views),
                           rng.uniform(-2.5, 2.5, n_views)])
    yaw = rng.uniform(-math.pi, math.pi, n_views)
    dirs_w = []
    for a in yaw:
        c, s = math.cos(a), math.sin(a)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        dirs_w.append(np.ascontiguousarray(dirs_b @ Rz.T))
    M.mark_inspected(vmap, pos[0], dirs_w[0], d_sensed, d_sensed, cam_idx, count_only=True)  # warm-up
    t_us, gains = [], []
    for _rep in range(3):
        for q in range(n_views):
            t0 = time.perf_counter()
            g = M.mark_inspected(vmap, pos[q], dirs_w[q], d_sensed, d_sensed, cam_idx, count_only=True)
            t_us.append((time.perf_counter() - t0) * 1e6)
            gains.append(g)
    t = np.array(t_us)
    return {"n_rays": int(len(dirs_b)), "d_sensed_m": d_sensed, "median_us": float(np.median(t)),
            "p10_us": float(np.percentile(t, 10)), "p90_us": float(np.percentile(t, 90)),
            "mean_gain": float(np.mean(gains)), "Mrays_per_s": float(len(dirs_b) / np.median(t))}


def bench_flight_64x48(n_frames: int = 170) -> dict:
    """Onboard load: 64x48 depth at 10 Hz while flying 2 m/s along the tunnel (0.2 m between frames,
    yaw sweeping +-55 deg), one map for the whole sequence; ms per frame."""
    W, H, f = 64, 48, 52.5
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    vmap = M.VoxelMap()
    times, cls = [], []
    for n in range(n_frames):
        T = camera_pose(4.0 + 0.2 * n, math.radians(55.0 * math.sin(n / 15.0)), math.radians(-5.0))
        depth = render_cylinder_depth(K, W, H, T)
        t0 = time.perf_counter()
        M.integrate_depth(vmap, depth, K, T, RANGE_M, depth_scale=1e-3)
        times.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        vmap.refresh_classes()  # what the planner pays before its first gain query after a frame
        cls.append((time.perf_counter() - t0) * 1e3)
    t = np.array(times[10:])
    return {"frames": n_frames, "median_ms": float(np.median(t)), "p10_ms": float(np.percentile(t, 10)),
            "p90_ms": float(np.percentile(t, 90)), "classify_median_ms": float(np.median(cls[10:]))}


def bench_bundling(W: int, H: int, f: float, reps: int) -> dict:
    """The first pass alone (distinct end voxels of a frame): ``bundle_depth`` (float32 keys, float64 only
    where a point is within 1e-3 voxel of a face) against ``_bundle_depth64`` (the float64 pass it replaced,
    kept as its fallback), and ``bundle_points`` of the world cloud against ``_bundle_points64``; same frames,
    interleaved. Both return the same bundles (checked here on every frame)."""
    from tunnelreport.mapping import kernels as K

    Kp, poses, depths = make_frames(W, H, f)
    inv = 1.0 / VOXEL_M
    clouds = [backproject(d, Kp) @ T[:3, :3].T + T[:3, 3] for d, T in zip(depths, poses, strict=True)]

    def calls(n: int) -> dict:
        T = poses[n]
        R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
        dargs = (depths[n], 1e-3, Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2], R, t, RANGE_M, inv)
        return {"depth_f32": (K.bundle_depth, dargs), "depth_f64": (K._bundle_depth64, dargs),
                "cloud_f32": (K.bundle_points, (clouds[n], t, RANGE_M, inv)),
                "cloud_f64": (K._bundle_points64, (clouds[n], t, RANGE_M, inv))}

    times: dict[str, list[float]] = {}
    same = True
    for rep in range(reps + 1):
        for n in range(len(poses)):
            out = {}
            for name, (fn, a) in calls(n).items():
                t0 = time.perf_counter()
                out[name] = fn(*a)
                if rep > 0:
                    times.setdefault(name, []).append(time.perf_counter() - t0)
            for kind in ("depth", "cloud"):
                same &= all(np.array_equal(x, y) for x, y in zip(out[f"{kind}_f32"], out[f"{kind}_f64"], strict=True))
    med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    return {**{f"{k}_ms": round(v, 3) for k, v in med.items()},
            "depth_ratio_f32_vs_f64": round(med["depth_f32"] / med["depth_f64"], 3),
            "cloud_ratio_f32_vs_f64": round(med["cloud_f32"] / med["cloud_f64"], 3), "identical": bool(same)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=9, help="timed repetitions (after one warm-up)")
    args = ap.parse_args()
    import numba
    import open3d as o3d

    load0 = os.getloadavg()
    big = bench_integration(640, 480, 525.0, args.reps)
    small = bench_integration(64, 48, 52.5, args.reps)
    vmap = big.pop("map")
    small.pop("map")
    flight = bench_flight_64x48()
    bundling = bench_bundling(640, 480, 525.0, args.reps)
    vmap.refresh_classes()
    gains = {ds: bench_gain(vmap, d_sensed=ds) for ds in (1.5, 2.5, 3.5)}
    gain = gains[2.5]
    load1 = os.getloadavg()
    env = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
           "loadavg_before": load0, "loadavg_after": load1, "numpy": np.__version__, "numba": numba.__version__,
           "open3d": o3d.__version__, "threads": os.environ.get("NUMBA_NUM_THREADS"),
           "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None}
    print("environment:", env)
    for name, r in (("640x480", big), ("64x48", small)):
        print(f"--- {name}: {r['valid_px']} valid px/frame; ours last frame: {r['last_frame_stats']}")
        for m in ("ours_depth", "ours_cloud", "vbg16", "vbg8"):
            q = r[m]
            print(f"  {m:11s} p10 {q['p10_ms']:7.3f}  median {q['median_ms']:7.3f}  p90 {q['p90_ms']:7.3f} ms")
        print(f"  ratio vs VBG16 (median of same-frame ratios): ours_depth {r['ratio_ours_depth_vs_vbg16']:.3f}, "
              f"ours_cloud {r['ratio_ours_cloud_vs_vbg16']:.3f}, vbg8 {r['ratio_vbg8_vs_vbg16']:.3f}; "
              f"depth path == cloud path: {r['depth_path_equals_cloud_path']}")
    print(f"--- 64x48 flight sequence (one map, 0.2 m between frames): {flight}")
    print(f"--- 640x480 bundling pass alone, float32 keys vs float64 (same frames): {bundling}")
    for ds, g in gains.items():
        print(f"--- gain, d_sensed {ds} m: {g}")
    print(f"--- memory: {vmap.bytes_per_voxel():.3f} bytes per voxel of capacity, {vmap.n_blocks} blocks, "
          f"{vmap.nbytes() / 1e6:.2f} MB")
    summary = {
        "integrate_640x480_ms": big["ours_depth"]["median_ms"],
        "open3d_640x480_ms": big["vbg16"]["median_ms"],
        "integrate_ratio_vs_open3d": big["ratio_ours_depth_vs_vbg16"],
        "integrate_cloud_ratio_vs_open3d": big["ratio_ours_cloud_vs_vbg16"],
        "integrate_64x48_ms": small["ours_depth"]["median_ms"],
        "open3d_64x48_ms": small["vbg16"]["median_ms"],
        "integrate_64x48_flight_ms": flight["median_ms"],
        "bundle_depth_ratio_f32_vs_f64": bundling["depth_ratio_f32_vs_f64"],
        "bundle_cloud_ratio_f32_vs_f64": bundling["cloud_ratio_f32_vs_f64"],
        "gain_eval_us_median": gain["median_us"],
        "gain_eval_us_median_d1.5": gains[1.5]["median_us"],
        "gain_eval_us_median_d3.5": gains[3.5]["median_us"],
        "gain_rays": gain["n_rays"],
        "bytes_per_voxel": vmap.bytes_per_voxel(),
        "loadavg_before": load0[0],
        "loadavg_after": load1[0],
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
