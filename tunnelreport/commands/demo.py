"""``tunnelreport demo``: simulate a short flight in the default tunnel and run the post-flight chain."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def demo(
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder for the flight and its products.")]
    = Path("demo"),
    duration: Annotated[float, typer.Option(help="Simulated flight time (s).", min=1.0)] = 30.0,
    image_scale: Annotated[float, typer.Option(help="Image size as a fraction of full resolution.")] = 0.25,
    image_rate: Annotated[float, typer.Option(help="Image rate (Hz).")] = 5.0,
    seed: Annotated[int, typer.Option(help="Seed.")] = 0,
) -> None:
    """Simulate a short wall-following flight in rome-sim, replay it (coverage, GSD, Figure 11 plots), run
    detection into the HTML inspection report and the defect register, and write a Rerun recording."""
    from tunnelreport.commands._common import out_dir, progress
    from tunnelreport.planner.base import Limits
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    out_dir(out).mkdir(parents=True, exist_ok=True)
    flight = out / "flight.mcap"
    cfg = SimConfig(tunnel="rome-sim", planner="wall-following", duration_s=duration, seed=seed,
                    image_scale=image_scale, image_rate_hz=image_rate, limits=Limits())
    with progress() as bar:
        task = bar.add_task("simulating", total=duration)
        summary = simulate_to_log(cfg, flight, on_progress=lambda t: bar.update(task, completed=t))
    from tunnelreport.atomic import write_json

    write_json(out / "flight.summary.json", summary)
    typer.echo(f"simulated {summary['duration_s']:.0f} s, {summary['path_length_m']:.0f} m, "
               f"{summary['collisions']} collision(s), wall sensed <= 2.5 m: "
               f"{summary['wall_sensed_pct_within']['2.5']:.0f} % of the section flown")
    from tunnelreport.commands.info import info

    info(flight)
    from tunnelreport.replay.engine import ReplayOptions, replay
    from tunnelreport.replay.engine_outputs import write_outputs
    from tunnelreport.report.rerun_bridge import write_recording

    with progress() as bar:
        task = bar.add_task("replaying", total=1.0)
        result = replay(flight, ReplayOptions(), lambda t, d: bar.update(task, completed=min(1.0, t / d if d else 1)))
    replay_dir = out / "replay"
    write_outputs(result, replay_dir)  # coverage.parquet, summary.json, Figure 11 plots, developed view
    rrd = out / "coverage.rrd"
    write_recording(result, rrd, log=flight, image_stride=3)
    s = result.summary
    typer.echo(f"replay: {s['voxels_sensed']} of {s['voxels_observed']} observed surface voxels sensed within "
               f"{s['d_sensed_m']} m ({s['sensed_pct']} %)")
    from tunnelreport.commands.report import report_flight

    rep = report_flight(flight, out / "report", db=str(out / "register.sqlite"))
    typer.echo(f"flight log: {flight}\nsummary: {out / 'flight.summary.json'}\nreplay outputs: {replay_dir}\n"
               f"inspection report: {rep['report']}\n"
               f"Rerun recording: {rrd}  (open with: tunnelreport view {rrd})")
