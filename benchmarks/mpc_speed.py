"""MPC speed: per-step CPU time, OSQP iterations, and the RTF of plant + MPC over a 1750 s flight.

Usage: ``.venv/bin/python benchmarks/mpc_speed.py [--duration 1750] [--rate 50] [--seed 0]``

1. The note's scenario (shared/notes/mpc.md 2.4: 6 m / 2 m waypoint steps with 90 deg yaw steps,
   10 s apart): median / p99 CPU time (``time.thread_time``) of ``LinearMPC.step`` and of the OSQP
   solve alone, iteration statistics.
2. A planner-like flight of ``--duration`` s: a new goal every 5 s, 1-4 m from the last (Table 3
   RRT* sample distances), inside a 160 m x 4 m x 4 m tunnel box, heading along the motion.
   RTF = simulated time / CPU time of the loop (plant + MPC + loop glue, no sensors).

Peer: the note's prototype measured 106x CPU RTF for the sparse MPC at 50 Hz (note 2.5).
The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from tunnelreport.control import closed_loop as cl
from tunnelreport.control.mpc import LinearMPC, MPCParams
from tunnelreport.control.vehicle import hover_state

NOTE_RTF_50HZ = 106.0  # shared/notes/mpc.md section 2.5, sparse OSQP @ 50 Hz, CPU-bound


def planner_like_reference(duration_s: float, seed: int, hold_s: float = 5.0):
    rng = np.random.default_rng(seed)
    n = int(np.ceil(duration_s / hold_s)) + 1
    wps = np.empty((n, 3))
    yaws = np.zeros(n)
    wps[0] = (2.0, 0.0, 2.0)
    for i in range(1, n):
        for _ in range(100):
            ang = rng.uniform(-np.pi, np.pi)
            dist = rng.uniform(1.0, 4.0)
            cand = wps[i - 1] + [dist * np.cos(ang), dist * np.sin(ang), rng.uniform(-1.0, 1.0)]
            if 0.0 <= cand[0] <= 160.0 and -2.0 <= cand[1] <= 2.0 and 1.0 <= cand[2] <= 5.0:
                break
        wps[i] = cand
        d = wps[i] - wps[i - 1]
        yaws[i] = np.arctan2(d[1], d[0])
    return cl.waypoint_reference(wps, yaws, hold_s), wps[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1750.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    mp = MPCParams(rate_hz=args.rate)

    # 1. Step timing on the note's scenario.
    mpc = LinearMPC(mp, record_timing=True)
    ref = cl.waypoint_reference(cl.NOTE_WAYPOINTS, cl.NOTE_YAWS, 10.0)
    cl.simulate(mpc, hover_state((0, 0, 1)), 2.0, ref)  # JIT warm-up
    mpc = LinearMPC(mp, record_timing=True)
    log = cl.simulate(mpc, hover_state((0, 0, 1)), 50.0, ref)
    s = mpc.stats.summary()
    print(f"note scenario @ {args.rate:g} Hz, {s['n_steps']} steps:")
    print(f"  MPC step CPU  median {s['step_cpu_us_median']:.1f} us  p99 {s['step_cpu_us_p99']:.1f} us")
    print(f"  OSQP solve    median {s['solve_cpu_us_median']:.1f} us  p99 {s['solve_cpu_us_p99']:.1f} us")
    print(
        f"  iterations    median {s['iter_median']:.0f}  p99 {s['iter_p99']:.0f}  max {s['iter_max']}"
        f"  capped {s['n_max_iter']}  fallbacks {s['n_fallbacks']}"
    )
    speed = np.linalg.norm(log.state[:, 3:5], axis=1).max()
    print(f"  max speed {speed:.3f} m/s, max |a_xy| {np.linalg.norm(log.accel[:, :2], axis=1).max():.3f} m/s^2")

    # 2. Long planner-like flight.
    ref_long, p0 = planner_like_reference(args.duration, args.seed)
    mpc = LinearMPC(mp, record_timing=True)
    w0, c0 = time.perf_counter(), time.thread_time()
    log = cl.simulate(mpc, hover_state(p0), args.duration, ref_long)
    cpu = time.thread_time() - c0
    wall = time.perf_counter() - w0
    st = mpc.stats.summary()
    rtf_cpu = args.duration / cpu
    rtf_wall = args.duration / wall
    err = np.linalg.norm(log.state[:, :3] - log.ref_p, axis=1)
    print(
        f"{args.duration:g} s flight @ {args.rate:g} Hz ({st['n_steps']} steps): CPU {cpu:.1f} s -> RTF {rtf_cpu:.0f}x"
        f" (wall {wall:.1f} s -> {rtf_wall:.0f}x); per tick {cpu / st['n_steps'] * 1e6:.0f} us CPU"
    )
    print(
        f"  iterations median {st['iter_median']:.0f} mean {np.mean(mpc.stats.iterations):.1f}"
        f" p99 {st['iter_p99']:.0f}; capped {st['n_max_iter']}, fallbacks {st['n_fallbacks']}"
    )
    print(
        f"  MPC step CPU median {st['step_cpu_us_median']:.1f} us p99 {st['step_cpu_us_p99']:.1f} us;"
        f" OSQP solve median {st['solve_cpu_us_median']:.1f} us"
    )
    load = os.getloadavg()[0]
    print(f"  load average {load:.1f} on {os.cpu_count()} CPUs (CPU times inflate on a shared, loaded box)")
    print(f"  peer: note prototype {NOTE_RTF_50HZ:.0f}x CPU at 50 Hz -> ratio {rtf_cpu / NOTE_RTF_50HZ:.2f}")
    out = {
        "rate_hz": args.rate,
        "step_cpu_us_median": round(s["step_cpu_us_median"], 1),
        "step_cpu_us_p99": round(s["step_cpu_us_p99"], 1),
        "solve_cpu_us_median": round(s["solve_cpu_us_median"], 1),
        "solve_cpu_us_p99": round(s["solve_cpu_us_p99"], 1),
        "iter_median": s["iter_median"],
        "iter_p99": s["iter_p99"],
        "long_duration_s": args.duration,
        "long_cpu_s": round(cpu, 2),
        "long_rtf_cpu": round(rtf_cpu, 1),
        "long_rtf_wall": round(rtf_wall, 1),
        "long_iter_mean": round(float(np.mean(mpc.stats.iterations)), 2),
        "long_step_cpu_us_median": round(st["step_cpu_us_median"], 1),
        "long_step_cpu_us_p99": round(st["step_cpu_us_p99"], 1),
        "long_fallbacks": st["n_fallbacks"],
        "long_max_iter": st["n_max_iter"],
        "long_max_speed_m_s": round(float(np.linalg.norm(log.state[:, 3:5], axis=1).max()), 3),
        "long_median_tracking_error_m": round(float(np.median(err)), 3),
        "peer_note_rtf_cpu": NOTE_RTF_50HZ,
        "ratio_vs_note": round(rtf_cpu / NOTE_RTF_50HZ, 2),
        "load_average": round(load, 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
