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
    flown = float(summary["duration_s"])  # a collision ends the flight early: rate on what was flown
    return {"real_time_factor": round(flown / wall, 2), "sim_flown_s": flown, "sim_collisions": summary["collisions"],
            "sim_wall_s": round(wall, 2),
            "sim_log_mb": round(size / 1e6, 2), "sim_log_mb_per_1750s": round(size / 1e6 * 1750 / max(flown, 1e-9), 1),
            "sim_timing": summary["timing"], "sim_messages": sum(summary["topics"].values())}


def bench_render() -> dict:
    """IDS camera at full resolution, 2.5 m from the right wall of rome-sim (ray casting included)."""
    from tunnelreport.geometry.tunnel import Tunnel
    from tunnelreport.rig import load_rig
    from tunnelreport.sim.defects import place_defects
    from tunnelreport.sim.render import render_image, scene_for

    tunnel = Tunnel.from_preset("rome-sim")
    defects = place_defects(tunnel, seed=0)
    scene = scene_for(tunnel, defects)
    cam = load_rig().camera("right")
    ids = load_rig().camera("front")
    T_base = np.eye(4)
    T_base[:3, 3] = [20.0, -1.0 + 0.25, 2.5]
    rng = np.random.default_rng(0)
    out = {}
    for name, c in (("ids", ids), ("basler", cam)):
        T = T_base @ c.mount.T_base_from_optical()
        render_image(tunnel, defects, c, T, 0.25, rng=rng, scene=scene)  # warm-up (JIT, scene)
        n, t0, c0 = 2, time.perf_counter(), time.process_time()
        for _ in range(n):
            render_image(tunnel, defects, c, T, 1.0, rng=rng, scene=scene)
        dt, dc = (time.perf_counter() - t0) / n, (time.process_time() - c0) / n
        mpx = c.width_px * c.height_px / 1e6
        out[f"render_{name}_mpx_per_s_wall"] = round(mpx / dt, 2)
        out[f"render_{name}_mpx_per_s_cpu"] = round(mpx / dc, 2)
    out["render_mpx_per_s"] = out["render_ids_mpx_per_s_wall"]
    return out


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
