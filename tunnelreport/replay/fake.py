"""A small synthetic flight with every contract topic, for tests, benchmarks and demos of the log
tooling (not a simulation: poses follow a straight line along the tunnel axis, images are noise).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tunnelreport import messages as m
from tunnelreport.messages import CAMERA_NAMES
from tunnelreport.replay import contract as C
from tunnelreport.replay.writer import FlightLogWriter

_NS = 1_000_000_000
# optical frame from link frame (REP 103): z forward, x right, y down
Q_LINK_FROM_OPTICAL_XYZW = np.array([-0.5, 0.5, -0.5, 0.5])


def write_fake_flight(path: str | Path, duration_s: float = 3.0, seed: int = 0, *, t0_ns: int = 1_000 * _NS,
                      image_size: tuple[int, int] = (64, 48), cloud_points: int = 200, image_rate_hz: float = 5.0,
                      compress_images: bool = True, compression: str = "zstd") -> dict[str, int]:
    """Write a flight log with all contract topics; returns messages written per topic.

    Rates: odometry and ground truth 200 Hz (ground truth = odometry + a small random-walk drift),
    range 50 Hz, depth 10 Hz, images + camera_info ``image_rate_hz``, commands 50 Hz, planner goal and
    reference 10 Hz, AprilTags 2 Hz, /tf 10 Hz, /tf_static once at ``t0_ns``.
    """
    rng = np.random.default_rng(seed)
    w_px, h_px = image_size
    n_odo = int(round(duration_s * 200))
    st = t0_ns + np.arange(n_odo, dtype=np.int64) * (_NS // 200)
    tt = (st - t0_ns) / _NS
    gt_pos = np.stack([0.5 * tt, 0.1 * np.sin(tt), 1.5 + 0.05 * np.cos(tt)], axis=1)
    yaw = 0.05 * np.sin(0.5 * tt)
    gt_q = np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    drift = np.cumsum(rng.normal(0.0, 2e-4, size=(n_odo, 3)), axis=0)
    est_pos = gt_pos + drift
    vel = np.gradient(gt_pos, tt, axis=0) if n_odo > 1 else np.zeros((n_odo, 3))
    ang = np.zeros((n_odo, 3))
    ang[:, 2] = np.gradient(yaw, tt) if n_odo > 1 else 0.0
    K = np.array([[0.8 * w_px, 0, w_px / 2], [0, 0.8 * w_px, h_px / 2], [0, 0, 1.0]])
    meta = {"preset": "fake", "seed": str(seed), "config": "{}", "source": "fake"}
    with FlightLogWriter(path, meta, compression=compression, compress_images=compress_images) as w:
        w.add_attachment("ground_truth_defects.json", b"[]", "application/json", log_time_ns=t0_ns)
        w.add_attachment("tunnel.toml", b'name = "fake"\n', "application/toml", log_time_ns=t0_ns)
        mounts = tuple(m.Transform(t0_ns, "base_link", C.optical_frame(c), np.array([0.1, 0.0, 0.05 * i]),
                                   Q_LINK_FROM_OPTICAL_XYZW) for i, c in enumerate(CAMERA_NAMES))
        mounts += (m.Transform(t0_ns, "base_link", "depth_optical_frame", np.array([0.12, 0, 0]),
                               Q_LINK_FROM_OPTICAL_XYZW),
                   m.Transform(t0_ns, "base_link", "rangefinder_link", np.zeros(3),
                               np.array([0, np.sqrt(0.5), 0, np.sqrt(0.5)])))  # pitched 90 deg: looks down
        w.write(m.TFMessage(mounts, static=True, topic=C.TF_STATIC))
        # one writer window per simulated second, as the simulator does
        for s in range(int(np.ceil(duration_s))):
            a, b = s * _NS + t0_ns, min((s + 1) * _NS, int(round(duration_s * _NS))) + t0_ns
            sel = (st >= a) & (st < b)
            w.write_odometry_batch(C.ODOMETRY, st[sel], est_pos[sel], gt_q[sel], vel[sel], ang[sel])
            w.write_odometry_batch(C.GROUND_TRUTH_ODOMETRY, st[sel], gt_pos[sel], gt_q[sel], vel[sel], ang[sel])
            st50 = np.arange(a, b, _NS // 50, dtype=np.int64)
            w.write_range_batch(C.RANGE, st50, np.full(len(st50), 1.5) + rng.normal(0, 0.01, len(st50)))
            z = np.zeros(len(st50))
            w.write_attitude_command_batch(C.CONTROL_COMMAND, st50, z + 0.01, z - 0.02, z, z + 0.1)
            for t in range(a, b, _NS // 10):
                i = min(int((t - t0_ns) // (_NS // 200)), n_odo - 1)
                pts = rng.uniform(-2, 2, size=(cloud_points, 3)).astype(np.float32)
                pts[:, 2] = np.abs(pts[:, 2]) + 1.0
                w.write(m.PointCloud(t, pts))
                w.write(m.TFMessage((m.Transform(t, "map", "odom", drift[i] * 0, np.array([0, 0, 0, 1.0])),),
                                    static=False))
                w.write(m.PlannerGoal(t, gt_pos[i] + [2.0, 0, 0], float(yaw[i]), gain=1.0, cost=2.0))
                w.write(m.Reference(t, gt_pos[i], vel[i], float(yaw[i])))
            for t in range(a, b, int(_NS / image_rate_hz)):
                for c in CAMERA_NAMES:
                    if c == "thermal":
                        px = (29315 + rng.integers(0, 500, size=(h_px // 2, w_px // 2))).astype(np.uint16)
                        enc, (cw, ch) = "mono16", (w_px // 2, h_px // 2)
                    else:
                        px = rng.integers(0, 255, size=(h_px, w_px, 3), dtype=np.uint8)
                        enc, (cw, ch) = "rgb8", (w_px, h_px)
                    w.write(m.Image(t, c, enc, pixels=px))
                    Kc = K if c != "thermal" else K * np.array([[0.5], [0.5], [1.0]])
                    w.write(m.CameraInfo(t, c, cw, ch, Kc))
            for t in range(a, b, _NS // 2):
                w.write_apriltags([m.AprilTagDetection(t, 7, np.array([0.1, 0.0, 3.0]), np.array([0, 0, 0, 1.0]),
                                                       0.16)])
        return dict(w.stats.per_topic)
