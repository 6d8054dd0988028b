"""Run a simulated flight into a flight log and summarise it (the ``simulate`` command's stage)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tunnelreport import __version__
from tunnelreport.config import to_dict
from tunnelreport.sim.world import SimConfig, build_world


def simulate_to_log(cfg: SimConfig, out: Path, on_progress: Callable[[float], None] | None = None,
                    ) -> dict[str, Any]:
    """Simulate ``cfg`` and write the MCAP log to ``out`` (atomically). Returns the summary."""
    from tunnelreport.replay.writer import FlightLogWriter
    from tunnelreport.sim.closed_loop import run_flight
    from tunnelreport.sim.logsink import LogSink

    wall0 = time.perf_counter()
    world = build_world(cfg)
    config = to_dict(cfg)
    meta = {"tunnel": cfg.tunnel, "seed": str(cfg.seed), "planner": cfg.planner, "mission": cfg.mission,
            "d_sensed_m": str(cfg.d_sensed_m), "config": json.dumps(config, sort_keys=True),
            "source": "simulation", "version": __version__}
    with FlightLogWriter(out, meta, compress_images=cfg.compressed_images) as w:
        w.add_attachment("tunnel_spec.json", json.dumps(to_dict(world.tunnel.spec), indent=1).encode(),
                         "application/json")
        if world.defects is not None:
            w.add_attachment("ground_truth_defects.json", world.defects.to_json(world.tunnel).encode(),
                             "application/json")
        result = run_flight(cfg, world, LogSink(w, world.rig.rangefinder), on_progress)
        w.add_metadata("flight", {"duration_s": f"{result.duration_s:.3f}", "collisions": str(result.collisions),
                                  "events": json.dumps([e.__dict__ for e in result.events])})
    wall = time.perf_counter() - wall0
    metrics = flight_metrics(cfg, world, result)
    return {
        "log": str(out),
        "file_bytes": out.stat().st_size,
        "duration_s": round(result.duration_s, 3),
        "wall_s": round(wall, 3),
        "loop_wall_s": round(result.wall_s, 3),
        "real_time_factor": round(result.duration_s / wall, 2) if wall > 0 else None,
        "path_length_m": round(result.path_length_m, 3),
        "collisions": result.collisions,
        "events": [e.__dict__ for e in result.events],
        "topics": dict(sorted(result.topics.items())),
        **metrics,
        "final_drift_m": round(float(((result.true_positions[-1] - result.est_positions[-1]) ** 2).sum() ** 0.5), 3),
        "timing": result.stats,
        "config": config,
    }


def flight_metrics(cfg: SimConfig, world, result) -> dict[str, Any]:
    """Inspection figures of a simulated flight (issue 3's definitions; docs/metrics.md).

    - ``voxels_sensed``: occupied, non-floor voxels of the onboard map first hit by an inspection-camera
      ray from <= d_sensed (the paper's count, on the map built from drifting odometry);
    - ``voxels_sensed_true``: the same on the true surface: lining cells (voxel-sized, developed) seen from
      <= d_sensed with the true poses;
    - ``exploration_pct``: lining area (walls + ceiling) seen from <= d_sensed on the true surface, in %
      of half the lining area of the tunnel (the paper's "complete inspection = half the tunnel"),
      capped at 100;
    - ``wall_sensed_pct_within``: % of the wall area (floor and ceiling excluded, both sides) of the
      chainage section flown, seen from <= 2.5 m and <= 3.0 m (Figure 11's 67 % / 80 %).
    """
    import numpy as np

    from tunnelreport.gsd.coverage import SurfaceCoverage, cumulative_pct_by_distance, observe
    from tunnelreport.mapping.voxel_map import to_arrays

    out: dict[str, Any] = {}
    vmap = world.onboard_map
    if vmap is not None:
        a = to_arrays(vmap)
        occ = a["state"] == 2
        not_floor = a["surface_class"] != 1
        out["voxels_sensed"] = int((occ & not_floor & (a["min_dist_m"] <= cfg.d_sensed_m)).sum())
        out["voxels_occupied"] = int(occ.sum())
    tunnel = world.tunnel
    cams = world.rig.visual
    cov = SurfaceCoverage.empty(tunnel, cams, cell_m=cfg.voxel_size_m)
    if len(result.trigger_T_true):
        observe(cov, tunnel, cams, result.trigger_T_true, rays_x=24, rays_y=18)
    lining_area = tunnel.surface_area(None) - tunnel.surface_area(__import__(
        "tunnelreport.geometry.tunnel", fromlist=["Region"]).Region.FLOOR)
    lining_sensed = cov.mask("lining") & (cov.min_dist_m <= cfg.d_sensed_m)
    sensed = float((cov.cell_area_m2() * lining_sensed).sum())
    out["exploration_pct"] = round(min(100.0, 100.0 * sensed / (0.5 * lining_area)), 3)
    # the same count as voxels_sensed on the true surface (voxel-sized cells of walls + ceiling, true poses):
    # free of the duplicate voxel layers that odometry drift adds to the onboard map on every re-pass
    out["voxels_sensed_true"] = int(lining_sensed.sum())
    s_true, _, _ = tunnel.local_coordinates(result.true_positions)
    s_mid = 0.5 * (cov.s_edges[:-1] + cov.s_edges[1:])
    section = (s_mid >= max(0.0, s_true.min() - 1.0)) & (s_mid <= min(tunnel.length, s_true.max() + 1.0))
    out["wall_sensed_pct_within"] = {f"{d:.1f}": round(cov.pct_within(d, "wall", s_mask=section), 3)
                                     for d in (2.5, 3.0)}
    out["section_m"] = [round(float(s_mid[section].min()), 2), round(float(s_mid[section].max()), 2)] \
        if section.any() else None
    out["cumulative_pct_by_distance"] = cumulative_pct_by_distance(cov, "wall", s_mask=section)
    if len(result.trigger_T_true):
        err = np.linalg.norm(result.trigger_T_true[:, :3, 3] - result.trigger_T_est[:, :3, 3], axis=1)
        out["odometry_error_m"] = {"final": round(float(err[-1]), 4), "max": round(float(err.max()), 4)}
        z_true = result.trigger_T_true[:, 2, 3]
        z_corr = result.trigger_T_est[:, 2, 3]
        z_raw = z_corr - result.trigger_z_offset
        rms = lambda e: round(float(np.sqrt(np.mean(e**2))), 4)  # noqa: E731
        out["z_error_m"] = {"mode": cfg.z_correction, "raw_rms": rms(z_raw - z_true), "raw_final": round(
            float(z_raw[-1] - z_true[-1]), 4), "corrected_rms": rms(z_corr - z_true),
            "corrected_final": round(float(z_corr[-1] - z_true[-1]), 4)}
        if len(result.trigger_p_raw) == len(result.trigger_T_true):  # horizontal: the odometry's vs the onboard
            e_raw = np.linalg.norm(result.trigger_p_raw[:, :2] - result.trigger_T_true[:, :2, 3], axis=1)
            e_cor = np.linalg.norm(result.trigger_T_est[:, :2, 3] - result.trigger_T_true[:, :2, 3], axis=1)
            out["xy_error_m"] = {"map_matching": cfg.map_matching, "raw_rms": rms(e_raw),
                                 "raw_final": round(float(e_raw[-1]), 4), "corrected_rms": rms(e_cor),
                                 "corrected_final": round(float(e_cor[-1]), 4)}
    if "map_matching" in result.stats:
        out["map_matching"] = {k: (round(v, 4) if isinstance(v, float) else v)
                               for k, v in result.stats["map_matching"].items()}
    return out
