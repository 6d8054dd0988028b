"""``tunnelreport view``: review a flight in Rerun (map by sensing distance / GSD, frusta, images, series)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer


def register(app: typer.Typer) -> None:
    app.command("view")(view)


def view(
    target: Annotated[Path, typer.Argument(
        help="A flight log (.mcap, .bag, ROS 2 bag folder), a replay output folder, or a .rrd recording.")],
    save: Annotated[Path | None, typer.Option(help="Write the recording here instead of opening the viewer.")] = None,
    log: Annotated[Path | None, typer.Option(
        help="With a replay output folder: the flight log, for the trajectory and the images.")] = None,
    image_stride: Annotated[int, typer.Option(help="Keep every n-th image per camera.", min=1)] = 1,
) -> None:
    """Build a Rerun recording and open it in the viewer (or save it: --save, or no display)."""
    import os
    import shutil
    import subprocess
    import tempfile

    from tunnelreport.errors import BadInput

    if not target.exists():
        raise BadInput(f"{target}: not found")
    if save is not None:
        from tunnelreport.commands._common import out_file

        out_file(save, "--save")
    display = sys.platform == "darwin" or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if target.suffix == ".rrd":
        with open(target, "rb") as f:
            magic = f.read(4)
        if magic not in (b"RRF2", b"RRF1", b"RRF0"):  # Rerun's file header
            raise BadInput(f"{target}: not a Rerun recording (expected an .rrd written by Rerun)")
        rrd = target
        if save is not None:
            from tunnelreport.atomic import atomic_path

            with atomic_path(save) as tmp:
                shutil.copyfile(target, tmp)
            rrd = save
    else:
        if save is not None:
            rrd = save
        elif display:
            rrd = Path(tempfile.mkdtemp(prefix="tunnelreport-view-")) / f"{target.stem or 'flight'}.rrd"
        else:
            rrd = Path.cwd() / f"{target.name.removesuffix('.mcap') or 'flight'}.rrd"
        _build(target, rrd, log, image_stride)
    if save is not None or not display:
        print(rrd)
        return
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists() and shutil.which(exe) is None:
        print(rrd)
        raise BadInput("the Rerun viewer (rerun, from rerun-sdk) is not installed; recording saved above")
    subprocess.Popen([exe, str(rrd)], start_new_session=True)
    print(rrd)


def _build(target: Path, rrd: Path, log: Path | None, image_stride: int) -> None:
    from tunnelreport.report.rerun_bridge import write_recording

    if target.is_dir() and (target / "coverage.parquet").exists():
        write_recording(_ReplayDir(target), rrd, log=log, image_stride=image_stride)
    else:
        write_recording(target, rrd, image_stride=image_stride)


class _ReplayDir:
    """A replay output folder as a (partial) replay result: coverage table and summary."""

    def __init__(self, folder: Path) -> None:
        import json

        import pandas as pd

        from tunnelreport.errors import BadInput

        try:
            df = pd.read_parquet(folder / "coverage.parquet")
        except Exception as e:  # noqa: BLE001 - any reader failure is the user's file
            raise BadInput(f"{folder / 'coverage.parquet'}: unreadable ({type(e).__name__}: {e})") from None
        self.coverage: dict[str, Any] = {c: df[c].to_numpy() for c in df.columns
                                         if df[c].dtype.kind in "fiub"}
        sp = folder / "summary.json"
        self.summary: dict[str, Any] = json.loads(sp.read_text()) if sp.exists() else {}
        self.config: dict[str, Any] = {}
        self.poses = None
        self.captures: list[Any] = []
        self.sensed_series: list[Any] = []
