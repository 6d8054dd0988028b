"""Helpers shared by the command modules (light imports only)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def emit_summary(summary: dict[str, Any], out_path: Path | None, as_json: bool) -> None:
    """Write ``summary`` to ``out_path`` (atomically) and print it as JSON when ``as_json``."""
    from tunnelreport.atomic import write_json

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
