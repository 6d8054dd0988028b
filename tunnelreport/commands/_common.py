"""Helpers shared by the command modules (light imports only)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

# detection options shared by ``detect`` and ``report`` (defaults: defects.cracks.CRACK_CONTRAST and
# defects.pipeline.DetectOptions.max_crack_gsd_mm; a test keeps them equal)
CrackContrast = Annotated[float, typer.Option(
    help="Share of the lining's brightness a crack's interior takes away, in (0, 1]: it sets the width of cracks "
         "narrower than a pixel (from the darkness they add). 0.88 is the simulator's; calibrate it for a real "
         "lining against a crack measured with a gauge.")]
MaxCrackGsd = Annotated[float, typer.Option(
    "--max-crack-gsd", help="Seek cracks only where an image resolves at least this finely (mm/px); coarser images "
                            "are not searched (joints and aggregate look like cracks there).")]


def check_crack_options(crack_contrast: float, max_crack_gsd: float) -> None:
    """BadInput (exit 2) naming the option, before any work."""
    from tunnelreport.errors import BadInput

    if not 0.0 < crack_contrast <= 1.0:
        raise BadInput(f"--crack-contrast must be in (0, 1], got {crack_contrast:g}")
    if not 0.0 < max_crack_gsd < math.inf:
        raise BadInput(f"--max-crack-gsd must be a finite number > 0, got {max_crack_gsd:g}")


def out_dir(path: Path, option: str = "-o") -> Path:
    """An output folder, checked before any work: BadInput (exit 2) if it exists and is not a folder."""
    from tunnelreport.errors import BadInput

    if path.exists() and not path.is_dir():
        raise BadInput(f"{option}: {path} exists and is not a folder; give a folder (new or existing)")
    return path


def out_file(path: Path, option: str = "-o") -> Path:
    """An output file, checked before any work: BadInput (exit 2) if it is an existing folder or its parent
    exists as a file."""
    from tunnelreport.errors import BadInput

    if path.is_dir():
        raise BadInput(f"{option}: {path} is a folder; give a file name")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise BadInput(f"{option}: cannot write {path}: {parent} is a file, not a folder")
            break
    return path


def finite_json(x: Any) -> Any:
    """``x`` with every non-finite float (NaN, +-inf) replaced by None, so that it is valid JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite_json(v) for v in x]
    return x


def emit_summary(summary: dict[str, Any], out_path: Path | None, as_json: bool) -> None:
    """Write ``summary`` to ``out_path`` (atomically) and print it as JSON when ``as_json``; non-finite
    numbers become null (JSON has none)."""
    from tunnelreport.atomic import write_json

    summary = finite_json(summary)
    if out_path is not None:
        write_json(out_path, summary)
    if as_json:
        from tunnelreport.atomic import _json_default

        sys.stdout.write(json.dumps(summary, indent=2, default=_json_default) + "\n")


def progress():
    """A Rich progress bar on stderr (so ``--json`` output on stdout stays clean)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=False,
    )
