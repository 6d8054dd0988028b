"""``tunnelreport evaluate``: the paper's simulation experiments (Figure 7, Table 5) over methods x scenarios."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate)


def _floats(text: str, what: str) -> tuple[float, ...]:
    from tunnelreport.errors import BadInput

    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise BadInput(f"{what} must be comma-separated numbers, got '{text}'") from None
    if not vals:
        raise BadInput(f"{what} is empty")
    return vals


def evaluate(
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder (runs/, results.parquet/.csv, "
                                      "figure7.png, table5.txt, summary.json).")] = Path("evaluation"),
    methods: Annotated[str, typer.Option(help="Comma-separated planners: ours, wall-following, "
                                         "reconstruction, oracle.")] = "ours,wall-following,reconstruction",
    d_sensed: Annotated[str, typer.Option("--d-sensed", help="Comma-separated scenarios (m): 1.5 (I), 2.5 (II), "
                                          "3.5 (III).")] = "1.5,2.5,3.5",
    runs: Annotated[int, typer.Option(help="Runs (seeds) per method and scenario; the paper: 10.", min=1)] = 10,
    duration: Annotated[float, typer.Option(help="Flight time per run (s); the paper: 1750.", min=0.1)] = 1750.0,
    seed: Annotated[int, typer.Option(help="First seed; runs use seed, seed+1, ...")] = 0,
    tunnel: Annotated[str, typer.Option(help="Tunnel preset or TOML file.")] = "rome-sim",
    oracle_runs: Annotated[int, typer.Option(help="Oracle runs per scenario for oracle_ratio when 'oracle' is "
                                             "not among --methods (0: none).", min=0)] = 1,
    workers: Annotated[int | None, typer.Option(help="Start a local Dask cluster with N worker processes.",
                                                min=1)] = None,
    scheduler: Annotated[str | None, typer.Option(help="Run on an existing Dask scheduler, e.g. "
                                                  "tcp://HOST:8786 (the output folder must be shared for "
                                                  "--keep-logs).")] = None,
    processes: Annotated[int | None, typer.Option(help="Local process pool size (default: the cores).",
                                                  min=1)] = None,
    keep_logs: Annotated[bool, typer.Option("--keep-logs", help="Also write each run's MCAP flight log to "
                                            "DIR/logs/.")] = False,
    drift: Annotated[bool, typer.Option("--drift/--no-drift", help="The simulator's T265-like odometry drift "
                                        "(default), or perfect odometry: the paper's simulation section names no "
                                        "localisation error. Runs are kept apart by their key (__nodrift).")]
    = True,
    map_matching: Annotated[bool, typer.Option("--map-matching/--no-map-matching", help="Fly every method but the "
                                               "oracle with the onboard scan-to-map drift correction (default: each "
                                               "depth cloud matched against the map corrects x, y and yaw; "
                                               "localization/mapmatch.py), or without it (the paper's stack). Runs "
                                               "are kept apart by their key (__mm).")]
    = True,
    plots: Annotated[bool, typer.Option("--plots/--no-plots", help="Draw figure7.png.")] = True,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Run the simulation protocol (skipping finished runs) and write tables, Figure 7 and Table 5."""
    import dataclasses

    from tunnelreport.commands._common import emit_summary, out_dir, progress
    from tunnelreport.errors import BadInput
    from tunnelreport.evaluate.experiment import Protocol, collect, connect, execute, pending, plan_runs
    from tunnelreport.evaluate.report import format_table5, write_outputs

    out_dir(out)
    if workers is not None and scheduler is not None:
        raise BadInput("--workers and --scheduler are exclusive: --workers starts a local cluster")
    proto = Protocol(methods=tuple(m.strip() for m in methods.split(",") if m.strip()),
                     d_sensed=_floats(d_sensed, "--d-sensed"), runs=runs, duration_s=duration, first_seed=seed,
                     tunnel=tunnel, oracle_runs=oracle_runs, drift=drift,
                     map_matching=map_matching)
    specs = plan_runs(proto)
    todo = pending(specs, out)
    if scheduler is not None:  # fail early (exit 2) before anything is started
        connect(scheduler).close()
    failures: list[str] = []
    with progress() as bar:
        task = bar.add_task(f"{len(todo)} runs ({len(specs) - len(todo)} already done)", total=len(todo))

        def on_done(spec, rec):
            bar.update(task, advance=1, description=f"{spec.key}: {rec['voxels_sensed']} voxels")

        failures = execute(todo, out, workers=workers, scheduler=scheduler, processes=processes,
                           keep_logs=keep_logs, on_done=on_done)
    recs = collect(out, specs)
    summary = write_outputs(out, recs, dataclasses.asdict(proto) | {"skipped": len(specs) - len(todo)},
                            failures, plots)
    emit_summary(summary, None, json_out)
    if not json_out:
        typer.echo(format_table5(summary["table5"]))
        typer.echo(f"wrote {out}/summary.json ({len(recs)} of {len(specs)} runs)")
    for f in failures:
        typer.echo(f"failed: {f}", err=True)
    if failures:
        raise typer.Exit(1)
