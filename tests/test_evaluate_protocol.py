"""``evaluate``: a local Dask cluster gives the same numbers as the process pool for the same seeds;
finished runs are skipped; bad methods / scenarios / schedulers exit 2 with a one-line message."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tunnelreport.errors import BadInput
from tunnelreport.evaluate import Protocol, collect, execute, pending, plan_runs

TINY = Protocol(methods=("wall-following",), d_sensed=(2.5,), runs=2, duration_s=5.0, oracle_runs=0)
COMPARED = ("voxels_sensed", "exploration_pct", "exploration_observed_pct", "path_length_m", "series_voxels_sensed",
            "distance_counts", "flown_s", "collisions")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tunnelreport.cli", "evaluate", *args], capture_output=True,
                          text=True, timeout=300)


def test_dask_local_cluster_matches_process_pool(tmp_path: Path):
    specs = plan_runs(TINY)
    assert [s.seed for s in specs] == [0, 1]
    a, b = tmp_path / "pool", tmp_path / "dask"
    assert execute(specs, a, processes=2) == []
    assert execute(specs, b, workers=2) == []
    ra, rb = collect(a, specs), collect(b, specs)
    assert len(ra) == len(rb) == 2
    for x, y in zip(ra, rb, strict=True):
        assert (x["method"], x["seed"]) == (y["method"], y["seed"])
        for k in COMPARED:
            assert x[k] == y[k], k
    assert ra[0]["series_voxels_sensed"] != [] and ra[0]["flown_s"] == 5.0
    # finished runs are skipped on a re-run; a lost result file is re-run
    assert pending(specs, a) == []
    (a / "runs" / f"{specs[1].key}.json").unlink()
    assert pending(specs, a) == [specs[1]]


def test_unknown_method_and_scenario_list_the_valid_ones():
    with pytest.raises(BadInput, match="valid methods: .*ours.*reconstruction"):
        plan_runs(Protocol(methods=("nope",)))
    with pytest.raises(BadInput, match=r"valid scenarios: 1.5 \(I\), 2.5 \(II\), 3.5 \(III\)"):
        plan_runs(Protocol(d_sensed=(2.0,)))
    r = _cli("--methods", "ours,bogus", "--runs", "1", "--duration", "1", "-o", "/tmp/unused-evaluate")
    assert r.returncode == 2 and "unknown method 'bogus'" in r.stderr and "wall-following" in r.stderr


def test_unreachable_scheduler_exits_2_naming_it(tmp_path: Path):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"tcp://127.0.0.1:{port}"
    out = tmp_path / "ev"
    (out / "runs").mkdir(parents=True)
    keep = out / "runs" / "kept.json"
    keep.write_text("{}")
    r = _cli("--methods", "wall-following", "--d-sensed", "2.5", "--runs", "1", "--duration", "1",
             "--scheduler", addr, "-o", str(out))
    assert r.returncode == 2, r.stderr
    assert addr in r.stderr and r.stderr.count("\n") == 1
    assert json.loads(keep.read_text()) == {}  # nothing lost


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_sigterm_stops_the_runs_in_flight_and_keeps_finished_ones(tmp_path: Path):
    """``kill`` of evaluate stops its pool workers (they are not left running orphaned) and exits 130."""
    import signal
    import time

    out = tmp_path / "ev"
    (out / "runs").mkdir(parents=True)
    keep = out / "runs" / "kept.json"
    keep.write_text("{}")
    p = subprocess.Popen([sys.executable, "-m", "tunnelreport.cli", "evaluate", "--methods", "wall-following",
                          "--d-sensed", "2.5", "--runs", "1", "--duration", "900", "--processes", "1",
                          "-o", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        workers: list[int] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120 and p.poll() is None:
            workers = [c for c in _children(p.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()
                       .decode(errors="replace")]
            if workers:
                break
            time.sleep(0.2)
        assert workers, "no pool worker started"
        time.sleep(3.0)  # the worker is importing / flying
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
        assert p.returncode == 130
        time.sleep(0.5)
        alive = [w for w in workers if Path(f"/proc/{w}").exists() and
                 Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
        assert alive == []
        assert json.loads(keep.read_text()) == {}
    finally:
        if p.poll() is None:
            p.kill()


def test_no_drift_runs_are_kept_apart_and_fly_on_perfect_odometry(tmp_path: Path):
    import dataclasses

    from tunnelreport.evaluate.report import write_outputs

    drifting = plan_runs(dataclasses.replace(TINY, runs=1, duration_s=20.0))
    perfect = plan_runs(dataclasses.replace(TINY, runs=1, duration_s=20.0, drift=False))
    assert "__nodrift" in perfect[0].key and "__nodrift" not in drifting[0].key and not perfect[0].drift
    assert perfect[0].key.replace("__nodrift", "") == drifting[0].key
    assert execute(drifting + perfect, tmp_path, processes=2) == []
    a, b = collect(tmp_path, drifting)[0], collect(tmp_path, perfect)[0]
    assert a["drift"] is True and b["drift"] is False
    # perfect odometry keeps only the online z correction's rangefinder noise (~1 cm)
    assert b["odometry_error_m_final"] < 0.03 < a["odometry_error_m_final"]
    s = write_outputs(tmp_path, [b], {"drift": False}, plots=False)
    assert s["runs"][0]["drift"] is False
    assert (tmp_path / "table5.txt").read_text().startswith("odometry: perfect")


def test_map_matching_runs_are_kept_apart_and_the_oracle_flies_without(tmp_path: Path):
    import dataclasses

    base = dataclasses.replace(TINY, methods=("ours",), runs=1, duration_s=12.0, d_sensed=(1.5,), oracle_runs=1)
    plain, matched = plan_runs(dataclasses.replace(base, map_matching=False)), plan_runs(base)  # on by default
    ours_p = next(s for s in plain if s.method == "ours")
    ours_m = next(s for s in matched if s.method == "ours")
    oracle_m = next(s for s in matched if s.method == "oracle")
    assert ours_p.key + "__mm" == ours_m.key and ours_m.map_matching
    assert not oracle_m.map_matching and "__mm" not in oracle_m.key  # the ceiling is the same oracle
    assert execute([ours_p, ours_m], tmp_path, processes=2) == []
    a, b = collect(tmp_path, [ours_p])[0], collect(tmp_path, [ours_m])[0]
    assert a["map_matching"] is False and b["map_matching"] is True
    assert a["voxels_sensed"] != b["voxels_sensed"] or a["path_length_m"] != b["path_length_m"]
