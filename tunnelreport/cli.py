"""The ``tunnelreport`` command line. Thin: each command lives in ``tunnelreport/commands/<name>.py``
with a ``register(app)`` function whose module imports only Typer and the standard library at top
level, so ``tunnelreport --help`` stays instant; heavy imports happen inside command bodies.

Known errors (:class:`tunnelreport.errors.BadInput`) become one line on stderr and exit code 2;
anything else is an internal error: one line, exit code 1 (``TUNNELREPORT_DEBUG=1`` shows the
traceback).
"""

from __future__ import annotations

import importlib
import os
import sys

import typer

app = typer.Typer(
    name="tunnelreport",
    help="Offline toolkit for drone inspection of tunnels: simulate, replay, measure, reconstruct, "
    "detect and report.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# One module per command group; each defines register(app).
COMMAND_MODULES = ("gsd", "simulate", "sysid", "info", "detect", "evaluate", "demo", "reconstruct", "measure",
                   "replay", "view", "mosaic", "report")

for _name in COMMAND_MODULES:
    importlib.import_module(f"tunnelreport.commands.{_name}").register(app)


@app.callback()
def _root() -> None:
    """Offline toolkit for drone inspection of tunnels."""


def main() -> None:
    """Console entry point. Usage errors are Click's (exit 2); ours are one line each."""
    from tunnelreport.errors import TunnelReportError

    try:
        app()  # standalone: Click prints usage errors and exits 2 itself
    except TunnelReportError as e:
        print(f"tunnelreport: error: {e}", file=sys.stderr)
        if os.environ.get("TUNNELREPORT_DEBUG"):
            raise
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        print("tunnelreport: interrupted; finished outputs were kept", file=sys.stderr)
        sys.exit(130)
    except Exception as e:
        print(f"tunnelreport: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        if os.environ.get("TUNNELREPORT_DEBUG"):
            raise
        sys.exit(1)


if __name__ == "__main__":
    main()
