"""Replay outputs: ``coverage.parquet``, ``summary.json``, Figure 11 style plots, the developed view.

Every file is written atomically (tunnelreport/atomic.py). Plots use matplotlib's Agg backend.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport.atomic import atomic_path, write_json
from tunnelreport.replay.engine import CLASS_NAMES, ReplayResult

OUTPUT_FILES = ("coverage.parquet", "summary.json", "trajectory_sensing.png", "cumulative_by_distance.png",
                "developed_gsd.png")


def coverage_frame(result: ReplayResult):
    """The per-voxel coverage table as a pandas DataFrame (class as text, cameras as names)."""
    import pandas as pd

    cols = dict(result.coverage)
    names = np.array(list(result.camera_names) + [""], dtype=object)
    df = pd.DataFrame(cols)
    df["surface_class"] = pd.Categorical([CLASS_NAMES.get(int(c), "none") for c in cols["surface_class"]],
                                         categories=["floor", "wall", "ceiling", "none"])
    for c in ("best_camera", "best_image_camera"):
        idx = np.asarray(cols[c], np.int64)
        df[c] = names[np.where(idx >= 0, idx, len(names) - 1)]
    return df


def write_outputs(result: ReplayResult, out_dir: str | Path) -> list[Path]:
    """Write all outputs into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    df = coverage_frame(result)
    p = out / "coverage.parquet"
    with atomic_path(p) as tmp:
        df.to_parquet(tmp, index=False)
    written.append(p)
    p = out / "summary.json"
    write_json(p, result.summary)
    written.append(p)
    written += _plots(result, out)
    return written


def _plots(result: ReplayResult, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cov = result.coverage
    written = []
    ds = float(result.summary.get("d_sensed_m", 2.5))
    d = np.asarray(cov["min_dist_m"], float)
    cls = np.asarray(cov["surface_class"])
    x, y = np.asarray(cov["x_m"]), np.asarray(cov["y_m"])
    lining = cls != 1
    # Figure 11a: trajectory over the map, coloured by sensing distance
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=110)
    unseen = lining & ~np.isfinite(d)
    ax.scatter(x[unseen], y[unseen], s=2, c="0.85", lw=0, label="mapped, not seen")
    seen = lining & np.isfinite(d)
    sc = ax.scatter(x[seen], y[seen], s=3, c=d[seen], cmap="viridis_r", vmin=0, vmax=max(2 * ds, 4.0), lw=0)
    fig.colorbar(sc, ax=ax, label="min sensing distance (m)")
    P = result.poses.corrected_position
    if len(P):
        ax.plot(P[:, 0], P[:, 1], "r-", lw=1.2, label="trajectory (replayed)")
    if result.poses.true_position is not None and len(result.poses.true_position):
        Pt = result.poses.true_position
        ax.plot(Pt[:, 0], Pt[:, 1], "k--", lw=0.8, label="ground truth")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Trajectory and sensing distance (sensed within {ds:g} m: {result.summary.get('sensed_pct', 0)} %)")
    ax.legend(loc="upper right", fontsize=7)
    written.append(_save(fig, out / "trajectory_sensing.png"))
    plt.close(fig)
    # Figure 11b: cumulative % by distance
    cum = np.asarray(result.summary.get("cumulative_pct_by_distance") or [[0, 0]], float)
    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=110)
    ax.plot(cum[:, 0], cum[:, 1], "o-", ms=3)
    ax.axvline(ds, color="r", ls="--", lw=0.8, label=f"d_sensed = {ds:g} m")
    ax.set_xlabel("sensing distance d (m)")
    ax.set_ylabel("observed surface seen from <= d (%)")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    written.append(_save(fig, out / "cumulative_by_distance.png"))
    plt.close(fig)
    # developed view: chainage x ring, coloured by oblique GSD
    s, u = np.asarray(cov["chainage_m"], float), np.asarray(cov["ring_m"], float)
    g = np.asarray(cov["gsd_oblique_mm"], float)
    fig, ax = plt.subplots(figsize=(11, 4), dpi=110)
    ok = np.isfinite(s) & np.isfinite(u)
    if ok.any():
        vs = float(result.summary.get("options", {}).get("voxel_size_m") or 0.2)
        s0, s1 = math.floor(np.nanmin(s[ok])), math.ceil(np.nanmax(s[ok]))
        per = float(result.tunnel.profile.perimeter) if result.tunnel is not None else float(np.nanmax(u[ok]) + vs)
        ns, nu = max(1, int((s1 - s0) / vs)), max(1, int(per / vs))
        img = np.full((nu, ns), np.nan)
        i_s = np.clip(((s[ok] - s0) / vs).astype(int), 0, ns - 1)
        i_u = np.clip((u[ok] / vs).astype(int), 0, nu - 1)
        gv = g[ok]
        # finest GSD per cell
        order = np.argsort(-np.nan_to_num(gv, nan=np.inf))
        img[i_u[order], i_s[order]] = gv[order]
        mapped = np.zeros((nu, ns), bool)
        mapped[i_u, i_s] = True
        bg = np.where(mapped, 0.85, 1.0)
        ax.imshow(bg, origin="lower", extent=(s0, s0 + ns * vs, 0, nu * vs), cmap="gray", vmin=0, vmax=1,
                  aspect="auto")
        finite = np.isfinite(img)
        vmax = float(np.nanpercentile(img[finite], 98)) if finite.any() else 1.0
        im = ax.imshow(np.ma.masked_invalid(img), origin="lower", extent=(s0, s0 + ns * vs, 0, nu * vs),
                       cmap="magma_r", vmin=0, vmax=max(vmax, 1e-3), aspect="auto")
        fig.colorbar(im, ax=ax, label="GSD, incidence-corrected (mm/px)")
        if result.tunnel is not None:
            pr = result.tunnel.profile
            ax.axhline(pr.u_crown, color="c", lw=0.6, ls=":", label="crown")
            ax.axhline(pr.lining_length, color="y", lw=0.6, ls=":", label="lining / floor")
            ax.legend(loc="upper right", fontsize=7)
    ax.set_xlabel("chainage s (m)")
    ax.set_ylabel("ring coordinate u (m)")
    ax.set_title("Developed view of the lining (grey: mapped, not seen by an inspection camera)")
    written.append(_save(fig, out / "developed_gsd.png"))
    plt.close(fig)
    return written


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    return path
