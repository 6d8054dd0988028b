"""``tunnelreport sysid``: fit the inner loops' first-order models (paper's Table 2) from a flight log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("sysid")(sysid)


def sysid(
    flight: Annotated[Path, typer.Argument(help="Flight log: MCAP, ROS 1 .bag or ROS 2 bag folder.")],
    topics: Annotated[Path | None, typer.Option(help="TOML file mapping this log's topic names to ours.")] = None,
    start: Annotated[float | None, typer.Option(help="Use the log from this many seconds after its start.")]
    = None,
    end: Annotated[float | None, typer.Option(help="... up to this many seconds after its start.")] = None,
    odometry_topic: Annotated[str, typer.Option(help="Odometry topic whose attitude, yaw rate and vertical "
                                                "velocity are the responses.")] = "/odometry",
    json_out: Annotated[bool, typer.Option("--json", help="Print the fit as JSON.")] = False,
) -> None:
    """Fit k and tau of H(s) = k / (tau s + 1) for roll, pitch, yaw rate and vertical velocity.

    Commands come from /control/command (roll, pitch, yaw rate, vertical velocity references), the
    responses from odometry. Any flight works; an identification flight (simulate --planner sysid)
    excites every axis and gives the tightest fit.
    """
    import numpy as np

    from tunnelreport import messages as M
    from tunnelreport.commands._common import emit_summary
    from tunnelreport.control.sysid import AXES, fit_first_order, responses_from_odometry
    from tunnelreport.errors import BadInput
    from tunnelreport.replay.contract import load_topic_map
    from tunnelreport.replay.reader import open_log

    tmap = load_topic_map(topics) if topics else None
    with open_log(flight, tmap) as log:
        log.require_topics([odometry_topic, "/control/command"])
        t0 = log.start_ns or 0
        lo = None if start is None else t0 + int(start * 1e9)
        hi = None if end is None else t0 + int(end * 1e9)
        ot, oq, ov, ow, ct, cc = [], [], [], [], [], []
        for _, msg in log.messages([odometry_topic, "/control/command"], lo, hi):
            if isinstance(msg, M.Odometry):
                ot.append(msg.stamp_ns)
                oq.append(msg.quat_xyzw)
                ov.append(msg.linear_velocity)
                ow.append(msg.angular_velocity)
            elif isinstance(msg, M.AttitudeCommand):
                ct.append(msg.stamp_ns)
                cc.append((msg.roll_rad, msg.pitch_rad, msg.yaw_rate_rad_s, msg.vertical_velocity_m_s))
    if len(ot) < 20 or len(ct) < 20:
        raise BadInput(f"{flight}: need at least 20 odometry and 20 command messages, got {len(ot)} and {len(ct)}")
    t = (np.asarray(ot) - ot[0]) / 1e9
    tc = (np.asarray(ct) - ot[0]) / 1e9
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    resp = responses_from_odometry(np.asarray(oq)[order][keep], np.asarray(ov)[order][keep],
                                   np.asarray(ow)[order][keep])
    t = t[keep]
    cmd = np.asarray(cc)
    table2 = {"roll": (1.097, 0.144), "pitch": (0.715, 0.088), "yaw_rate": (0.988, 0.172),
              "vertical_velocity": (0.756, 0.184)}
    result: dict = {"log": str(flight), "samples": int(t.size), "axes": {}}
    for i, axis in enumerate(AXES):
        if np.ptp(cmd[:, i]) == 0:
            result["axes"][axis] = {"k": None, "tau": None, "note": "command never changes: not excited"}
            continue
        k, tau, rmse = fit_first_order(t, cmd[:, i], resp[axis], t_cmd=tc)
        pk, pt = table2[axis]
        result["axes"][axis] = {"k": round(k, 4), "tau": round(tau, 4), "fit_rmse": round(rmse, 5),
                                "paper_k": pk, "paper_tau": pt, "k_error_pct": round(100 * (k - pk) / pk, 2),
                                "tau_error_pct": round(100 * (tau - pt) / pt, 2)}
    # per-axis figures at the top level too, as the contract asks (`roll`: {k, tau}, ...)
    for axis in AXES:
        result[axis] = {"k": result["axes"][axis]["k"], "tau": result["axes"][axis]["tau"]}
    if json_out:
        emit_summary(result, None, True)
        return
    from rich.console import Console
    from rich.table import Table

    tb = Table(title=f"First-order fits H(s) = k/(tau s + 1) from {flight.name}")
    for c in ("axis", "k", "tau (s)", "paper k", "paper tau", "k err %", "tau err %", "rmse"):
        tb.add_column(c)
    for axis, r in result["axes"].items():
        if r["k"] is None:
            tb.add_row(axis, "-", "-", "", "", "", "", r["note"])
            continue
        tb.add_row(axis, f"{r['k']:.3f}", f"{r['tau']:.3f}", f"{r['paper_k']}", f"{r['paper_tau']}",
                   f"{r['k_error_pct']:+.1f}", f"{r['tau_error_pct']:+.1f}", f"{r['fit_rmse']:.4f}")
    Console().print(tb)
