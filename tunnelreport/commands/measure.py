"""``tunnelreport measure``: an element's length in a logged image (the paper's Table 6), two methods.

The stage is :func:`tunnelreport.gsd.flight.measure_flight` (reads the log, calls the pure core
:mod:`tunnelreport.gsd.measure`); this module is the command line and the printed row.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("measure")(measure)


def measure(
    flight: Annotated[Path, typer.Argument(help="Flight log (.mcap, .bag or a ROS 2 bag folder).")],
    image: Annotated[str | None, typer.Option(
        help="CAMERA@STAMP: the image (stamp in ns, or seconds like 31.2s). With --element NAME and no "
             "--image, the image closest to the paper's conditions is chosen.")] = None,
    element: Annotated[str, typer.Option(
        help="End pixels 'u1,v1 u2,v2' in the logged image, or the name of a reference element recorded "
             "in a simulated log ('1': 1.5 m, '2': 0.8 m).")] = "",
    reference: Annotated[float | None, typer.Option(help="True length (m), for the errors.")] = None,
    poses: Annotated[Path | None, typer.Option(
        help="Corrected base_link poses (TUM: 't x y z qx qy qz qw', t in s) replacing /odometry.")] = None,
    surface: Annotated[str, typer.Option(
        help="auto (map from the depth clouds if logged, else the tunnel model), map, or model.")] = "auto",
    tunnel: Annotated[str | None, typer.Option(
        help="Tunnel preset or TOML for --surface model (default: the log's tunnel_spec.json).")] = None,
    window: Annotated[float, typer.Option(help="Depth clouds within this many seconds of the image build "
                                              "the map.", min=0.1)] = 10.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the row as JSON.")] = False,
) -> None:
    """Measure an element in an image with the paper's method (Eq. 1) and by 3D back-projection."""
    import math

    from tunnelreport.errors import BadInput

    if not element:
        raise BadInput("--element is required: 'u1,v1 u2,v2' or a reference element name")
    if reference is not None and not (math.isfinite(reference) and reference > 0):
        raise BadInput(f"--reference must be a length > 0 m, got {reference}")
    from tunnelreport.gsd.flight import measure_flight

    res = measure_flight(flight, image=image, element=element, reference_m=reference, poses_file=poses,
                         surface=surface, tunnel=tunnel, window_s=window)
    row = res.measurement.to_dict()
    row["element"] = res.element_name
    row["surface"] = res.surface
    if json_out:
        from tunnelreport.commands._common import emit_summary

        emit_summary(row, None, True)
        return
    from rich.console import Console
    from rich.table import Table

    def f(x: float | None, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    t = Table(title=f"Element {res.element_name or ''} in {row['camera']}@{row['stamp_ns']} "
                    f"(surface: {res.surface})")
    for col in ("d_sensed (m)", "GSD (mm)", "length Eq.1 (m)", "error Eq.1", "length 3D (m)", "error 3D",
                "real (m)"):
        t.add_column(col)
    t.add_row(f(row["d_sensed_m"], ".3f"), f(row["gsd_mm"], ".3f"), f(row["length_gsd_m"], ".4f"),
              f(row["error_gsd_pct"], "+.2f") + (" %" if row["error_gsd_pct"] is not None else ""),
              f(row["length_3d_m"], ".4f"),
              f(row["error_3d_pct"], "+.2f") + (" %" if row["error_3d_pct"] is not None else ""),
              f(row["reference_m"], ".3f"))
    Console().print(t)
