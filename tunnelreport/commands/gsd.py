"""``tunnelreport gsd``: the paper's Table 1 for a rig, from Equation 1."""

from __future__ import annotations

from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("gsd")(gsd)


def gsd(
    rig: Annotated[str, typer.Option(help="Rig preset name (paper) or a rig TOML file.")] = "paper",
    distance: Annotated[float, typer.Option(help="Observation distance d in metres (> 0).")] = 2.0,
    incidence: Annotated[
        float, typer.Option(help="Incidence angle from the surface normal, degrees (0 = fronto-parallel).")
    ] = 0.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the table as JSON instead.")] = False,
) -> None:
    """Print GSD (Equation 1) and the smallest detectable defect (2 px) for each camera of the rig."""
    import math

    from tunnelreport.errors import BadInput
    from tunnelreport.gsd.equation import table1_rows
    from tunnelreport.rig import load_rig

    if not (math.isfinite(distance) and distance > 0.0):
        raise BadInput(f"--distance must be a finite distance > 0 m, got {distance}")
    if not 0.0 <= incidence < 90.0:
        raise BadInput(f"--incidence must be in [0, 90) degrees, got {incidence}")
    rows = table1_rows(load_rig(rig), distance, math.radians(incidence))
    if json_out:
        from tunnelreport.commands._common import emit_summary

        emit_summary(rows, None, True)  # type: ignore[arg-type]
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"GSD at {distance:g} m" + (f", incidence {incidence:g} deg" if incidence else ""))
    for col in ("camera", "model", "px", "FOV (deg)", "f (mm)", "GSD (mm)", "smallest defect (mm)"):
        t.add_column(col)
    for row in rows:
        t.add_row(row["name"], row["model"], "{}x{}".format(*row["resolution_px"]),
                  "{:.1f} x {:.1f}".format(*row["fov_deg"]), f"{row['focal_length_mm']:g}",
                  f"{row['gsd_oblique_mm']:.3f}", f"{row['smallest_defect_mm']:.2f}")
    Console().print(t)

