"""The paper's simulation protocol: methods x d_sensed scenarios x seeds x duration (PAPER.md section 3).

``plan_runs`` expands a :class:`Protocol` into :class:`~tunnelreport.evaluate.runner.RunSpec` s;
``execute`` runs the missing ones on a local process pool, a local Dask cluster (``workers``) or an
existing Dask scheduler (``scheduler``), writing one result file per finished run
(``DIR/runs/<key>.json``, atomically, by the parent process) so that an interrupted or failed
protocol keeps every finished run and a re-run skips them. ``collect`` reads the result files back and
``tables`` turns them into the run table, the voxels-sensed series and the distance distribution
(pandas data frames).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tunnelreport.errors import BadInput
from tunnelreport.evaluate.runner import RunSpec, run_one

# The paper's scenarios (section 3): d_sensed = 1.5 / 2.5 / 3.5 m, named I / II / III.
SCENARIOS: dict[float, str] = {1.5: "I", 2.5: "II", 3.5: "III"}
METHODS = ("ours", "wall-following", "reconstruction", "oracle")

# Table 5 of the paper: exploration % (mean, std or None). The TSDF method has one figure for all scenarios.
PAPER_TABLE5: dict[str, dict[float, tuple[float, float | None]]] = {
    "wall-following": {1.5: (29.4, None), 2.5: (60.0, None), 3.5: (72.9, None)},
    "reconstruction": {1.5: (94.0, 3.1), 2.5: (94.0, 3.1), 3.5: (94.0, 3.1)},
    "ours": {1.5: (77.7, 4.7), 2.5: (89.0, 8.1), 3.5: (94.0, 4.3)},
}


@dataclass(frozen=True)
class Protocol:
    """What to run. ``oracle_runs`` adds that many oracle seeds per scenario for ``oracle_ratio`` when
    ``oracle`` is not among the methods (0: no ratio unless it is)."""

    methods: tuple[str, ...] = ("ours", "wall-following", "reconstruction")
    d_sensed: tuple[float, ...] = (1.5, 2.5, 3.5)
    runs: int = 10
    duration_s: float = 1750.0
    first_seed: int = 0
    tunnel: str = "rome-sim"
    oracle_runs: int = 1
    series_step_s: float = field(default=5.0)
    drift: bool = True  # the simulator's T265-like odometry drift; False: perfect odometry
    map_matching: bool = True  # onboard scan-to-map x, y, yaw correction (localization/mapmatch.py); not the oracle's


def validate(methods: Iterable[str], d_sensed: Iterable[float], tunnel: str | None = None) -> None:
    """Unknown method or scenario, none given, one given twice (its runs would count twice in the tables), or
    an unknown tunnel: BadInput listing the valid ones."""
    from tunnelreport.evaluate.runner import _load_planners
    from tunnelreport.planner.base import planner_names

    _load_planners()
    valid = [m for m in planner_names() if m != "sysid"]
    methods, d_sensed = list(methods), list(d_sensed)
    if not methods:
        raise BadInput(f"--methods is empty; valid methods: {', '.join(valid)}")
    for what, vals in (("--methods", methods), ("--d-sensed", [round(d, 9) for d in d_sensed])):
        twice = sorted({str(v) for v in vals if vals.count(v) > 1})
        if twice:
            raise BadInput(f"{what}: {', '.join(twice)} given more than once")
    if tunnel is not None:
        from tunnelreport.geometry.tunnel import load_tunnel_spec

        load_tunnel_spec(tunnel)  # an unknown preset or a bad file fails here, before any run
    for m in methods:
        if m not in valid:
            raise BadInput(f"unknown method '{m}'; valid methods: {', '.join(valid)}")
    for d in d_sensed:
        if not any(abs(d - k) < 1e-9 for k in SCENARIOS):
            raise BadInput(f"unknown scenario d_sensed={d:g}; valid scenarios: "
                           + ", ".join(f"{k:g} ({v})" for k, v in SCENARIOS.items()))


def plan_runs(p: Protocol) -> list[RunSpec]:
    validate(p.methods, p.d_sensed, p.tunnel)
    if p.runs < 1:
        raise BadInput(f"--runs must be >= 1, got {p.runs}")
    if not p.duration_s > 0:
        raise BadInput(f"--duration must be > 0 s, got {p.duration_s}")
    specs = [RunSpec(m, float(d), p.first_seed + k, float(p.duration_s), p.tunnel, p.series_step_s, p.drift,
                     p.map_matching and m != "oracle")
             for d in p.d_sensed for m in p.methods for k in range(p.runs)]
    if "oracle" not in p.methods:
        specs += [RunSpec("oracle", float(d), p.first_seed + k, float(p.duration_s), p.tunnel, p.series_step_s,
                          p.drift) for d in p.d_sensed for k in range(p.oracle_runs)]
    return specs


def result_path(out_dir: Path, spec: RunSpec) -> Path:
    return Path(out_dir) / "runs" / f"{spec.key}.json"


def pending(specs: list[RunSpec], out_dir: Path) -> list[RunSpec]:
    """The specs whose result file is missing (finished runs are skipped)."""
    return [s for s in specs if not result_path(out_dir, s).is_file()]


def _save(out_dir: Path, spec: RunSpec, rec: dict[str, Any]) -> None:
    from tunnelreport.atomic import write_json

    write_json(result_path(out_dir, spec), rec)


def _task(spec: RunSpec, log_path: str | None) -> dict[str, Any]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per run (Open3D ray casting, BLAS)
    return run_one(spec, log_path)


def _log_path(out_dir: Path, spec: RunSpec, keep_logs: bool) -> str | None:
    return str((Path(out_dir) / "logs" / f"{spec.key}.mcap").resolve()) if keep_logs else None


def execute(specs: list[RunSpec], out_dir: Path, *, workers: int | None = None, scheduler: str | None = None,
            processes: int | None = None, keep_logs: bool = False,
            on_done: Callable[[RunSpec, dict[str, Any]], None] | None = None) -> list[str]:
    """Run ``specs`` (the caller filters finished ones with :func:`pending`); returns the failures' messages.

    ``scheduler``: an existing Dask scheduler address; ``workers``: a local Dask LocalCluster of that many
    single-threaded worker processes; otherwise a local process pool of ``processes`` (default: the cores).
    Each finished run is saved at once; a failed run is reported and the others go on.
    """
    out_dir = Path(out_dir)
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    failures: list[str] = []

    def done(spec: RunSpec, rec: dict[str, Any] | None, err: BaseException | None) -> None:
        if err is not None:
            failures.append(f"{spec.key}: {type(err).__name__}: {err}")
            return
        _save(out_dir, spec, rec)
        if on_done is not None:
            on_done(spec, rec)

    if not specs:
        return failures
    if scheduler is not None or workers is not None:
        _run_dask(specs, out_dir, workers, scheduler, keep_logs, done)
    else:
        _run_pool(specs, out_dir, processes, keep_logs, done)
    return failures


def _run_pool(specs, out_dir, processes, keep_logs, done) -> None:
    import multiprocessing as mp
    import signal
    import threading
    from concurrent.futures import ProcessPoolExecutor, as_completed

    n = max(1, min(processes or os.cpu_count() or 1, len(specs)))
    # SIGTERM (a job scheduler, ``kill``) stops like Ctrl-C: finished runs are saved already, the runs in
    # flight are stopped (their workers would otherwise go on for minutes, orphaned)
    main = threading.current_thread() is threading.main_thread()
    old = signal.getsignal(signal.SIGTERM) if main else None

    def _term(_signum, _frame):
        raise KeyboardInterrupt

    if main:
        signal.signal(signal.SIGTERM, _term)
    # spawn: a clean interpreter per worker (no forked numba/Open3D state)
    ex = ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"))
    try:
        futs = {ex.submit(_task, s, _log_path(out_dir, s, keep_logs)): s for s in specs}
        for f in as_completed(futs):
            err = f.exception()
            done(futs[f], None if err else f.result(), err)
    except KeyboardInterrupt:
        procs = list((getattr(ex, "_processes", None) or {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            p.terminate()
        for p in procs:
            p.join(10)
        raise
    else:
        ex.shutdown(wait=True)
    finally:
        if main:
            signal.signal(signal.SIGTERM, old)


def connect(scheduler: str, timeout_s: float = 5.0):
    """A Dask client on ``scheduler``; a malformed, unresolvable or unreachable address is BadInput naming it
    (checked before a Client exists: a failed Client's clean-up would wait and print a traceback)."""
    import socket
    from urllib.parse import urlsplit

    from distributed import Client

    u = urlsplit(scheduler if "://" in scheduler else f"tcp://{scheduler}")
    try:
        port = u.port
    except ValueError:
        port = None
    if u.scheme not in ("tcp", "tls", "ws", "wss") or not u.hostname or port is None:
        raise BadInput(f"--scheduler: expected an address like tcp://HOST:PORT, got '{scheduler}'")
    try:
        socket.getaddrinfo(u.hostname, port)
    except OSError as e:
        raise BadInput(f"cannot reach the Dask scheduler at {scheduler}: cannot resolve '{u.hostname}' "
                       f"({e.strerror or e})") from None
    try:
        return Client(scheduler, timeout=f"{timeout_s}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise BadInput(f"cannot reach the Dask scheduler at {scheduler}: {type(e).__name__}: {e}") from None


def _run_dask(specs, out_dir, workers, scheduler, keep_logs, done) -> None:
    from distributed import as_completed

    cluster = None
    if scheduler is not None:
        client = connect(scheduler)
    else:
        from distributed import Client, LocalCluster

        if workers < 1:
            raise BadInput(f"--workers must be >= 1, got {workers}")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster, set_as_default=False)
    try:
        with client.as_current():
            futs = {}
            for s in specs:
                f = client.submit(_task, s, _log_path(out_dir, s, keep_logs), key=f"run-{s.key}", pure=False)
                futs[f] = s
            for f in as_completed(list(futs)):
                s = futs[f]
                if f.status == "error":
                    done(s, None, f.exception())
                else:
                    done(s, f.result(), None)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def collect(out_dir: Path, specs: list[RunSpec] | None = None) -> list[dict[str, Any]]:
    """Result records of ``specs`` (or every run found in ``DIR/runs``) in a stable order."""
    out_dir = Path(out_dir)
    files = [result_path(out_dir, s) for s in specs] if specs is not None else sorted(
        (out_dir / "runs").glob("*.json"))
    recs = []
    for f in files:
        if f.is_file():
            try:
                rec = json.loads(f.read_text(encoding="utf-8"))
            except json.JSONDecodeError as e:
                raise BadInput(f"{f}: corrupt result file ({e}); delete it to re-run that run") from None
            rec.setdefault("drift", True)  # records from before --no-drift flew on drifting odometry
            rec.setdefault("map_matching", False)  # and those from before --map-matching without it
            recs.append(rec)
    recs.sort(key=lambda r: (r["d_sensed"], r["method"], r["seed"], r["duration_s"]))
    add_oracle_ratio(recs)
    return recs


def add_oracle_ratio(recs: list[dict[str, Any]]) -> None:
    """``oracle_ratio`` = voxels_sensed / mean oracle voxels_sensed of the same scenario, duration, tunnel and
    odometry (drifting or not); ``oracle_ratio_true`` the same with ``voxels_sensed_true`` (the true-surface
    count, docs/metrics.md)."""
    for key, out in (("voxels_sensed", "oracle_ratio"), ("voxels_sensed_true", "oracle_ratio_true")):
        ref: dict[tuple[float, float, str, bool], list[int]] = {}
        for r in recs:
            if r["method"] == "oracle" and r.get(key) is not None:
                ref.setdefault((r["d_sensed"], r["duration_s"], r["tunnel"], r["drift"]), []).append(r[key])
        for r in recs:
            o = ref.get((r["d_sensed"], r["duration_s"], r["tunnel"], r["drift"]))
            m = sum(o) / len(o) if o else 0
            r[out] = round(r[key] / m, 4) if m > 0 and r.get(key) is not None else None


SCALAR_COLUMNS = ("method", "d_sensed", "seed", "duration_s", "tunnel", "drift", "map_matching", "flown_s",
                  "voxels_sensed",
                  "voxels_sensed_true", "oracle_ratio_true", "exploration_pct", "exploration_observed_pct",
                  "path_length_m", "oracle_ratio", "collisions",
                  "wall_sensed_pct_2_5", "wall_sensed_pct_3_0", "planner_iteration_ms_median",
                  "gain_eval_us_median", "wall_s", "real_time_factor")


def tables(recs: list[dict[str, Any]]):
    """(runs, series, distance) pandas frames: one row per run; per run and time; per run and bin."""
    import pandas as pd

    runs = pd.DataFrame([{k: r.get(k) for k in SCALAR_COLUMNS} for r in recs], columns=list(SCALAR_COLUMNS))
    srows, drows = [], []
    for r in recs:
        for t, v in zip(r["series_t_s"], r["series_voxels_sensed"], strict=True):
            srows.append((r["method"], r["d_sensed"], r["seed"], t, v))
        e = r["distance_edges_m"]
        for i, c in enumerate(r["distance_counts"]):
            hi = e[i + 1] if i + 1 < len(e) else float("inf")
            drows.append((r["method"], r["d_sensed"], r["seed"], e[i], hi, c))
    series = pd.DataFrame(srows, columns=["method", "d_sensed", "seed", "t_s", "voxels_sensed"])
    dist = pd.DataFrame(drows, columns=["method", "d_sensed", "seed", "lo_m", "hi_m", "voxels"])
    return runs, series, dist


def table5(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Exploration % per method and scenario (mean, std over seeds) beside the paper's Table 5."""
    import numpy as np

    rows = []
    methods = sorted({r["method"] for r in recs}, key=lambda m: METHODS.index(m) if m in METHODS else 99)
    for m in methods:
        for d in sorted({r["d_sensed"] for r in recs}):
            xs = [r["exploration_pct"] for r in recs if r["method"] == m and r["d_sensed"] == d]
            xo = [r.get("exploration_observed_pct") for r in recs if r["method"] == m and r["d_sensed"] == d
                  and r.get("exploration_observed_pct") is not None]
            vs = [r["voxels_sensed"] for r in recs if r["method"] == m and r["d_sensed"] == d]
            orr = [r["oracle_ratio"] for r in recs if r["method"] == m and r["d_sensed"] == d
                   and r.get("oracle_ratio") is not None]
            vt = [r["voxels_sensed_true"] for r in recs if r["method"] == m and r["d_sensed"] == d
                  and r.get("voxels_sensed_true") is not None]
            ort = [r["oracle_ratio_true"] for r in recs if r["method"] == m and r["d_sensed"] == d
                   and r.get("oracle_ratio_true") is not None]
            pl = [r["path_length_m"] for r in recs if r["method"] == m and r["d_sensed"] == d]
            if not xs:
                continue
            paper = PAPER_TABLE5.get(m, {}).get(d)
            rows.append({"method": m, "d_sensed": d, "scenario": SCENARIOS.get(d, "?"), "n": len(xs),
                         "exploration_pct_mean": round(float(np.mean(xs)), 2),
                         "exploration_pct_std": round(float(np.std(xs, ddof=1)), 2) if len(xs) > 1 else None,
                         "paper_pct": paper[0] if paper else None, "paper_std": paper[1] if paper else None,
                         "exploration_observed_pct_mean": round(float(np.mean(xo)), 2) if xo else None,
                         "voxels_sensed_mean": round(float(np.mean(vs)), 1),
                         "path_length_m_mean": round(float(np.mean(pl)), 1),
                         "path_length_m_std": round(float(np.std(pl, ddof=1)), 1) if len(pl) > 1 else None,
                         "oracle_ratio_mean": round(float(np.mean(orr)), 3) if orr else None,
                         "voxels_sensed_true_mean": round(float(np.mean(vt)), 1) if vt else None,
                         "oracle_ratio_true_mean": round(float(np.mean(ort)), 3) if ort else None})
    return rows
