"""``tunnelreport report FLIGHT -o DIR``: replay, (optional) reconstruction, detection, register -> report.html."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from tunnelreport.commands._common import CrackContrast, MaxCrackGsd


def register(app: typer.Typer) -> None:
    app.command("report")(report)


def report(
    flight: Annotated[Path, typer.Argument(help="Flight log (.mcap, ROS 1 .bag or ROS 2 bag folder).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output directory (report.html, exports, summary.json, "
                                                          "replay/, detect/).")],
    db: Annotated[str, typer.Option("--db", help="Defect register: a SQLite path or any SQLAlchemy URL.")
                  ] = "register.sqlite",
    reconstruct: Annotated[bool, typer.Option("--reconstruct/--no-reconstruct",
                                              help="Also run the photogrammetric reconstruction (slow: minutes; off "
                                                   "by default).")] = False,
    tunnel: Annotated[str | None, typer.Option(help="Tunnel preset / TOML (default: the log's attachment).")] = None,
    method: Annotated[str, typer.Option(help="Crack method: auto, classical or learned.")] = "auto",
    crack_contrast: CrackContrast = 0.88,
    max_crack_gsd: MaxCrackGsd = 5.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Run the whole chain on a flight and write a self-contained DIR/report.html (+ defects.csv / .geojson)."""
    from tunnelreport.commands._common import check_crack_options, emit_summary, out_dir, progress
    from tunnelreport.defects.pipeline import DetectOptions

    check_crack_options(crack_contrast, max_crack_gsd)
    opt = DetectOptions(method=method, crack_contrast=crack_contrast, max_crack_gsd_mm=max_crack_gsd)
    with progress() as bar:
        task = bar.add_task("replay", total=1.0)

        def stage(name: str, frac: float) -> None:
            bar.update(task, description=name, completed=frac)

        summary = report_flight(flight, out_dir(out), db=db, reconstruct=reconstruct, tunnel=tunnel, method=method,
                                detect_options=opt, progress=stage)
    emit_summary(summary, out / "summary.json", json_out)  # type: ignore[arg-type]
    if not json_out:
        print(f"report: {summary['report']}")


def report_flight(flight: str | Path, out: str | Path, db: str | None = "register.sqlite", reconstruct: bool = False,
                  tunnel: str | None = None, method: str = "auto", replay_shadow: bool = False,
                  detect_options: Any = None, progress: Any = None) -> dict[str, Any]:
    """The ``report`` chain as a function; returns a summary (paths, counts, changes). ``db=None``: no register.
    ``progress(stage, fraction)`` is told the stage running (replay, reconstruct, detect) and how far it is."""
    from tunnelreport.defects.pipeline import DetectOptions, detect_flight
    from tunnelreport.replay.engine import ReplayOptions, replay
    from tunnelreport.replay.engine_outputs import write_outputs
    from tunnelreport.report.html import PLOT_TITLES, render_report, write_report

    def tell(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    flight, out = Path(flight), Path(out)
    opt = detect_options or DetectOptions(method=method)  # (checks the method before any work)
    out.mkdir(parents=True, exist_ok=True)
    warnings: list[str] = []
    res = replay(flight, ReplayOptions(tunnel=tunnel, shadow=replay_shadow, allow_partial=True),
                 lambda t, d: tell("replay", t / d if d > 0 else 1.0))
    write_outputs(res, out / "replay")
    plots = {n: (out / "replay" / n).read_bytes() for n in PLOT_TITLES if (out / "replay" / n).exists()}
    rec_note = "not run (--no-reconstruct, the default: it takes minutes)"
    if reconstruct:
        try:
            from tunnelreport.photogrammetry.pipeline import reconstruct as run_reconstruct

            tell("reconstruct", 0.0)
            rs = run_reconstruct(flight, out / "reconstruction")
            rec_note = f"written to reconstruction/ ({_short(rs)})"
        except Exception as e:  # noqa: BLE001 - the report still stands without the model
            rec_note = f"failed: {e}"
            warnings.append(f"reconstruction failed: {e}")
    det = detect_flight(flight, out / "detect", opt, lambda k, n: tell("detect", k / n if n else 1.0))
    defects = det.pop("_defects")
    tname = det.get("tunnel") or (res.tunnel.spec.name if res.tunnel is not None else "unknown tunnel")
    thumbs = {}
    for r, d in zip(det["defects"], defects, strict=True):
        thumbs[int(r["id"])] = (d.best.extra.get("crop_png"), d.best.extra.get("thermal_png"))
    changes = None
    previous = False
    if db:
        from tunnelreport.defects.register import Observed, Register, coverage_lookup

        reg = Register(db)
        try:
            previous = bool(reg.inspections(tname))
            cov = res.coverage
            covered = coverage_lookup(cov["chainage_m"], cov["ring_m"], cov["sensed"]) if len(cov.get(
                "chainage_m", [])) else (lambda s, u: False)
            obs = [Observed(r["type"], r["chainage_m"], r["ring_m"], r["length_mm"], r["width_mm"], r["area_m2"],
                            r["severity"], r["source_image"]) for r in det["defects"]]
            _, ch = reg.record_inspection(tname, str(flight), obs, covered)
            changes = [c.to_dict() for c in ch]
        finally:
            reg.close()
    gsd_rows = gsd_table(res.rig, res.summary.get("d_sensed_m") or 2.0)
    html = render_report(tunnel=tname, flight=str(flight), detect=det, replay=res.summary, plots=plots,
                         gsd_rows=gsd_rows, gsd_distance_m=res.summary.get("d_sensed_m") or 2.0, changes=changes,
                         previous=previous, thumbnails=thumbs, reconstruction=rec_note, warnings=warnings)
    paths = write_report(out, html, det["defects"], tname)
    n_status: dict[str, int] = {}
    for c in changes or []:
        n_status[c["status"]] = n_status.get(c["status"], 0) + 1
    return {"report": str(paths["html"]), "csv": str(paths["csv"]), "geojson": str(paths["geojson"]),
            "tunnel": tname, "images_present": det["images_present"], "counts": det["counts"],
            "changes": n_status, "evaluation": det.get("evaluation"), "reconstruction": rec_note}


def gsd_table(rig: Any, distance_m: float) -> list[dict[str, Any]]:
    """The rows of ``tunnelreport gsd --json`` for a rig at ``distance_m`` (fronto-parallel)."""
    from tunnelreport.gsd.equation import table1_rows
    from tunnelreport.rig import load_rig

    return table1_rows(rig or load_rig("paper"), distance_m)


def _short(x: Any) -> str:
    if isinstance(x, dict):
        return ", ".join(f"{k}={v}" for k, v in list(x.items())[:4] if not isinstance(v, (dict, list)))
    return type(x).__name__
