"""Planner speed: main-loop iteration, gain evaluation, depth integration vs Open3D, closed-loop real-time factor.

Protocol (issue 3, "Speed, one core"):

1. A closed-loop flight with the inspection planner (``ours``, rome-sim, d_sensed = 2.5 m, no images, null
   sink) for ``--duration`` simulated seconds; its real-time factor (simulated / wall time of the loop)
   is ``closed_loop_rtf``. The planner's own timers give ``planner_iteration_ms_median`` (one sample drawn,
   steered, collision-checked, evaluated, inserted and rewired; samples rejected before the gain are
   cheap and are included, as in the paper's loop) and the median over the iterations that evaluated a
   gain (``planner_iteration_evaluated_ms_median``).
2. On the map that flight built: ``gain_eval_us_median`` = one viewpoint's gain over all four inspection
   cameras (``InspectionGain.viewpoint``, the planner's 16 x 12 rays per camera, d_sensed = 3.5 m, the
   longest rays), at 300 positions drawn like tree nodes (1-4 m around the flown path, 1-6 m high, yaw
   along the axis), and the same for the reconstruction baseline's 12-section gain
   (``recon_gain_eval_us_median``).
3. ``integrate_640x480_ms`` / ``open3d_640x480_ms`` / ``integrate_ratio_vs_open3d``: the mapping benchmark's
   interleaved same-frame protocol (benchmarks/mapping_speed.py, reused), 640 x 480 frames at 0.2 m.

One core (OMP/NUMBA threads = 1, the process pinned to one CPU; ``TR_BENCH_ALL_CORES=1`` leaves it free, and
Open3D then uses a second thread). The machine is shared: the load average is printed with the figures.
Usage: ``.venv/bin/python benchmarks/planner_speed.py [--duration 120] [--reps 5]``; the last line is JSON.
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
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


def closed_loop(duration_s: float, map_matching: str = "on") -> tuple[dict, object, object]:
    from tunnelreport.evaluate.runner import NullSink, _load_planners
    from tunnelreport.sim.closed_loop import run_flight
    from tunnelreport.sim.world import SimConfig, build_world

    _load_planners()
    warm = SimConfig(planner="ours", d_sensed_m=2.5, duration_s=3.0, images=False, map_matching=map_matching)
    run_flight(warm, build_world(warm), NullSink())
    cfg = SimConfig(planner="ours", d_sensed_m=2.5, duration_s=duration_s, images=False, map_matching=map_matching)
    world = build_world(cfg)
    t0 = time.perf_counter()
    res = run_flight(cfg, world, NullSink())
    wall = time.perf_counter() - t0
    pl = world.planner
    it = np.asarray(pl.iter_times) * 1e3
    n_eval = len(pl.gain_times)
    out = {"closed_loop_rtf": res.duration_s / wall, "closed_loop_sim_s": res.duration_s,
           "closed_loop_wall_s": wall, "planner_iteration_ms_median": float(np.median(it)),
           "planner_iteration_ms_p90": float(np.percentile(it, 90)),
           "planner_iterations": int(it.size), "planner_iterations_evaluated": n_eval,
           "gain_eval_in_loop_us_median": res.stats.get("gain_eval_us_median"),
           "path_length_m": res.path_length_m, "collisions": res.collisions,
           "closed_loop_ms_per_sim_s": budget(res.stats, wall, res.duration_s)}
    return out, world, res


def budget(stats: dict, wall_s: float, sim_s: float) -> dict:
    """Where the closed loop's time goes, in ms of wall time per simulated second (the loop's own timers;
    ``other``: the rest of the loop, its Python and numpy glue). RTF 50 allows 20 ms in all."""
    parts = {k: stats.get(f"{k}_total_s", 0.0) for k in ("planner", "depth", "mpc_step", "coverage_mark",
                                                         "map_integrate", "range", "physics", "mapmatch")}
    parts["other"] = wall_s - sum(parts.values())
    return {k: 1e3 * v / sim_s for k, v in parts.items()}


def expand_evaluated(planner, vmap, n: int = 300) -> float:
    """Median ms of iterations that reached the gain evaluation (timed on a copy of the planner's tree)."""
    import copy
    import dataclasses

    from tunnelreport.planner.inspection import Tree

    pl = copy.deepcopy(planner)
    pl.p = dataclasses.replace(pl.p, max_nodes=10**6)

    big = Tree(n + 64)
    big.add(pl.tree.pos[0], pl.tree.yaw[0], -1, 0.0, 0.0, 0)
    pl.tree = big
    times = []
    for _ in range(n * 4):
        g0 = len(pl.gain_times)
        t0 = time.perf_counter()
        pl._expand(vmap)
        dt = time.perf_counter() - t0
        if len(pl.gain_times) > g0:
            times.append(dt)
        if len(times) >= n or pl.tree.n >= n + 32:
            break
    return float(np.median(times) * 1e3) if times else float("nan")


def gain_timing(world, res, n: int = 300, seed: int = 5) -> dict:
    from tunnelreport.planner.gain import InspectionGain, make_bundle
    from tunnelreport.planner.reconstruction import ReconstructionGain

    vmap = world.onboard_map
    rng = np.random.default_rng(seed)
    path = res.est_positions[:: max(1, len(res.est_positions) // 200)]
    base = path[rng.integers(0, len(path), n)]
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos = base + d * rng.uniform(1.0, 4.0, (n, 1))
    pos[:, 2] = np.clip(pos[:, 2], 1.0, 6.0)
    yaw = np.arctan2(np.diff(path[:, 1]).mean(), np.diff(path[:, 0]).mean())
    gain = InspectionGain(make_bundle(world.rig.visual, 16, 12, world.rig.inspection_near_m), 3.5)
    recon = ReconstructionGain()
    gain.viewpoint(vmap, pos[0], yaw)
    recon.sections(vmap, pos[0])
    # Two loops, not one alternating loop: in the planner a gain evaluation follows a steer and a collision
    # check on the same map, not the other method's 12-section gain, whose 720 rays of up to 10 m would
    # evict the map's blocks from the cache between two evaluations (that alternation measured 114-135 us
    # for ours against 95-105 us for the same calls back to back).
    tg, tr, vals = [], [], []
    for q in range(n):
        t0 = time.perf_counter()
        vals.append(gain.viewpoint(vmap, pos[q], yaw))
        tg.append(time.perf_counter() - t0)
    for q in range(n):
        t0 = time.perf_counter()
        recon.sections(vmap, pos[q])
        tr.append(time.perf_counter() - t0)
    return {"gain_eval_us_median": float(np.median(tg) * 1e6), "gain_eval_us_p90": float(np.percentile(tg, 90) * 1e6),
            "gain_rays": int(len(gain.bundle.dirs_base)), "gain_mean_voxels": float(np.mean(vals)),
            "gain_zero_share": float(np.mean(np.asarray(vals) == 0)),
            "recon_gain_eval_us_median": float(np.median(tr) * 1e6), "recon_gain_rays": int(len(recon.dirs)),
            "map_blocks": int(vmap.n_blocks)}


def integration(reps: int) -> dict:
    path = Path(__file__).with_name("mapping_speed.py")
    if not path.is_file():
        return {"integrate_640x480_ms": None, "open3d_640x480_ms": None, "integrate_ratio_vs_open3d": None}
    spec = importlib.util.spec_from_file_location("mapping_speed", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["mapping_speed"] = mod
    spec.loader.exec_module(mod)
    big = mod.bench_integration(640, 480, 525.0, reps)
    big.pop("map", None)
    return {"integrate_640x480_ms": big["ours_depth"]["median_ms"], "open3d_640x480_ms": big["vbg16"]["median_ms"],
            "integrate_ratio_vs_open3d": big["ratio_ours_depth_vs_vbg16"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds of the closed loop")
    ap.add_argument("--reps", type=int, default=5, help="integration repetitions (mapping_speed protocol)")
    ap.add_argument("--map-matching", default="on", choices=("on", "off"),
                    help="the closed loop's onboard map matching (on: the simulator's default; off: the paper's stack)")
    args = ap.parse_args()
    load0 = os.getloadavg()
    loop, world, res = closed_loop(args.duration, args.map_matching)
    print(f"closed loop: {loop['closed_loop_sim_s']:.0f} s simulated in {loop['closed_loop_wall_s']:.1f} s "
          f"(RTF {loop['closed_loop_rtf']:.2f}), {loop['planner_iterations']} iterations "
          f"({loop['planner_iterations_evaluated']} evaluated), path {loop['path_length_m']:.1f} m")
    b = loop["closed_loop_ms_per_sim_s"]
    parts = ", ".join(f"{k} {v:.1f}" for k, v in sorted(b.items(), key=lambda kv: -kv[1]))
    print(f"closed loop, ms per simulated second (RTF 50 allows 20 in all): {parts}; total {sum(b.values()):.1f}")
    loop["planner_iteration_evaluated_ms_median"] = expand_evaluated(world.planner, world.onboard_map)
    gains = gain_timing(world, res)
    print(f"iteration median {loop['planner_iteration_ms_median']:.3f} ms (all), "
          f"{loop['planner_iteration_evaluated_ms_median']:.3f} ms (evaluated); gain {gains}")
    integ = integration(args.reps)
    print(f"integration 640x480: {integ}")
    load1 = os.getloadavg()
    summary = {
        "planner_iteration_ms_median": loop["planner_iteration_ms_median"],
        "planner_iteration_evaluated_ms_median": loop["planner_iteration_evaluated_ms_median"],
        "gain_eval_us_median": gains["gain_eval_us_median"],
        "gain_eval_in_loop_us_median": loop["gain_eval_in_loop_us_median"],  # the flight's own, d_sensed 2.5 m
        "recon_gain_eval_us_median": gains["recon_gain_eval_us_median"],
        **integ,
        "closed_loop_rtf": loop["closed_loop_rtf"],
        "closed_loop_sim_s": loop["closed_loop_sim_s"],
        "closed_loop_map_matching": args.map_matching,
        "closed_loop_ms_per_sim_s": {k: round(v, 2) for k, v in loop["closed_loop_ms_per_sim_s"].items()},
        "loadavg_before": load0[0], "loadavg_after": load1[0], "cores": os.cpu_count(),
    }
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v)
                      for k, v in summary.items()}))


if __name__ == "__main__":
    main()
