"""``tunnelreport replay``: a flight log through the onboard stack -> per-voxel coverage, GSD, plots."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("replay")(replay_cmd)


def replay_cmd(
    flight: Annotated[Path, typer.Argument(help="Flight log: .mcap, ROS 1 .bag or a ROS 2 bag folder.")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder (coverage.parquet, summary.json, "
                                      "plots).")] = Path("replay"),
    d_sensed: Annotated[float | None, typer.Option(help="Desired sensing distance (m); default: the log's.")]
    = None,
    tunnel: Annotated[str | None, typer.Option(help="Tunnel preset or TOML; default: the log's tunnel_spec.json. "
                                               "Needed for coverage of logs without a depth topic.")] = None,
    topics: Annotated[Path | None, typer.Option(help="TOML \\[topics] map of file topic -> contract topic.")]
    = None,
    poses: Annotated[Path | None, typer.Option(help="Corrected poses (TUM: t x y z qx qy qz qw) replacing "
                                               "/odometry.")] = None,
    z_correction: Annotated[str, typer.Option(help="Drift correction of z: auto (what the simulator ran, as "
                                              "recorded in the log; else off), off, range (downward rangefinder, "
                                              "flat floor) or apriltag (floor tags).")] = "auto",
    lateral_correction: Annotated[str, typer.Option(help="Drift correction across the tunnel: off, or model "
                                                    "(each depth frame fitted to the tunnel model, --tunnel or "
                                                    "the log's; only as good as the model).")] = "off",
    map_matching: Annotated[str, typer.Option(help="Drift correction in x, y and yaw by matching each depth cloud "
                                              "against the map built so far: auto (what the simulator ran, as "
                                              "recorded in the log; else off), on or off.")] = "auto",
    allow_partial: Annotated[bool, typer.Option("--allow-partial", help="A damaged log is not an error "
                                                "(outputs cover what was readable).")] = False,
    no_shadow: Annotated[bool, typer.Option("--no-shadow", help="Skip the planner / MPC shadow re-runs.")]
    = False,
    shadow_every: Annotated[float, typer.Option(help="Planner shadow period (s). 0: re-run the planner at every "
                                                "logged decision (every 5 s in a log without decisions), which "
                                                "keeps its state as the onboard planner's; > 0: at the first "
                                                "decision at or after each multiple, cheaper, but the shadow's "
                                                "state then drifts from the onboard one.")] = 0.0,
    rerun: Annotated[Path | None, typer.Option(help="Also write a Rerun recording (.rrd).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Rebuild the map, per-voxel coverage and GSD of a flight; write coverage.parquet, summary.json, plots."""
    import sys

    from tunnelreport.commands._common import emit_summary, out_dir, out_file, progress
    from tunnelreport.errors import BadInput
    from tunnelreport.replay.contract import load_topic_map

    out_dir(out)
    if rerun is not None:
        out_file(rerun, "--rerun")
    from tunnelreport.replay.engine import DAMAGE_WARNING, ReplayOptions, replay
    from tunnelreport.replay.engine_outputs import write_outputs

    write_recording = None
    if rerun is not None:
        try:
            from tunnelreport.report.rerun_bridge import write_recording
        except ImportError:
            raise BadInput("Rerun export not available yet (tunnelreport.report.rerun_bridge)") from None
    opts = ReplayOptions(d_sensed_m=d_sensed, tunnel=tunnel,
                         topics_map=load_topic_map(topics) if topics is not None else None,
                         poses_file=str(poses) if poses is not None else None,
                         z_correction=z_correction,  # type: ignore[arg-type]
                         lateral_correction=lateral_correction,  # type: ignore[arg-type]
                         map_matching=map_matching,  # type: ignore[arg-type]
                         allow_partial=allow_partial, shadow=not no_shadow, shadow_planner_every_s=shadow_every)
    with progress() as bar:
        task = bar.add_task(f"replay {flight.name}", total=1.0)

        def on_progress(t_s: float, dur_s: float) -> None:
            bar.update(task, completed=min(1.0, t_s / dur_s if dur_s > 0 else 1.0))

        result = replay(flight, opts, on_progress)
    written = write_outputs(result, out)
    if write_recording is not None:
        write_recording(result, rerun, log=flight)  # the log lets the recording carry the images
        written.append(rerun)
    result.summary["outputs"] = [str(p) for p in written]
    emit_summary(result.summary, out / "summary.json", json_out)
    fatal = result.damage is not None and not allow_partial
    for w in result.summary.get("warnings", []):
        if fatal and w in (str(result.damage), DAMAGE_WARNING):
            continue  # said once, by the error below
        print(f"tunnelreport: warning: {w}", file=sys.stderr)
    if not json_out:
        s = result.summary
        print(f"{flight}: {s['duration_s']} s, {s['path_length_m']} m; {s['voxels_sensed']} of "
              f"{s['voxels_observed']} observed surface voxels sensed within {s['d_sensed_m']} m "
              f"({s['sensed_pct']} %); replay {s['real_time_factor']}x real time -> {out}")
    if fatal:
        from tunnelreport.replay.reader import LogDamageError

        d = result.damage
        raise LogDamageError(d.path, d.offset, d.last_good_ns, d.what,
                             f"the outputs in {out} cover the flight up to it (--allow-partial accepts this)")
