"""Outputs of ``evaluate``: Parquet + CSV tables, Figure 7 and Table 5 (beside the paper), summary.json.

All files are written atomically (tunnelreport/atomic.py). Figure 7 has one row per scenario: (a) voxels
sensed over time, mean and min-max spread across seeds; (b) mean trajectory length with its standard
deviation; (c) the mean distribution of observed voxels by distance interval.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tunnelreport.atomic import atomic_path, write_json
from tunnelreport.evaluate.experiment import METHODS, SCENARIOS, table5, tables

_COLOURS = {"ours": "tab:red", "wall-following": "tab:blue", "reconstruction": "tab:green", "oracle": "0.4"}


def _write_frame(df, path: Path) -> None:
    with atomic_path(path.with_suffix(".parquet")) as tmp:
        df.to_parquet(tmp, index=False)
    with atomic_path(path.with_suffix(".csv")) as tmp:
        df.to_csv(tmp, index=False)


def format_table5(rows: list[dict[str, Any]]) -> str:
    """Table 5 as text, one line per method and scenario: exploration % seen from <= d_sensed (mean +- std),
    observed from <= 6 m (docs/metrics.md), the paper's figure, voxels sensed (onboard map) and on the true
    surface, each with its oracle ratio, path length."""
    head = (f"{'method':<16}{'scen.':<10}{'expl. <= d_sensed %':>21}{'observed %':>12}{'paper %':>14}"
            f"{'voxels sensed':>15}{'oracle':>8}{'true voxels':>13}{'oracle':>8}{'path m':>9}")
    lines = [head, "-" * len(head)]

    def pm(m, s):
        return "-" if m is None else (f"{m:.1f}" + (f" +- {s:.1f}" if s is not None else ""))

    for r in sorted(rows, key=lambda r: (METHODS.index(r["method"]) if r["method"] in METHODS else 99,
                                         r["d_sensed"])):
        scen = f"{SCENARIOS.get(r['d_sensed'], '?')} {r['d_sensed']:g} m"
        obs = r.get("exploration_observed_pct_mean")
        lines.append(f"{r['method']:<16}{scen:<10}{pm(r['exploration_pct_mean'], r['exploration_pct_std']):>21}"
                     f"{pm(obs, None):>12}{pm(r['paper_pct'], r['paper_std']):>14}"
                     f"{r['voxels_sensed_mean']:>15.0f}{pm(r['oracle_ratio_mean'], None):>8}"
                     f"{pm(r.get('voxels_sensed_true_mean'), None):>13}{pm(r.get('oracle_ratio_true_mean'), None):>8}"
                     f"{r['path_length_m_mean']:>9.1f}")
    return "\n".join(lines)


def figure7(recs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    _, series, dist = tables(recs)
    ds = sorted({r["d_sensed"] for r in recs})
    methods = sorted({r["method"] for r in recs}, key=lambda m: METHODS.index(m) if m in METHODS else 99)
    fig, axes = plt.subplots(len(ds), 3, figsize=(15, 4 * len(ds)), squeeze=False)
    for row, d in enumerate(ds):
        ax_a, ax_b, ax_c = axes[row]
        lengths, errs = [], []
        for m in methods:
            s = series[(series.method == m) & (series.d_sensed == d)]
            if s.empty:
                lengths.append(np.nan)
                errs.append(0.0)
                continue
            g = s.groupby("t_s")["voxels_sensed"]
            t = g.mean().index.to_numpy()
            ax_a.plot(t, g.mean().to_numpy(), color=_COLOURS.get(m), label=m)
            ax_a.fill_between(t, g.min().to_numpy(), g.max().to_numpy(), color=_COLOURS.get(m), alpha=0.2)
            pl = [r["path_length_m"] for r in recs if r["method"] == m and r["d_sensed"] == d]
            lengths.append(float(np.mean(pl)))
            errs.append(float(np.std(pl, ddof=1)) if len(pl) > 1 else 0.0)
        ax_a.set(title=f"({'adg'[row % 3]}) scenario {SCENARIOS.get(d, '?')}, d_sensed = {d:g} m",
                 xlabel="time (s)", ylabel="voxels sensed")
        ax_a.legend(fontsize=8)
        x = np.arange(len(methods))
        ax_b.bar(x, lengths, yerr=errs, color=[_COLOURS.get(m) for m in methods], capsize=4)
        ax_b.set_xticks(x, methods, rotation=15, fontsize=8)
        ax_b.set(title=f"({'beh'[row % 3]}) mean trajectory length", ylabel="m")
        width = 0.8 / max(1, len(methods))
        for k, m in enumerate(methods):
            dd = dist[(dist.method == m) & (dist.d_sensed == d)]
            if dd.empty:
                continue
            mean = dd.groupby(["lo_m", "hi_m"])["voxels"].mean().reset_index().sort_values("lo_m")
            xs = np.arange(len(mean))
            ax_c.bar(xs + (k - (len(methods) - 1) / 2) * width, mean["voxels"], width, color=_COLOURS.get(m),
                     label=m)
            labels = [f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">{lo:g}" for lo, hi in
                      zip(mean["lo_m"], mean["hi_m"], strict=True)]
            ax_c.set_xticks(xs, labels, rotation=30, fontsize=8)
        ax_c.axvline(x=np.searchsorted(np.asarray(recs[0]["distance_edges_m"]), d) - 0.5, color="k", ls=":",
                     lw=1)
        ax_c.set(title=f"({'cfi'[row % 3]}) observed voxels by distance (m)", ylabel="voxels (mean)")
        ax_c.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_outputs(out_dir: Path, recs: list[dict[str, Any]], protocol: dict[str, Any] | None = None,
                  failures: list[str] | None = None, plots: bool = True) -> dict[str, Any]:
    """Write every output for ``recs``; returns the summary (also written to ``DIR/summary.json``)."""
    out_dir = Path(out_dir)
    runs, series, dist = tables(recs)
    _write_frame(runs, out_dir / "results")
    _write_frame(series, out_dir / "series")
    _write_frame(dist, out_dir / "distance")
    t5 = table5(recs)
    text = format_table5(t5)
    if protocol is not None and "drift" in protocol:
        text = ("odometry: " + ("drifting (T265-like, sim/sensors.py)" if protocol["drift"] else
                                "perfect (--no-drift)") + "\n" + text)
    with atomic_path(out_dir / "table5.txt") as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
    if plots and recs:
        figure7(recs, out_dir / "figure7.png")
    summary = {
        "protocol": protocol or {},
        "runs": [{k: r.get(k) for k in (
            "method", "d_sensed", "seed", "duration_s", "drift", "voxels_sensed", "voxels_sensed_true",
            "oracle_ratio_true", "exploration_pct", "exploration_observed_pct", "path_length_m", "oracle_ratio",
            "collisions", "flown_s", "wall_s", "real_time_factor")} for r in recs],
        "table5": t5,
        "failures": failures or [],
        "files": {"results": "results.parquet", "series": "series.parquet", "distance": "distance.parquet",
                  "table5": "table5.txt", "figure7": "figure7.png" if plots and recs else None},
    }
    write_json(out_dir / "summary.json", summary)
    return summary
