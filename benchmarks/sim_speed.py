"""Simulator speed: the issue's targets, measured on this machine.

- real_time_factor: a wall-following flight in rome-sim (depth 10 Hz, MPC 50 Hz, images off)
  written to MCAP, simulated seconds / wall seconds (start-up included). Default 1750 s as in the
  issue; ``--duration`` shortens it for a quick look.
- render_mpx_per_s: inspection-image rendering (ray casting included), IDS camera at full resolution.
- mcap_write_mb_per_s: writing an image-heavy log (CompressedImage payloads), MB of payload per s.

Run: ``.venv/bin/python benchmarks/sim_speed.py [--duration 1750]``. The last line is JSON.
Pin to one core for the per-core figures: ``taskset -c 0 ...`` with NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_sim(duration: float) -> dict:
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    cfg = SimConfig(tunnel="rome-sim", planner="wall-following", duration_s=duration, images=False, seed=0)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "flight.mcap"
        t0 = time.perf_counter()
        summary = simulate_to_log(cfg, out)
        wall = time.perf_counter() - t0
        size = out.stat().st_size
    return {"real_time_factor": round(duration / wall, 2), "sim_wall_s": round(wall, 2),
            "sim_log_mb": round(size / 1e6, 2), "sim_log_mb_per_1750s": round(size / 1e6 * 1750 / duration, 1),
            "sim_timing": summary["timing"], "sim_messages": sum(summary["topics"].values())}


def bench_render() -> dict:
    try:
        from tunnelreport.sim import render  # noqa: F401
    except ImportError:
        return {"render_mpx_per_s": None}
    from tunnelreport.geometry.tunnel import Tunnel
    from tunnelreport.rig import load_rig
    from tunnelreport.sim.render import Renderer

    tunnel = Tunnel.from_preset("rome-sim")
    rig = load_rig()
    rend = Renderer(tunnel, seed=0)
    cam = rig.camera("front")
    T = np.eye(4)
    T[:3, :3] = cam.mount.T_base_from_optical()[:3, :3]
    T[:3, 3] = [20.0, -1.5, 4.5]
    rng = np.random.default_rng(0)
    rend.render(cam, T, np.zeros(3), rng, scale=1.0)  # warm-up (JIT, scene)
    n, t0 = 3, time.perf_counter()
    for _ in range(n):
        rend.render(cam, T, np.zeros(3), rng, scale=1.0)
    dt = (time.perf_counter() - t0) / n
    return {"render_mpx_per_s": round(cam.width_px * cam.height_px / dt / 1e6, 2)}


def bench_mcap() -> dict:
    from tunnelreport import messages as M
    from tunnelreport.replay.writer import FlightLogWriter

    rng = np.random.default_rng(0)
    payload = [rng.integers(0, 255, 250_000, dtype=np.uint8).tobytes() for _ in range(8)]  # ~JPEG-sized
    n = 400
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "img.mcap"
        t0 = time.perf_counter()
        with FlightLogWriter(out, {}, compression="zstd") as w:
            for i in range(n):
                w.write(M.Image(i * 66_666_667, "right", "mono8", data=payload[i % 8], format="jpeg",
                                frame_id="right_optical_frame", topic="/cameras/right/image_raw/compressed"))
        dt = time.perf_counter() - t0
    mb = n * 250_000 / 1e6
    return {"mcap_write_mb_per_s": round(mb / dt, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1750.0, help="simulated seconds (default 1750)")
    args = ap.parse_args()
    res = {"cpu_count": os.cpu_count(), "duration_s": args.duration}
    res.update(bench_mcap())
    res.update(bench_render())
    res.update(bench_sim(args.duration))
    for k, v in res.items():
        if k != "sim_timing":
            print(f"{k:>28}: {v}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
