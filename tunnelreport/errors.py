"""Errors that the CLI turns into one readable line and an exit code.

``BadInput`` (exit 2) is for anything the user can fix: an unknown preset, a malformed file,
a truncated log, a missing topic. Anything else escaping a command is an internal error (exit 1).
"""

from __future__ import annotations


class TunnelReportError(Exception):
    """Base class of the project's own errors."""

    exit_code = 1


class BadInput(TunnelReportError):
    """The input (file, option, preset) is wrong; the message says what and where."""

    exit_code = 2


class ConfigError(BadInput):
    """A preset or configuration file has an unknown, missing or ill-typed key."""


class LogError(BadInput):
    """A flight log is unreadable, truncated, or lacks a required topic."""
