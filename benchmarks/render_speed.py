"""Image rendering speed (Mpx/s per core, ray casting included).

Scene: the italy-real tunnel with seeded defects, the vehicle 2.5 m from the right wall at 2.3 m
height (the paper's Table 6 situation), moving at 0.5 m/s. Cases: IDS (front) at scale 1.0 and
0.25, Basler (right) at full resolution (12.3 Mpx), FLIR thermal. Single-core by default: numba
and OpenCV limited to one thread, Open3D casts with nthreads=1; ``--threads N`` lifts that.

Two figures per case: wall-clock Mpx/s and CPU-time Mpx/s (pixels / process CPU seconds). On a
shared machine the wall clock also counts time spent waiting for the CPU; with one thread the
CPU-time figure is the per-core throughput. The last line is JSON; ``render_mpx_per_s`` is the
CPU-time figure of the IDS at full resolution (the inspection cameras' common case).

    python benchmarks/render_speed.py [--reps 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", str(args.threads))  # before numba is imported
    import cv2
    import numpy as np

    from tunnelreport.geometry.tunnel import Tunnel
    from tunnelreport.rig import load_rig
    from tunnelreport.sim.defects import place_defects
    from tunnelreport.sim.render import RenderSettings, render_image, scene_for

    cv2.setNumThreads(args.threads)
    tunnel = Tunnel.from_preset("italy-real")
    rig = load_rig()
    defects = place_defects(tunnel, seed=2)
    scene = scene_for(tunnel, defects)
    settings = RenderSettings(o3d_threads=args.threads)
    s_ref = defects.references[0].a_su[0] + 1.0
    T_base = np.eye(4)
    T_base[:3, 3] = (s_ref, -tunnel.spec.profile.width_m / 2 + 2.5, 2.3)
    v = np.array([0.5, 0.0, 0.0])
    cases = [("front", 1.0), ("front", 0.25), ("right", 1.0), ("thermal", 1.0)]
    rows = {}
    for name, scale in cases:
        cam = rig.camera(name)
        T = T_base @ cam.mount.T_base_from_optical()
        render_image(tunnel, defects, cam, T, scale, velocity_map=v, rng=np.random.default_rng(0), settings=settings,
                     scene=scene)  # compile / warm up
        wall, cpu, stages = [], [], {}
        for r in range(args.reps):
            tm: dict = {}
            t0, c0 = time.perf_counter(), time.process_time()
            img = render_image(tunnel, defects, cam, T, scale, velocity_map=v, rng=np.random.default_rng(r),
                               settings=settings, scene=scene, timings=tm)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            for k, val in tm.items():
                stages[k] = stages.get(k, 0) + val / args.reps
        mpx = img.size / 1e6
        key = f"{name}@{scale:g}"
        rows[key] = {"mpx": round(mpx, 3), "wall_mpx_per_s": round(mpx / min(wall), 2),
                     "cpu_mpx_per_s": round(mpx / min(cpu), 2),
                     "ns_per_px": {k: (round(val / img.size * 1e9, 1) if k != "fallback_px" else None)
                                   for k, val in stages.items() if k != "fallback_px"},
                     "fallback_fraction": round(stages.get("fallback_px", 0) / img.size, 4)}
        print(f"{key:14s} {img.shape[1]}x{img.shape[0]} {mpx:6.2f} Mpx  wall {rows[key]['wall_mpx_per_s']:6.2f} Mpx/s"
              f"  cpu {rows[key]['cpu_mpx_per_s']:6.2f} Mpx/s  stages(ns/px, CPU) {rows[key]['ns_per_px']}"
              f"  fallback {rows[key]['fallback_fraction']:.3f}", flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    print(json.dumps({"render_mpx_per_s": rows["front@1"]["cpu_mpx_per_s"], "threads": args.threads,
                      "load_avg_1min": load, "cases": rows, "python": sys.version.split()[0]}))


if __name__ == "__main__":
    main()
