"""``tunnelreport mosaic``: the developed-view lining mosaic (chainage x ring) of a reconstruction."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("mosaic")(mosaic)


def _range(text: str, name: str) -> tuple[float, float] | None:
    from tunnelreport.errors import BadInput

    if not text:
        return None
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise BadInput(f"--{name} must look like 10.0,25.0, got '{text}'") from None
    if not b > a:
        raise BadInput(f"--{name}: the second value must exceed the first, got '{text}'")
    return a, b


def mosaic(
    reconstruction: Annotated[Path, typer.Argument(help="Output folder of `tunnelreport reconstruct`.")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder for tiles and georeference.json.")]
    = Path("mosaic"),
    gsd: Annotated[float, typer.Option(help="Cell size in mm (0: the best GSD the reconstruction achieved).",
                                       min=0.0)] = 0.0,
    chainage: Annotated[str, typer.Option(help="Chainage range s0,s1 in m (empty: the flown section +- 2 m).")]
    = "",
    ring: Annotated[str, typer.Option(help="Ring range u0,u1 in m (empty: the whole lining, floor excluded).")]
    = "",
    poses: Annotated[str, typer.Option(help="auto, corrected (the sfm trajectory), odometry or ground_truth.")]
    = "auto",
    tunnel: Annotated[str, typer.Option(help="Tunnel preset or TOML file (empty: the log's tunnel_spec.json).")]
    = "",
    tile: Annotated[int, typer.Option(help="Tile edge in pixels.", min=64)] = 1024,
    json_out: Annotated[bool, typer.Option("--json", help="Print the georeference as JSON.")] = False,
) -> None:
    """Project the images onto the tunnel model unrolled to chainage x ring: tiled PNGs (visual, thermal) + JSON."""
    from tunnelreport.commands._common import emit_summary, out_dir
    from tunnelreport.photogrammetry.mosaic import MosaicOptions, mosaic_from_reconstruction

    out_dir(out)
    tun = None
    if tunnel:
        from tunnelreport.geometry.tunnel import Tunnel

        tun = Tunnel.from_preset(tunnel)
    opts = MosaicOptions(gsd_mm=gsd or None, s_range_m=_range(chainage, "chainage"), u_range_m=_range(ring, "ring"),
                         tile_px=tile)
    geo = mosaic_from_reconstruction(reconstruction, out, opts, tunnel=tun, pose_source=poses)
    emit_summary(geo, None, json_out)
    if not json_out:
        layers = ", ".join(f"{k} ({len(v['tiles'])} tiles, {v['covered_pct']} % covered)"
                           for k, v in geo["layers"].items())
        typer.echo(f"wrote {out}: {geo['cols']} x {geo['rows']} cells at {geo['gsd_mm']:g} mm; {layers}")
