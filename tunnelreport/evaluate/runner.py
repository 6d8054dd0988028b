"""One experiment run: a closed-loop flight without images, reduced to its metrics and series.

Pure apart from the optional flight log (``keep_log``): ``run_one`` builds the world, flies it into a null
sink (or the MCAP writer), and returns a plain dict — metrics of ``sim.run.flight_metrics``, the cumulative
voxels-sensed series sampled every ``series_step_s``, and the distance distribution of the voxels the
inspection cameras saw (docs/metrics.md). Every random draw comes from the run's seed, so the same spec
gives the same record in any process (the Dask-vs-pool test relies on it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# Figure 7 (c, f, i) bins: distance intervals of the observed voxels (m); the last bin is open (> 4.0 m
# cannot occur: the coverage rays stop at max(4.0, d_sensed + 0.5) m, sim/world.py and planner/gain.py).
DISTANCE_EDGES_M = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)
# "observed" for exploration_observed_pct: within the depth camera's range (Table 3: 6.0 m), the farthest a
# voxel of the onboard map can be.
OBSERVED_RANGE_M = 6.0


@dataclass(frozen=True)
class RunSpec:
    """One run of the protocol: method x d_sensed scenario x seed x duration."""

    method: str
    d_sensed: float
    seed: int
    duration_s: float
    tunnel: str = "rome-sim"
    series_step_s: float = 5.0
    drift: bool = True  # False: perfect odometry (``evaluate --no-drift``)
    map_matching: bool = False  # True: onboard scan-to-map drift correction (``evaluate --map-matching``)

    @property
    def key(self) -> str:
        """File-safe identity of the run (its result file is ``runs/<key>.json``)."""
        k = f"{self.method}__d{self.d_sensed:g}__s{self.seed}__t{self.duration_s:g}__{self.tunnel}"
        k = k if self.drift else k + "__nodrift"
        return k + "__mm" if self.map_matching else k


class NullSink:
    """Drops every window (metrics only; ``--keep-logs`` off)."""

    def write_window(self, w) -> None:
        return None


def _load_planners() -> None:
    # registered on import; base._load_builtin knows only the integrator's planners
    from tunnelreport.planner import oracle, reconstruction  # noqa: F401


def sensed_series(result, duration_s: float, step_s: float) -> tuple[list[float], list[int]]:
    """Cumulative voxels newly sensed (onboard map, per trigger) sampled at t = 0, step, ..., duration."""
    t_grid = np.arange(0.0, duration_s + 1e-9, step_s)
    if t_grid[-1] < duration_s - 1e-9:
        t_grid = np.append(t_grid, duration_s)
    if result.sensed_series:
        arr = np.asarray(result.sensed_series, dtype=np.float64)
        t = arr[:, 0] / 1e9
        cum = np.cumsum(arr[:, 1])
        idx = np.searchsorted(t, t_grid, side="right") - 1
        vals = np.where(idx >= 0, cum[np.clip(idx, 0, len(cum) - 1)], 0.0)
    else:
        vals = np.zeros_like(t_grid)
    return [round(float(x), 3) for x in t_grid], [int(v) for v in vals]


def distance_distribution(vmap, edges=DISTANCE_EDGES_M) -> list[int]:
    """Counts of occupied non-floor voxels by the minimum distance they were seen from (Figure 7c)."""
    from tunnelreport.mapping.voxel_map import to_arrays

    a = to_arrays(vmap)
    sel = (a["state"] == 2) & (a["surface_class"] != 1) & np.isfinite(a["min_dist_m"])
    d = a["min_dist_m"][sel].astype(np.float64)
    e = np.asarray(edges, float)
    counts, _ = np.histogram(d, bins=np.append(e[:-1], max(e[-1], float(d.max()) + 1e-6 if d.size else e[-1])))
    return [int(c) for c in counts]


def run_one(spec: RunSpec, log_path: str | None = None) -> dict[str, Any]:
    """Fly ``spec`` and return its record (see module docstring); ``log_path`` writes the MCAP log too."""
    from tunnelreport.sim.closed_loop import run_flight
    from tunnelreport.sim.run import flight_metrics
    from tunnelreport.sim.world import SimConfig, build_world

    _load_planners()
    wall0 = time.perf_counter()
    cfg = SimConfig(tunnel=spec.tunnel, planner=spec.method, d_sensed_m=spec.d_sensed, duration_s=spec.duration_s,
                    seed=spec.seed, images=False, map_matching="on" if spec.map_matching else "off")
    if not spec.drift:
        import dataclasses

        from tunnelreport.sim.sensors import OdometryDrift

        cfg = dataclasses.replace(cfg, drift=OdometryDrift(enabled=False))
    world = build_world(cfg)
    if log_path is None:
        result = run_flight(cfg, world, NullSink())
    else:
        result = _run_with_log(cfg, world, Path(log_path))
    metrics = flight_metrics(cfg, world, result)
    observed = exploration_observed_pct(world, result, OBSERVED_RANGE_M, cfg.voxel_size_m)
    t, cum = sensed_series(result, spec.duration_s, spec.series_step_s)
    wall = time.perf_counter() - wall0
    st = result.stats
    rec: dict[str, Any] = {
        "key": spec.key, "method": spec.method, "d_sensed": float(spec.d_sensed), "seed": int(spec.seed),
        "duration_s": float(spec.duration_s), "tunnel": spec.tunnel, "drift": bool(spec.drift),
        "map_matching": bool(spec.map_matching),
        "flown_s": round(result.duration_s, 3),
        "voxels_sensed": int(metrics.get("voxels_sensed", 0)),
        "voxels_sensed_true": int(metrics.get("voxels_sensed_true", 0)),
        "voxels_sensed_series_total": int(cum[-1]) if cum else 0,
        "exploration_pct": float(metrics["exploration_pct"]),
        "exploration_observed_pct": observed,
        "path_length_m": round(float(result.path_length_m), 3),
        "collisions": int(result.collisions),
        "odometry_error_m_final": _num((metrics.get("odometry_error_m") or {}).get("final")),
        "wall_sensed_pct_2_5": float(metrics["wall_sensed_pct_within"]["2.5"]),
        "wall_sensed_pct_3_0": float(metrics["wall_sensed_pct_within"]["3.0"]),
        "planner_iteration_ms_median": _num(st.get("planner_iteration_ms_median")),
        "gain_eval_us_median": _num(st.get("gain_eval_us_median")),
        "guard_stops": _num(st.get("guard_stops")), "guard_retreats": _num(st.get("guard_retreats")),
        "axis_rejects": _num(st.get("axis_rejects")),
        "wall_s": round(wall, 3),
        "real_time_factor": round(result.duration_s / wall, 3) if wall > 0 else None,
        "series_t_s": t, "series_voxels_sensed": cum,
        "distance_edges_m": list(DISTANCE_EDGES_M), "distance_counts": distance_distribution(world.onboard_map),
        "log": log_path,
    }
    return rec


def exploration_observed_pct(world, result, max_range_m: float, cell_m: float) -> float:
    """Lining (walls + arch) seen by an inspection camera from any distance <= ``max_range_m``, in % of half
    the lining, capped at 100 (our reading of the paper's Table 5, docs/metrics.md): true poses, true surface."""
    from tunnelreport.geometry.tunnel import Region
    from tunnelreport.gsd.coverage import SurfaceCoverage, observe

    tunnel, cams = world.tunnel, world.rig.visual
    cov = SurfaceCoverage.empty(tunnel, cams, cell_m=cell_m)
    if len(result.trigger_T_true):
        observe(cov, tunnel, cams, result.trigger_T_true, rays_x=24, rays_y=18, max_range_m=max_range_m)
    lining = tunnel.surface_area(None) - tunnel.surface_area(Region.FLOOR)
    seen = float((cov.cell_area_m2() * (cov.mask("lining") & (cov.min_dist_m <= max_range_m))).sum())
    return round(min(100.0, 100.0 * seen / (0.5 * lining)), 3)


def _num(x) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _run_with_log(cfg, world, out: Path):
    """The closed loop into an MCAP log (the same writer set-up as ``sim.run.simulate_to_log``)."""
    import json

    from tunnelreport import __version__
    from tunnelreport.config import to_dict
    from tunnelreport.replay.writer import FlightLogWriter
    from tunnelreport.sim.closed_loop import run_flight
    from tunnelreport.sim.logsink import LogSink

    meta = {"tunnel": cfg.tunnel, "seed": str(cfg.seed), "planner": cfg.planner, "mission": cfg.mission,
            "d_sensed_m": str(cfg.d_sensed_m), "config": json.dumps(to_dict(cfg), sort_keys=True),
            "source": "simulation", "version": __version__}
    out.parent.mkdir(parents=True, exist_ok=True)
    with FlightLogWriter(out, meta, compress_images=cfg.compressed_images) as w:
        w.add_attachment("tunnel_spec.json", json.dumps(to_dict(world.tunnel.spec), indent=1).encode(),
                         "application/json")
        result = run_flight(cfg, world, LogSink(w, world.rig.rangefinder))
        w.add_metadata("flight", {"duration_s": f"{result.duration_s:.3f}", "collisions": str(result.collisions),
                                  "events": json.dumps([e.__dict__ for e in result.events])})
    return result
