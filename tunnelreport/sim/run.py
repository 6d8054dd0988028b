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
            w.add_attachment("ground_truth_defects.json", world.defects.to_json().encode(), "application/json")
        result = run_flight(cfg, world, LogSink(w, world.rig.rangefinder), on_progress)
        w.add_metadata("flight", {"duration_s": f"{result.duration_s:.3f}", "collisions": str(result.collisions),
                                  "events": json.dumps([e.__dict__ for e in result.events])})
    wall = time.perf_counter() - wall0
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
        "final_drift_m": round(float(((result.true_positions[-1] - result.est_positions[-1]) ** 2).sum() ** 0.5), 3),
        "timing": result.stats,
        "config": config,
    }
