"""Flight-log writer throughput: MB/s for an image-heavy log and msg/s for bulk odometry, per chunk
compression, against a per-message peer (rosbags serialize_cdr + mcap.writer.Writer.add_message).

usage: .venv/bin/python benchmarks/mcap_write.py [--image-seconds S] [--odometry-seconds S] [--out DIR]
Prints a table and, last, one JSON line. Timings are one run each (warm page cache); on a shared
machine compare the CPU-time rates (``*_per_cpu_s``), wall rates depend on the other load.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

NS = 1_000_000_000


def _texture_jpeg(w: int, h: int, seed: int) -> bytes:
    """A lining-like 8-bit texture (smooth shading + fine noise) as JPEG, ~1/10 of raw size."""
    import cv2

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = 120 + 40 * np.sin(x / 37.0) * np.cos(y / 53.0)
    img = np.clip(base[..., None] + rng.normal(0, 6, (h, w, 3)), 0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def image_log(path: Path, seconds: float, compression: str, zstd_level: int = 3) -> dict:
    """5 cameras x 15 Hz 1280x720 JPEG + camera_info, 10 Hz 320x240 depth cloud, 200 Hz odometry x2."""
    from tunnelreport import messages as m
    from tunnelreport.messages import CAMERA_NAMES
    from tunnelreport.replay.writer import FlightLogWriter

    rng = np.random.default_rng(0)
    # distinct frames: repeated JPEGs inside a 1 MiB chunk would let zstd deduplicate them
    jpegs = [_texture_jpeg(1280, 720, s) for s in range(12)]
    cloud = rng.uniform(-3, 3, (320 * 240, 3)).astype(np.float32)
    K = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])
    payload = 0
    w = FlightLogWriter(path, {"preset": "bench"}, compression=compression, zstd_level=zstd_level)
    t0, c0 = time.perf_counter(), time.process_time()
    with w:
        for s in range(int(seconds)):
            a = s * NS
            st = a + np.arange(200) * (NS // 200)
            p = np.cumsum(rng.normal(0, 0.01, (200, 3)), axis=0)
            q = np.tile([0, 0, 0, 1.0], (200, 1))
            w.write_odometry_batch("/odometry", st, p, q, p, p)
            w.write_odometry_batch("/ground_truth/odometry", st, p, q, p, p)
            payload += 2 * 200 * 708
            for k in range(10):
                w.write(m.PointCloud(a + k * NS // 10, cloud))
                payload += cloud.nbytes
            for k in range(15):
                t = a + k * NS // 15
                for i, c in enumerate(CAMERA_NAMES):
                    data = jpegs[(k * 5 + i) % len(jpegs)]
                    w.write(m.Image(t, c, "rgb8", data=data, format="jpeg"))
                    w.write(m.CameraInfo(t, c, 1280, 720, K))
                    payload += len(data)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    size = path.stat().st_size
    return {"compression": _name(compression, zstd_level), "seconds_logged": seconds,
            "payload_MB": round(payload / 1e6, 1), "file_MB": round(size / 1e6, 1), "wall_s": round(dt, 3),
            "cpu_s": round(cpu, 3), "MB_per_s": round(payload / 1e6 / dt, 1),
            "MB_per_cpu_s": round(payload / 1e6 / cpu, 1)}


def _name(compression: str, level: int) -> str:
    return f"zstd-{level}" if compression == "zstd" else compression


def odometry_log(path: Path, seconds: float, compression: str, zstd_level: int = 3) -> dict:
    """200 Hz estimate + 200 Hz ground truth + 50 Hz range + 50 Hz commands, 1 s bulk windows."""
    from tunnelreport.replay.kernels import scatter_rows
    from tunnelreport.replay.writer import FlightLogWriter

    scatter_rows(np.zeros(4, np.uint8), np.zeros((1, 4), np.uint8), np.zeros(1, np.int64))  # load numba first
    rng = np.random.default_rng(1)
    n = int(seconds) * 200
    P = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    Q = rng.normal(size=(n, 4))
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    V = rng.normal(size=(n, 3))
    w = FlightLogWriter(path, {"preset": "bench"}, compression=compression, zstd_level=zstd_level)
    msgs = 0
    t0, c0 = time.perf_counter(), time.process_time()
    with w:
        for s in range(int(seconds)):
            sl = slice(s * 200, s * 200 + 200)
            st = (s * 200 + np.arange(200)) * (NS // 200)
            w.write_odometry_batch("/odometry", st, P[sl], Q[sl], V[sl], V[sl])
            w.write_odometry_batch("/ground_truth/odometry", st, P[sl] + 1e-3, Q[sl], V[sl], V[sl])
            s50 = (s * 50 + np.arange(50)) * (NS // 50)
            z = np.zeros(50)
            w.write_range_batch("/range", s50, z + 2.0)
            w.write_attitude_command_batch("/control/command", s50, z, z, z, z)
            msgs += 500
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"compression": _name(compression, zstd_level), "messages": msgs, "wall_s": round(dt, 3),
            "cpu_s": round(cpu, 3), "msg_per_s": round(msgs / dt), "msg_per_cpu_s": round(msgs / cpu),
            "file_MB": round(path.stat().st_size / 1e6, 1)}


def peer_odometry(path: Path, n: int) -> dict:
    """Per-message baseline: rosbags serialize_cdr + mcap Writer.add_message (zstd)."""
    from mcap.writer import Writer

    from tunnelreport.replay import contract as C

    ts = C.typestore()
    T = ts.types
    rng = np.random.default_rng(2)
    t0, c0 = time.perf_counter(), time.process_time()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="peer")
        sid = w.register_schema(C.T_ODOMETRY, "ros2msg", C.msgdef(C.T_ODOMETRY).encode())
        cid = w.register_channel("/odometry", "cdr", sid)
        for i in range(n):
            t = i * (NS // 200)
            p, q = rng.normal(size=3), rng.normal(size=4)
            o = T[C.T_ODOMETRY](
                header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t // NS, nanosec=t % NS),
                                                frame_id="odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](*p), orientation=T["geometry_msgs/msg/Quaternion"](*q)),
                    covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](*p), angular=T["geometry_msgs/msg/Vector3"](*p)),
                    covariance=np.zeros(36)))
            w.add_message(cid, t, bytes(ts.serialize_cdr(o, C.T_ODOMETRY)), t)
        w.finish()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"messages": n, "wall_s": round(dt, 3), "msg_per_s": round(n / dt), "msg_per_cpu_s": round(n / cpu)}


def peer_add_message(path: Path, n: int) -> dict:
    """Second peer: our bulk CDR rows, written one by one with mcap Writer.add_message (zstd)."""
    from mcap.writer import Writer

    from tunnelreport.replay import contract as C
    from tunnelreport.replay.cdr import OdometryLayout

    rng = np.random.default_rng(3)
    st = np.arange(n) * (NS // 200)
    t0, c0 = time.perf_counter(), time.process_time()
    rows = OdometryLayout("odom", "base_link").encode(st, rng.normal(size=(n, 3)), rng.normal(size=(n, 4)),
                                                      rng.normal(size=(n, 3)), rng.normal(size=(n, 3)))
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="peer")
        sid = w.register_schema(C.T_ODOMETRY, "ros2msg", C.msgdef(C.T_ODOMETRY).encode())
        cid = w.register_channel("/odometry", "cdr", sid)
        for i, t in enumerate(st.tolist()):
            w.add_message(cid, t, rows[i].tobytes(), t)
        w.finish()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"messages": n, "wall_s": round(dt, 3), "msg_per_s": round(n / dt), "msg_per_cpu_s": round(n / cpu)}


def read_odometry(path: Path) -> dict:
    from tunnelreport.replay.reader import open_log

    t0, c0 = time.perf_counter(), time.process_time()
    n = sum(1 for _ in open_log(path).messages(topics=["/odometry", "/ground_truth/odometry"]))
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"messages": n, "wall_s": round(dt, 3), "msg_per_s": round(n / dt), "msg_per_cpu_s": round(n / cpu)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--image-seconds", type=float, default=8.0)
    ap.add_argument("--odometry-seconds", type=float, default=600.0)
    ap.add_argument("--out", type=Path, default=None, help="folder for the logs (default: a temp folder)")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="mcap_write_"))
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"images": [], "odometry": []}
    image_log(out / "warmup.mcap", 1, "zstd")  # first-use costs: rosbags serialisers, OpenCV, numba
    odometry_log(out / "warmup.mcap", 20, "zstd")
    variants = (("zstd", 1), ("zstd", 3), ("lz4", 0), ("none", 0))
    for comp, lvl in variants:
        r = image_log(out / f"img_{comp}{lvl}.mcap", a.image_seconds, comp, lvl)
        res["images"].append(r)
        print(f"image log  {r['compression']:6s}: {r['payload_MB']:7.1f} MB payload -> {r['file_MB']:7.1f} MB file "
              f"in {r['wall_s']:6.2f} s = {r['MB_per_s']:6.1f} MB/s wall, {r['MB_per_cpu_s']:6.1f} MB/s cpu")
    for comp, lvl in variants:
        r = odometry_log(out / f"odo_{comp}{lvl}.mcap", a.odometry_seconds, comp, lvl)
        res["odometry"].append(r)
        print(f"bulk small {r['compression']:6s}: {r['messages']} msgs in {r['wall_s']:6.2f} s = "
              f"{r['msg_per_s']:8d} msg/s wall, {r['msg_per_cpu_s']:8d} msg/s cpu ({r['file_MB']} MB)")
    peer = peer_odometry(out / "peer.mcap", 20_000)
    res["peer_per_message"] = peer
    zstd = res["odometry"][0]["msg_per_cpu_s"]  # the writer's default, zstd level 1
    res["bulk_vs_peer_ratio"] = round(zstd / peer["msg_per_cpu_s"], 1)
    print(f"peer (rosbags serialize_cdr + mcap add_message, zstd-3): {peer['msg_per_cpu_s']} msg/s cpu; "
          f"bulk zstd-1 (default) is {res['bulk_vs_peer_ratio']}x")
    peer2 = peer_add_message(out / "peer2.mcap", 100_000)
    res["peer_bulk_cdr_add_message"] = peer2
    print(f"peer 2 (our bulk CDR + mcap add_message per message, zstd-3): {peer2['msg_per_cpu_s']} msg/s cpu")
    rd = read_odometry(out / "odo_zstd1.mcap")
    res["read_odometry"] = rd
    print(f"read odometry (our reader -> internal messages): {rd['msg_per_s']} msg/s wall, "
          f"{rd['msg_per_cpu_s']} msg/s cpu")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
