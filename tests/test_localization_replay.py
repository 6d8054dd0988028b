"""Offline z correction in replay: logged /apriltags detections (italy-real) fix a drifting z."""

from __future__ import annotations

import numpy as np

from tunnelreport import messages as M
from tunnelreport.geometry.se3 import invert_T
from tunnelreport.geometry.tunnel import Tunnel
from tunnelreport.replay import contract as C
from tunnelreport.replay.engine import ReplayOptions, replay
from tunnelreport.replay.writer import FlightLogWriter
from tunnelreport.rig import load_rig

NS = 1_000_000_000
Z_RATE = 0.02  # m per m flown


def write_level_flight(path, rig, p_true, p_est, at_10hz) -> np.ndarray:
    """A level flight (yaw 0) logged at 200 Hz from 5 ms on: /odometry ``p_est`` and /ground_truth/odometry
    ``p_true`` ((n, 3), n a multiple of 200), right-camera triggers at 5 Hz, and ``at_10hz(writer, i, stamp_ns)``
    at every 20th sample for the sensor messages of a test. Returns the stamps (n,) ns."""
    n = len(p_true)
    st = np.arange(1, n + 1, dtype=np.int64) * (NS // 200)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    zero = np.zeros((n, 3))
    K = rig.camera("right").K(0.05)
    with FlightLogWriter(path, {"source": "test"}) as w:
        for a in range(0, n, 200):
            s = slice(a, a + 200)
            w.write_odometry_batch(C.ODOMETRY, st[s], p_est[s], q[s], zero[s], zero[s])
            w.write_odometry_batch(C.GROUND_TRUTH_ODOMETRY, st[s], p_true[s], q[s], zero[s], zero[s], "map",
                                   "base_link")
            for i in range(a + 19, a + 200, 20):
                at_10hz(w, i, int(st[i]))
            for i in range(a + 10, a + 200, 40):
                w.write(M.CameraInfo(int(st[i]), "right", 205, 150, K, topic=C.camera_info_topic("right")))
    return st


def test_logged_apriltags_correct_z_in_replay(tmp_path):
    tunnel = Tunnel.from_preset("italy-real")
    rig = load_rig("paper")
    spec = tunnel.spec.apriltags
    n = 200 * 20  # 20 s at 200 Hz, 1 m/s along the tag line
    st = np.arange(1, n + 1, dtype=np.int64) * (NS // 200)
    x = 2.0 + st / NS
    p_true = np.column_stack([x, np.full(n, spec.lateral_m), np.full(n, 1.5)])
    p_est = p_true.copy()
    p_est[:, 2] += Z_RATE * (x - x[0])
    T_bo = rig.depth.mount.T_base_from_optical()
    tags = tunnel.tag_poses()
    p = tmp_path / "tags.mcap"

    def detections(w, i, stamp):  # at 10 Hz, from the true pose (a perfect detector)
        T = np.eye(4)
        T[:3, 3] = p_true[i]
        T_opt = T @ T_bo
        dets = []
        for tag in tags:
            c = invert_T(T_opt) @ np.append(tag["centre"], 1.0)
            if 0.5 < c[2] < 4.0:
                dets.append(M.AprilTagDetection(stamp, tag["id"], c[:3], np.array([0, 0, 0, 1.0]),
                                                spec.size_m, "depth_optical_frame"))
        if dets:
            w.write_apriltags(dets)

    write_level_flight(p, rig, p_true, p_est, detections)
    r = replay(p, ReplayOptions(tunnel="italy-real", z_correction="apriltag", shadow=False))
    z = r.summary["z_correction"]
    assert z["mode"] == "apriltag" and z["tag_accepted"] > 20
    assert abs(z["z_error_before_m"]["final"]) > 0.3
    assert abs(z["z_error_after_m"]["final"]) < 0.05
    assert z["z_error_after_m"]["rms"] < 0.25 * z["z_error_before_m"]["rms"]
    # the captures use the corrected poses
    cap = r.captures[-1]
    assert abs(cap.T_map_from_optical[2, 3] - cap.T_map_from_optical_true[2, 3]) < 0.05
