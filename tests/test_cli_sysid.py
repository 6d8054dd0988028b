"""An identification flight recovers Table 2 within 5 % through the sysid command."""

import json
import subprocess
import sys

import pytest

TABLE2 = {"roll": (1.097, 0.144), "pitch": (0.715, 0.088), "yaw_rate": (0.988, 0.172),
          "vertical_velocity": (0.756, 0.184)}


def run(*args, check=True):
    return subprocess.run([sys.executable, "-m", "tunnelreport.cli", *args], capture_output=True, text=True,
                          check=check)


def test_sysid_flight_recovers_table2(tmp_path):
    log = tmp_path / "sysid.mcap"
    run("simulate", "--planner", "sysid", "--no-images", "--duration", "34", "--seed", "2", "-o", str(log))
    fit = json.loads(run("sysid", str(log), "--json").stdout)
    for axis, (k, tau) in TABLE2.items():
        assert fit[axis]["k"] == pytest.approx(k, rel=0.05), axis
        assert fit[axis]["tau"] == pytest.approx(tau, rel=0.05), axis


def test_sysid_on_a_log_without_commands_exits_2(tmp_path):
    from tunnelreport.replay.writer import FlightLogWriter

    log = tmp_path / "empty.mcap"
    with FlightLogWriter(log, {}):
        pass
    r = run("sysid", str(log), check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "/odometry" in r.stderr
