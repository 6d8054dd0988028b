"""Rerun review recording read back with Rerun's own reader: entity paths, static/temporal rows."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

rr = pytest.importorskip("rerun")


@pytest.fixture(scope="module")
def flight(tiny_camera_log) -> Path:
    return tiny_camera_log


def _rows(path: Path) -> tuple[set[str], Counter, Counter, list]:
    r = rr.chunk.RrdReader(str(path))
    store = r.store()
    paths = set(store.schema().entity_paths())
    static, temporal = Counter(), Counter()
    for ch in store.stream().to_chunks():
        (static if ch.is_static else temporal)[ch.entity_path] += ch.num_rows
    return paths, static, temporal, r.recordings()


def _counts(flight: Path) -> dict[str, int]:
    from tunnelreport.replay.reader import open_log

    with open_log(flight) as log:
        return {t.name: t.count for t in log.topics()}


def test_recording_from_a_flight_log(flight, tmp_path):
    from tunnelreport.report.rerun_bridge import write_recording

    out = tmp_path / "f.rrd"
    s = write_recording(flight, out)
    n = _counts(flight)
    paths, static, temporal, recs = _rows(out)
    assert recs[0].application_id == "tunnelreport" and recs[0].recording_id == "f"
    for p in ("/world", "/world/map/sensing_distance", "/world/map/gsd", "/world/trajectory/estimated",
              "/world/trajectory/true", "/world/drone", "/world/cameras/right", "/world/cameras/front",
              "/metrics/speed", "/metrics/coverage", "/metrics/height", "/world/planner/goals"):
        assert p in paths, p
    for p in ("/world/map/sensing_distance", "/world/map/gsd", "/world/trajectory/estimated"):
        assert static[p] == 1 and temporal[p] == 0
    n_odo = n["/odometry"]
    assert temporal["/world/drone"] == n_odo and temporal["/metrics/speed"] == n_odo
    # one pose row and one image row per logged image (the pinhole is static)
    n_img = n["/cameras/right/image_raw/compressed"]
    assert temporal["/world/cameras/right"] == 2 * n_img and static["/world/cameras/right"] == 1
    assert temporal["/metrics/coverage"] == n_img + n["/cameras/front/image_raw/compressed"]
    assert temporal["/world/planner/goal"] == n["/planner/goal"]
    assert s.images == n_img + n["/cameras/front/image_raw/compressed"] and s.voxels > 100


def test_recording_from_a_duck_typed_result(tmp_path):
    """A replay-like result without a log: voxels, poses, frusta, coverage series, planner tree."""
    from tunnelreport.report.rerun_bridge import write_recording

    rng = np.random.default_rng(0)
    V = 500
    cov = {"x_m": rng.uniform(0, 10, V), "y_m": np.full(V, -3.5), "z_m": rng.uniform(0, 5, V),
           "min_dist_m": np.where(rng.uniform(size=V) < 0.2, np.nan, rng.uniform(1, 5, V)),
           "gsd_oblique_mm": rng.uniform(0.5, 3, V)}
    N = 120
    t = np.arange(N, dtype=np.int64) * 20_000_000
    pos = np.column_stack([np.linspace(0, 10, N), np.zeros(N), np.full(N, 2.0)])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (N, 1))
    poses = SimpleNamespace(stamp_ns=t, corrected_position=pos, corrected_quat_xyzw=q, raw_position=pos,
                            raw_quat_xyzw=q, true_position=None)
    caps = [SimpleNamespace(camera="right", stamp_ns=int(t[i]), T_map_from_optical=np.eye(4)) for i in range(0, N, 10)]
    res = SimpleNamespace(coverage=cov, poses=poses, captures=caps, sensed_series=[(int(t[i]), 3) for i in range(N)],
                          summary={"d_sensed_m": 2.5}, config={"voxel_size_m": 0.2},
                          tree=rng.uniform(0, 5, (7, 2, 3)))
    out = tmp_path / "r.rrd"
    write_recording(res, out)
    paths, static, temporal, _ = _rows(out)
    assert "/world/trajectory/true" not in paths
    assert static["/world/map/sensing_distance"] == 1
    assert temporal["/world/drone"] == N
    assert temporal["/world/cameras/right"] == len(caps)
    assert temporal["/metrics/coverage"] == N
    assert static["/world/planner/tree"] == 1


def test_view_saves_without_display(flight, tmp_path):
    out = tmp_path / "v.rrd"
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "view", str(flight), "--save", str(out),
                        "--image-stride", "3"], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(out) and out.stat().st_size > 0
    _, _, temporal, _ = _rows(out)
    n_img = _counts(flight)["/cameras/right/image_raw/compressed"]
    assert temporal["/world/cameras/right"] == n_img + len(range(0, n_img, 3))
    bad = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "view", str(tmp_path / "nope.mcap")],
                         capture_output=True, text=True, timeout=120, env=env)
    assert bad.returncode == 2 and "not found" in bad.stderr


def test_view_replay_folder_with_log(flight, tmp_path):
    """A replay output folder (coverage.parquet + summary.json) plus --log: voxels, poses and frusta."""
    import json

    import pandas as pd

    d = tmp_path / "replay"
    d.mkdir()
    V = 50
    pd.DataFrame({"x_m": np.linspace(0, 5, V), "y_m": np.full(V, -3.5), "z_m": np.full(V, 2.0),
                  "min_dist_m": np.linspace(1, 4, V), "gsd_mm": np.linspace(0.5, 2, V),
                  "surface_class": np.full(V, 2)}).to_parquet(d / "coverage.parquet")
    (d / "summary.json").write_text(json.dumps({"d_sensed_m": 2.5}))
    out = tmp_path / "d.rrd"
    r = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "view", str(d), "--log", str(flight), "--save",
                        str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    paths, static, temporal, _ = _rows(out)
    assert static["/world/map/sensing_distance"] == 1
    assert temporal["/world/drone"] == _counts(flight)["/odometry"]
    assert temporal["/world/cameras/right"] > 0 and "/world/trajectory/true" in paths
    # --image-stride applies to a replay folder's images too (it was ignored there)
    out3 = tmp_path / "d3.rrd"
    r = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "view", str(d), "--log", str(flight), "--save",
                        str(out3), "--image-stride", "3"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    n_img = _counts(flight)["/cameras/right/image_raw/compressed"]
    dropped = n_img - len(range(0, n_img, 3))
    assert dropped > 0 and _rows(out3)[2]["/world/cameras/right"] == temporal["/world/cameras/right"] - dropped
