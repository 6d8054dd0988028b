"""Replay engine on synthetic logs: coverage of a known wall, bad input (truncation, NaN poses, missing
topics), TUM poses, the CLI end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from tunnelreport import messages as m
from tunnelreport.errors import LogError
from tunnelreport.gsd.equation import gsd_mm
from tunnelreport.replay import contract as C
from tunnelreport.replay.engine import ReplayOptions, read_tum, replay
from tunnelreport.replay.engine_outputs import OUTPUT_FILES, write_outputs
from tunnelreport.replay.writer import FlightLogWriter
from tunnelreport.rig import load_rig

NS = 1_000_000_000
WALL_Y = -2.1  # a plane y = -2.1 m: voxels y in [-2.2, -2.0), entered at y = -2.0
BODY = np.array([0.0, 0.0, 1.5])


def _wall_points_optical(rig) -> np.ndarray:
    """Wall points (x in [-1.5, 1.5], z in [0.6, 2.6]) in the depth optical frame of a body at BODY, yaw 0."""
    xs, zs = np.meshgrid(np.arange(-1.5, 1.5, 0.05), np.arange(0.6, 2.6, 0.05))
    p_map = np.column_stack([xs.ravel(), np.full(xs.size, WALL_Y), zs.ravel()])
    T = np.eye(4)
    T[:3, 3] = BODY
    T = T @ rig.depth.mount.T_base_from_optical()
    return ((p_map - T[:3, 3]) @ T[:3, :3]).astype(np.float32)


def write_wall_log(path, duration_s=2.0, nan_every=0, triggers_hz=5.0, with_depth=True, cameras=("right",),
                   body=BODY, odom_topic=C.ODOMETRY):
    """A hovering drone (yaw 0) with a wall on its right; odometry 200 Hz, depth 10 Hz, camera_info triggers."""
    rig = load_rig("paper")
    pts = _wall_points_optical(rig)
    n = int(duration_s * 200)
    st = np.arange(1, n + 1, dtype=np.int64) * (NS // 200)
    pos = np.tile(body, (n, 1))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    if nan_every:
        pos[::nan_every] = np.nan
    zero = np.zeros((n, 3))
    K = rig.camera("right").K(0.05)
    with FlightLogWriter(path, {"source": "test"}) as w:
        for a in range(0, n, 200):
            s = slice(a, a + 200)
            w.write_odometry_batch(odom_topic, st[s], pos[s], q[s], zero[s], zero[s])
            w.write_odometry_batch(C.GROUND_TRUTH_ODOMETRY, st[s], np.tile(body, (len(st[s]), 1)), q[s], zero[s],
                                   zero[s], "map", "base_link")
            t0, t1 = int(st[s][0]), int(st[s][-1])
            if with_depth:
                for t in range(t0 + NS // 10 - NS // 200, t1, NS // 10):
                    w.write(m.PointCloud(t, pts))
            for t in range(t0 + NS // 20, t1, int(NS / triggers_hz)):
                for c in cameras:
                    w.write(m.CameraInfo(t, c, 205, 150, K, topic=C.camera_info_topic(c)))
    return pts


def test_coverage_of_a_known_wall(tmp_path):
    p = tmp_path / "wall.mcap"
    write_wall_log(p)
    r = replay(p, ReplayOptions(shadow=False))
    cov = r.coverage
    seen = np.isfinite(cov["min_dist_m"])
    assert seen.sum() > 50
    wall = seen & (np.abs(cov["y_m"] - (-2.1)) < 0.11)
    assert wall.sum() == seen.sum()  # only the wall is there to be seen
    right = r.camera_names.index("right")
    from_right = wall & (cov["best_camera"] == right)
    # the right camera (Basler, rpy 0, y = -0.25 m) sees the wall face at y = -2.0 m from 1.75 m
    d = cov["min_dist_m"][from_right]
    assert d.min() == pytest.approx(1.75, abs=0.01) and (d >= 1.75 - 1e-9).all()
    cam = load_rig("paper").camera("right")
    np.testing.assert_allclose(cov["gsd_mm"][from_right],
                               gsd_mm(d, cam.sensor_width_mm, cam.width_px, cam.focal_length_mm), rtol=1e-12)
    i_best = np.flatnonzero(from_right)[np.argmin(d)]
    assert cov["incidence_deg"][i_best] < 8.0  # nearly fronto-parallel near the optical axis
    assert cov["normal_y"][i_best] > 0.9  # free side towards the drone
    inc = np.radians(cov["incidence_deg"][from_right])
    np.testing.assert_allclose(cov["gsd_oblique_mm"][from_right], cov["gsd_mm"][from_right] / np.cos(inc), rtol=1e-9)
    np.testing.assert_allclose(cov["smallest_defect_mm"], 2 * cov["gsd_oblique_mm"], equal_nan=True)
    # a static drone: every trigger after the first cloud (0.095 s; the first trigger is at 0.05 s, on an
    # empty map) sees the central voxels; images are the logged right-camera ones
    assert cov["n_views"][i_best] == r.summary["triggers"] - 1 == 9
    assert cov["best_image_camera"][i_best] == right
    assert cov["best_image_stamp_ns"][i_best] in {c.stamp_ns for c in r.captures}
    # the map's own sensing distance (mm) agrees with the table
    assert abs(cov["map_min_dist_m"][i_best] - cov["min_dist_m"][i_best]) <= 0.0006
    s = r.summary
    assert s["voxels_sensed"] == int((cov["sensed"]).sum()) and s["voxels_observed"] == int(seen.sum())
    assert s["cumulative_pct_by_distance"][-1][1] == 100.0
    at_ds = dict((round(d, 3), p) for d, p in s["cumulative_pct_by_distance"])[round(s["d_sensed_m"], 3)]
    assert at_ds == s["sensed_pct"]  # the curve at d_sensed is the sensed share (both compared in mm)
    assert len(r.captures) == 10 and r.captures[0].T_map_from_optical_true is not None
    np.testing.assert_allclose(r.captures[0].T_map_from_optical, r.captures[0].T_map_from_optical_true, atol=1e-12)
    out = tmp_path / "out"
    write_outputs(r, out)
    for f in OUTPUT_FILES:
        assert (out / f).stat().st_size > 0
    df = pd.read_parquet(out / "coverage.parquet")
    assert len(df) == len(cov["x_m"]) and set(df["surface_class"].unique()) <= {"wall", "floor", "ceiling", "none"}
    assert (df.loc[from_right, "best_camera"] == "right").all()
    assert json.loads((out / "summary.json").read_text())["voxels_sensed"] == s["voxels_sensed"]


def test_nan_poses_are_skipped_and_counted(tmp_path):
    p = tmp_path / "nan.mcap"
    write_wall_log(p, nan_every=7)
    r = replay(p, ReplayOptions(shadow=False))
    n_nan = len(range(0, 400, 7))
    assert r.summary["input"]["nonfinite_skipped"] == n_nan
    assert r.summary["voxels_observed"] > 50
    assert np.isfinite(r.poses.raw_position).all()


def test_missing_topic_lists_the_present_ones(tmp_path):
    p = tmp_path / "noodo.mcap"
    with FlightLogWriter(p, {}) as w:
        w.write_range_batch(C.RANGE, np.arange(1, 10) * NS // 50, np.full(9, 1.0))
    with pytest.raises(LogError) as ei:
        replay(p, ReplayOptions())
    msg = str(ei.value)
    assert "/odometry" in msg and "present: /range" in msg and ei.value.exit_code == 2


def test_truncated_log_outputs_and_exit_2(tmp_path):
    from typer.testing import CliRunner

    from tunnelreport.cli import app

    p = tmp_path / "wall.mcap"
    write_wall_log(p, duration_s=6.0)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = replay(cut, ReplayOptions(shadow=False))
    assert r.damage is not None and r.damage.offset is not None
    assert 0 < r.summary["duration_s"] < 6.0 and r.summary["voxels_observed"] > 50
    runner = CliRunner()
    out = tmp_path / "out"
    res = runner.invoke(app, ["replay", str(cut), "-o", str(out), "--no-shadow"])
    # the CLI's main() turns a LogError into one line and exit code 2
    assert isinstance(res.exception, LogError) and res.exception.exit_code == 2, res.output
    assert f"byte {r.damage.offset}" in str(res.exception) and "truncated" in str(res.exception)
    assert "last good message at log time" in str(res.exception)
    for f in OUTPUT_FILES:
        assert (out / f).exists()
    s = json.loads((out / "summary.json").read_text())
    assert s["input"]["damage"]["offset"] == r.damage.offset
    res2 = runner.invoke(app, ["replay", str(cut), "-o", str(tmp_path / "out2"), "--no-shadow", "--allow-partial",
                               "--json"])
    assert res2.exit_code == 0, res2.output


def test_tum_poses_replace_the_odometry(tmp_path):
    p = tmp_path / "wall.mcap"
    write_wall_log(p)
    tum = tmp_path / "poses.txt"
    # the same hover, shifted 0.4 m to +y (one voxel and a half: same voxel phase)
    rows = [f"{t / 1e9:.9f} 0 0.4 1.5 0 0 0 1" for t in range(0, 2 * NS + 1, NS // 100)]
    tum.write_text("# t x y z qx qy qz qw\n" + "\n".join(rows) + "\n")
    t, pos, q = read_tum(tum)
    assert len(t) == len(rows) and np.allclose(q[:, 3], 1.0)
    r = replay(p, ReplayOptions(shadow=False, poses_file=str(tum)))
    right = r.camera_names.index("right")
    d = r.coverage["min_dist_m"][r.coverage["best_camera"] == right]
    # the map moved with the poses: the wall still 1.75 m away from the right camera
    assert np.nanmin(d) == pytest.approx(1.75, abs=0.01)
    assert np.nanmin(r.coverage["y_m"][np.isfinite(r.coverage["min_dist_m"])]) == pytest.approx(-1.7, abs=1e-9)


def test_cli_end_to_end_json(tmp_path):
    from typer.testing import CliRunner

    from tunnelreport.cli import app

    p = tmp_path / "wall.mcap"
    write_wall_log(p)
    out = tmp_path / "o"
    res = CliRunner().invoke(app, ["replay", str(p), "-o", str(out), "--json", "--d-sensed", "2.0"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout[res.stdout.index("{"):])
    for k in ("voxels_observed", "voxels_sensed", "sensed_pct", "cumulative_pct_by_distance", "path_length_m",
              "duration_s", "wall_s", "real_time_factor"):
        assert k in s
    assert s["d_sensed_m"] == 2.0 and s["voxels_sensed"] > 0
    assert math.isclose(s["duration_s"], 1.995, abs_tol=0.01)
    res = CliRunner().invoke(app, ["replay", str(p), "-o", str(out), "--z-correction", "bogus"])
    assert res.exception is not None and res.exception.exit_code == 2


def test_no_depth_topic_uses_the_tunnel_model_and_topic_map(tmp_path):
    p = tmp_path / "nodepth.mcap"
    write_wall_log(p, with_depth=False, body=np.array([10.0, 0.0, 1.5]), odom_topic="/vio/odom")
    with pytest.raises(LogError) as ei:  # /odometry is not in the file under its contract name
        replay(p, ReplayOptions(tunnel="rome-sim"))
    assert "/vio/odom" in str(ei.value)
    with pytest.raises(LogError) as ei:  # no depth and no tunnel model: nothing to cast on
        replay(p, ReplayOptions(topics_map={"/vio/odom": C.ODOMETRY}))
    assert "--tunnel" in str(ei.value)
    r = replay(p, ReplayOptions(tunnel="rome-sim", topics_map={"/vio/odom": C.ODOMETRY}, shadow=False))
    assert r.map is None and r.summary["coverage_source"] == "tunnel-model"
    cov = r.coverage
    right = r.camera_names.index("right")
    sel = (cov["best_camera"] == right) & (cov["surface_class"] == 2)
    # rome-sim: 7 m wide, straight along x for 50 m; the right camera at y = -0.25 m sees y = -3.5 m
    assert np.min(cov["min_dist_m"][sel]) == pytest.approx(3.25, abs=0.02)
    i = np.flatnonzero(sel)[np.argmin(cov["min_dist_m"][sel])]
    assert abs(cov["chainage_m"][i] - 10.0) < 0.3  # abeam of the drone
    assert np.all(np.abs(cov["chainage_m"] - 10.0) < 15.5)  # within the cameras' 15 m range
    assert r.summary["voxels_observed"] > 100 and r.summary["voxels_sensed"] == 0  # nothing within 2.5 m


def test_unknown_types_are_counted(tmp_path):
    p = tmp_path / "odd.mcap"
    write_wall_log(p)
    q = tmp_path / "odd2.mcap"
    from tunnelreport.replay.reader import open_log

    with open_log(p) as src, FlightLogWriter(q, {"source": "test"}) as w:
        # a copy plus a type the replay has no use for (reordering is tested with the reader)
        for t, msg in src.messages():
            w.write(msg, log_time_ns=t)
        ts = C.typestore()
        T = ts.types
        hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="x")
        temp = ts.serialize_cdr(T["sensor_msgs/msg/Temperature"](header=hdr, temperature=20.0, variance=0.0),
                                "sensor_msgs/msg/Temperature")
        for k in range(5):
            w.write_raw("/temperature", "sensor_msgs/msg/Temperature", bytes(temp), (k + 1) * NS // 10)
    r = replay(q, ReplayOptions(shadow=False))
    inp = r.summary["input"]
    assert inp["unknown_types"] == {"sensor_msgs/msg/Temperature": 5} and inp["unknown"] == 5
    assert inp["reordered"] == 0 and inp["late_dropped"] == 0
    assert r.summary["voxels_observed"] > 50 and inp["pose_stamps_dropped"] == 0
