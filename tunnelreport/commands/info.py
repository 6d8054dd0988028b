"""``tunnelreport info``: what a flight log holds (topics, types, counts, rates, times, metadata)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer


def register(app: typer.Typer) -> None:
    app.command("info")(info)


def info(
    flight: Annotated[Path, typer.Argument(help="Flight log: .mcap, ROS 1 .bag or ROS 2 bag folder.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON instead of tables.")] = False,
    topics: Annotated[
        Path | None,
        typer.Option("--topics", help='TOML topic map: \\[topics] "/file/topic" = "/contract/topic".'),
    ] = None,
    check: Annotated[bool, typer.Option("--check", help="Also read every record (decompressing each chunk and "
                                                        "checking its CRC) and fail (exit 2) on damage, with its "
                                                        "byte offset. Without it only the index is read.")] = False,
) -> None:
    """Show the topics (type, count, rate), duration, start/end, metadata and attachments of a flight log."""
    from tunnelreport.replay.contract import load_topic_map
    from tunnelreport.replay.reader import open_log

    tmap = load_topic_map(topics) if topics is not None else None
    with open_log(flight, tmap) as log:
        summary = log_summary(log)
        if check:
            summary["check"] = check_records(log)
    if json_out:
        from tunnelreport.commands._common import emit_summary

        emit_summary(summary, None, True)
        return
    _print_tables(summary)


def check_records(log: Any) -> dict[str, Any]:
    """Read every message record of ``log`` without decoding it; LogDamageError (exit 2) on damage."""
    never = {t.name: (lambda _t: False) for t in log.topics()}
    for _ in log.messages(None, keep=never):
        pass
    return {"records_read": log.stats.thinned, "damage": None}


def log_summary(log: Any) -> dict[str, Any]:
    """The ``info`` summary of an opened :class:`~tunnelreport.replay.reader.FlightLog`."""
    dur = log.duration_s
    rows = []
    for t in log.topics():
        rows.append({
            "topic": t.name,
            "file_topic": t.file_topic,
            "type": t.type,
            "count": t.count,
            # messages per second of log span, as `mcap info` and check_log compute it
            "rate_hz": round(t.count / dur, 3) if dur > 0 else 0.0,
        })
    return {
        "path": str(log.path),
        "format": log.kind,
        "start_ns": log.start_ns,
        "end_ns": log.end_ns,
        "duration_s": round(dur, 6),
        "messages": sum(r["count"] for r in rows),
        "topics": rows,
        "metadata": log.metadata(),
        "attachments": [{"name": a.name, "media_type": a.media_type, "size": a.size} for a in log.attachments()],
    }


def _print_tables(s: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    con = Console()

    def stamp(ns: int | None) -> str:
        if ns is None:
            return "-"
        import datetime as dt

        return f"{ns / 1e9:.3f} s ({dt.datetime.fromtimestamp(ns / 1e9, dt.UTC):%Y-%m-%d %H:%M:%S} UTC)"

    con.print(f"[bold]{escape(s['path'])}[/bold]  ({s['format']}), {s['messages']} messages, "
              f"{s['duration_s']:.3f} s: {stamp(s['start_ns'])} .. {stamp(s['end_ns'])}")
    t = Table(title="Topics")
    for col, just in (("topic", "left"), ("type", "left"), ("count", "right"), ("rate (Hz)", "right")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    for r in s["topics"]:
        name = r["topic"] if r["topic"] == r["file_topic"] else f"{r['topic']} <- {r['file_topic']}"
        t.add_row(escape(name), escape(r["type"]), str(r["count"]), f"{r['rate_hz']:.2f}")
    con.print(t)
    if s["metadata"]:
        mt = Table(title="Metadata")
        mt.add_column("record")
        mt.add_column("key")
        mt.add_column("value", overflow="fold")
        for name, kv in s["metadata"].items():
            for k, v in kv.items():
                mt.add_row(escape(name), escape(k), escape(v if len(v) <= 200 else v[:200] + "..."))
        con.print(mt)
    if s["attachments"]:
        at = Table(title="Attachments")
        for col in ("name", "media type", "bytes"):
            at.add_column(col)
        for a in s["attachments"]:
            at.add_row(escape(a["name"]), escape(a["media_type"]), str(a["size"]))
        con.print(at)
    if "check" in s:
        con.print(f"checked: {s['check']['records_read']} message records read, no damage")
