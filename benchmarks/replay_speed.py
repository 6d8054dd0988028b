"""Replay speed: ``tunnelreport replay``'s engine on a simulated flight (depth 10 Hz, triggers 15 Hz).

A wall-following flight in rome-sim (images off, the rig's 15 Hz trigger grid) is simulated first (not
timed), then replayed in a child process (map, coverage, planner / MPC shadow, outputs excluded):
real_time_factor = flight seconds / replay wall seconds (and per CPU second of
the child, which is what a shared machine's load does not distort), peak_rss_mb = the child's peak resident
set (numba caches must be warm: a recompilation costs ~300 MB and seconds). With ``--repeat N`` each mode
runs N times, alternating, and the figures are the fastest run's (the machine is shared: single runs of the
same build vary by 10-20 %); ``*_median`` are the medians.
The reader alone: ``reader_s`` = reading every message of the log as the replay does (odometry a chunk at a
time, ``odometry_batches=True``), ``reader_one_by_one_s`` = the same messages one at a time.
The issue's target is >= 50x on one core for 1750 s; this measures the flight length given (default
120 s) and extrapolates nothing.

Run: ``.venv/bin/python benchmarks/replay_speed.py [--duration 120] [--log FILE] [--repeat 1]``. Last line is
JSON.
Pin to one core: ``taskset -c 0 ...`` with NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import json, resource, sys, time
from tunnelreport.replay.engine import ReplayOptions, replay
import tunnelreport.mapping.kernels, tunnelreport.planner.gain  # numba caches: import cost outside the timing
t0, c0 = time.perf_counter(), time.process_time()
r = replay(sys.argv[1], ReplayOptions(shadow=sys.argv[2] == "1"))
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
s = r.summary
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "duration_s": s["duration_s"], "triggers": s["triggers"],
                  "clouds": s["clouds_integrated"], "voxels_observed": s["voxels_observed"],
                  "voxels_sensed": s["voxels_sensed"], "messages": s["input"]["messages"],
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


READER = r"""
import json, sys, time
from tunnelreport.replay.reader import open_log
log = open_log(sys.argv[1])
t0 = time.perf_counter()
n = sum(1 for _ in log.messages(odometry_batches=sys.argv[2] == "1"))
print(json.dumps({"wall_s": time.perf_counter() - t0, "messages": log.stats.messages}))
"""


def child(code: str, *args: str) -> dict:
    res = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def simulate(duration: float, out: Path) -> float:
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    cfg = SimConfig(tunnel="rome-sim", planner="wall-following", duration_s=duration, images=False, seed=0,
                    depth_rate_hz=10.0)
    t0 = time.perf_counter()
    simulate_to_log(cfg, out)
    return time.perf_counter() - t0


def replay_child(log: Path, shadow: bool) -> dict:
    return child(CHILD, str(log), "1" if shadow else "0")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="simulated flight length (s)")
    ap.add_argument("--log", type=Path, default=None, help="replay this log instead of simulating one")
    ap.add_argument("--repeat", type=int, default=1, help="runs per mode (alternating); the fastest is reported")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        log = args.log or Path(d) / "flight.mcap"
        sim_wall = None
        if args.log is None:
            sim_wall = simulate(args.duration, log)
        size_mb = log.stat().st_size / 1e6
        runs: dict[str, list[dict]] = {"full": [], "bare": [], "reader": [], "reader1": []}
        for _ in range(max(1, args.repeat)):
            runs["full"].append(replay_child(log, shadow=True))
            runs["bare"].append(replay_child(log, shadow=False))
            runs["reader"].append(child(READER, str(log), "1"))
            runs["reader1"].append(child(READER, str(log), "0"))
    best = {k: min(v, key=lambda r: r["wall_s"]) for k, v in runs.items()}
    med = {k: statistics.median(r["wall_s"] for r in v) for k, v in runs.items()}
    full, bare = best["full"], best["bare"]
    out = {
        "duration_s": full["duration_s"],
        "log_mb": round(size_mb, 2),
        "sim_wall_s": None if sim_wall is None else round(sim_wall, 2),
        "replay_wall_s": round(full["wall_s"], 3),
        "real_time_factor": round(full["duration_s"] / full["wall_s"], 2),
        "real_time_factor_no_shadow": round(bare["duration_s"] / bare["wall_s"], 2),
        "replay_cpu_s": round(full["cpu_s"], 3),
        "real_time_factor_per_cpu_s": round(full["duration_s"] / full["cpu_s"], 2),
        "replay_wall_s_median": round(med["full"], 3),
        "real_time_factor_median": round(full["duration_s"] / med["full"], 2),
        "real_time_factor_no_shadow_median": round(bare["duration_s"] / med["bare"], 2),
        "repeat": max(1, args.repeat),
        "reader_s": round(best["reader"]["wall_s"], 3),
        "reader_one_by_one_s": round(best["reader1"]["wall_s"], 3),
        "peak_rss_mb": round(full["peak_rss_mb"], 1),
        "triggers": full["triggers"],
        "clouds": full["clouds"],
        "messages": full["messages"],
        "voxels_observed": full["voxels_observed"],
        "voxels_sensed": full["voxels_sensed"],
        "target_real_time_factor": 50.0,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    for k, v in out.items():
        print(f"{k:28s} {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
