"""End to end: the simulate command writes a log that three independent readers accept."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKER = Path(os.environ.get("TUNNELREPORT_SHARED", ROOT.parent / "shared")) / "tools" / "check_log.py"


def run(*args, check=True):
    return subprocess.run([sys.executable, "-m", "tunnelreport.cli", *args], capture_output=True, text=True,
                          check=check, cwd=ROOT)


@pytest.fixture(scope="module")
def tiny_flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "tiny.mcap"
    r = run("simulate", "--duration", "3", "--image-scale", "0.05", "--image-rate", "3", "--seed", "5",
            "--json", "-o", str(out))
    return out, json.loads(r.stdout)


def test_summary_has_the_contract_fields(tiny_flight):
    out, s = tiny_flight
    for key in ("duration_s", "wall_s", "real_time_factor", "path_length_m", "collisions", "topics",
                "voxels_sensed", "exploration_pct", "wall_sensed_pct_within"):
        assert key in s, key
    assert s["duration_s"] == pytest.approx(3.0)
    assert s["topics"]["/odometry"] == 600 and s["topics"]["/ground_truth/odometry"] == 600
    assert s["topics"]["/depth/points"] == 30
    assert s["topics"]["/cameras/right/image_raw/compressed"] == 10
    on_disk = json.loads(out.with_name("tiny.summary.json").read_text())
    assert on_disk["topics"] == s["topics"]


@pytest.mark.skipif(not CHECKER.exists(), reason="shared/tools/check_log.py not available")
def test_log_passes_the_shared_contract_checker(tiny_flight):
    out, _ = tiny_flight
    r = subprocess.run([sys.executable, str(CHECKER), str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("log ok")


def test_map_matching_flight_reports_its_correction_and_passes_the_checker(tmp_path):
    out = tmp_path / "mm.mcap"
    s = json.loads(run("simulate", "--planner", "ours", "--d-sensed", "1.5", "--duration", "8", "--image-scale",
                       "0.05", "--image-rate", "1", "--map-matching", "on", "--json", "-o", str(out)).stdout)
    assert s["map_matching"]["updates"] > 10
    xy = s["xy_error_m"]
    assert xy["map_matching"] == "on" and xy["corrected_rms"] >= 0 and xy["raw_rms"] >= 0
    assert s["topics"]["/tf"] == s["topics"]["/depth/points"]  # map -> odom with every cloud
    if CHECKER.exists():
        r = subprocess.run([sys.executable, str(CHECKER), str(out)], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


def test_same_seed_same_summary(tiny_flight, tmp_path):
    out, s = tiny_flight
    again = tmp_path / "again.mcap"
    r = run("simulate", "--duration", "3", "--image-scale", "0.05", "--image-rate", "3", "--seed", "5",
            "--json", "-o", str(again))
    s2 = json.loads(r.stdout)
    volatile = {"wall_s", "loop_wall_s", "real_time_factor", "timing", "log"}
    assert {k: v for k, v in s.items() if k not in volatile} == {k: v for k, v in s2.items() if k not in volatile}
    assert again.read_bytes() == out.read_bytes()


@pytest.mark.parametrize("args,msg", [
    (["--tunnel", "nope"], "unknown tunnel preset 'nope'"),
    (["--planner", "nope"], "unknown planner 'nope'"),
    (["--mission", "nope"], "unknown mission 'nope'"),
    (["--depth-resolution", "abc"], "--depth-resolution"),
    (["--image-scale", "0"], "--image-scale"),
    (["--cameras", "front,nope"], "unknown camera 'nope'"),
    (["--map-matching", "maybe"], "--map-matching must be on or off"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, msg):
    out = tmp_path / "bad.mcap"
    r = run("simulate", "--duration", "1", "--no-images", *args, "-o", str(out), check=False)
    assert r.returncode == 2
    assert msg in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and not list(tmp_path.glob(".bad.mcap*"))


def test_malformed_tunnel_file_names_the_key(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('name = "x"\n[profile]\nwidth = 7\n[[centreline]]\nlength_m = 10\n')
    r = run("simulate", "--tunnel", str(f), "--duration", "1", "--no-images", "-o", str(tmp_path / "x.mcap"),
            check=False)
    assert r.returncode == 2 and "unknown key 'width'" in r.stderr


def test_every_command_has_help():
    from typer.testing import CliRunner

    from tunnelreport.cli import app

    names = [c.name or c.callback.__name__ for c in app.registered_commands]
    assert {"simulate", "gsd", "info", "sysid", "demo"} <= set(names)
    runner = CliRunner()
    for name in names:
        r = runner.invoke(app, [name, "--help"])
        assert r.exit_code == 0 and "Usage" in r.output, name
        # every option carries a help text
        cmd = next(c for c in app.registered_commands if (c.name or c.callback.__name__) == name)
        import typing

        for pname, ann in typing.get_type_hints(cmd.callback, include_extras=True).items():
            if pname == "return":
                continue
            meta = getattr(ann, "__metadata__", ())
            assert any(getattr(m, "help", None) for m in meta), f"{name}: option {pname} has no help"


def test_demo_end_to_end(tmp_path):
    r = run("demo", "-o", str(tmp_path / "demo"), "--duration", "3", "--image-scale", "0.05", "--image-rate", "3")
    d = tmp_path / "demo"
    for f in ("flight.mcap", "flight.summary.json", "replay/coverage.parquet", "replay/summary.json",
              "coverage.rrd", "report/report.html", "register.sqlite"):
        assert (d / f).exists(), f
    assert "Rerun recording:" in r.stdout and "flight log:" in r.stdout and "inspection report:" in r.stdout
