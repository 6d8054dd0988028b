"""``tunnelreport measure`` on a tiny simulated flight: JSON row, known geometry, bad input exits 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="module")
def flight(tiny_camera_log) -> Path:
    return tiny_camera_log


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tunnelreport.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_measure_json_on_the_model_matches_geometry(flight):
    """A horizontal segment through the image centre of the right camera, early in the flight (drift ~mm):
    on the tunnel model both methods agree with the geometry of a vertical wall seen square on."""
    from tunnelreport.gsd.flight import load_flight

    fc = load_flight(flight)
    pin = fc.cameras["right"]
    st = int(fc.stamps["right"][5])  # 1.0 s
    cy = pin.K[1, 2]
    cx = pin.K[0, 2]
    r = run("measure", str(flight), "--image", f"right@{st}", "--element", f"{cx - 100},{cy} {cx + 100},{cy}",
            "--surface", "model", "--reference", "1.0", "--json")
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout)
    for k in ("camera", "stamp_ns", "d_sensed_m", "gsd_mm", "length_gsd_m", "length_3d_m", "reference_m",
              "error_gsd_pct", "error_3d_pct"):
        assert k in row
    assert row["camera"] == "right" and row["stamp_ns"] == st
    # hovering near the centreline at take-off: the right camera (0.25 m right of the body) sees the wall
    # (3.5 m to the right) at about 3.25 m
    assert 3.0 < row["d_sensed_m"] < 3.5
    # Eq. 1, Basler native: GSD = 14.1 d / (4096 * 8) mm
    assert row["gsd_mm"] == pytest.approx(14.1 * row["d_sensed_m"] * 1000 / (4096 * 8.0), rel=1e-3)
    # 200 px of the 0.1-scale image x GSD of that image
    assert row["length_gsd_m"] == pytest.approx(200 * row["d_sensed_m"] / pin.K[0, 0], rel=1e-4)
    assert row["length_3d_m"] == pytest.approx(row["length_gsd_m"], rel=5e-3)  # wall seen nearly square on
    assert row["error_3d_pct"] == pytest.approx(100 * (row["length_3d_m"] - 1.0), abs=1e-3)


def test_measure_poses_file_and_seconds_stamp(flight, tmp_path):
    """--poses (TUM) replaces the logged odometry: with the ground truth written as TUM, the camera pose is
    the true one, so the far-end 3D point lands on the true wall (y = -3.5 m) and the axis distance matches
    a cast on the model from the true pose."""
    from tunnelreport.gsd.flight import camera_pose, load_flight, load_tunnel
    from tunnelreport.gsd.measure import ModelSurface

    fc = load_flight(flight)
    t, p, q = fc.gt
    tum = tmp_path / "gt.tum"
    tum.write_text("# t x y z qx qy qz qw\n" + "".join(
        f"{a / 1e9:.9f} {b[0]:.9f} {b[1]:.9f} {b[2]:.9f} {c[0]:.9f} {c[1]:.9f} {c[2]:.9f} {c[3]:.9f}\n"
        for a, b, c in zip(t, p, q, strict=True)))
    pin = fc.cameras["right"]
    st = int(fc.stamps["right"][-1])
    cx, cy = pin.K[0, 2], pin.K[1, 2]
    el = f"{cx - 80},{cy - 40} {cx + 80},{cy + 40}"
    r = run("measure", str(flight), "--image", f"right@{st / 1e9:.3f}s", "--element", el, "--json",
            "--surface", "model", "--poses", str(tum))
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout)
    assert row["stamp_ns"] == st and row["surface"] == "model"
    np.testing.assert_allclose([e[1] for e in row["ends_map"]], [-3.5, -3.5], atol=2e-3)
    T, ok = camera_pose(fc, "right", np.array([st]), "gt")
    d = ModelSurface(load_tunnel(fc, None)).cast(T[0][:3, 3][None], T[0][:3, 2][None]).t[0]
    assert row["d_sensed_m"] == pytest.approx(d, abs=2e-4)
    assert row["length_3d_m"] >= row["length_gsd_m"] * 0.99  # the end rays are oblique, the axis is not


@pytest.mark.parametrize("args, msg", [
    (["--image", "thermal@0", "--element", "1,1 2,2"], "unknown camera 'thermal'"),
    (["--image", "right@123", "--element", "1,1 2,2"], "no right image at 123 ns"),
    (["--image", "right@0", "--element", "1,1 2"], "expected two pixels"),
    (["--image", "right@200000000", "--element", "1,1 5000,2"], "outside the 410x300 image"),
    (["--image", "right", "--element", "1,1 2,2"], "CAMERA@STAMP"),
    (["--element", "7"], "unknown reference element"),
    (["--element", "1"], "no logged image sees the whole element"),
])
def test_bad_input_exits_2_with_one_line(flight, args, msg):
    r = run("measure", str(flight), *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and msg in lines[0], r.stderr


def test_missing_log_exits_2(tmp_path):
    r = run("measure", str(tmp_path / "none.mcap"), "--image", "right@0", "--element", "1,1 2,2")
    assert r.returncode == 2 and "not found" in r.stderr
