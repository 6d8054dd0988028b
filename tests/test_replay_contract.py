"""A small log with every contract topic passes the shared contract checker; ``tunnelreport info``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tunnelreport.replay.fake import write_fake_flight

REPO = Path(__file__).resolve().parents[1]


def _check_log() -> Path | None:
    base = os.environ.get("TUNNELREPORT_SHARED")
    for d in ([Path(base)] if base else []) + [REPO.parent / "shared"]:
        p = d / "tools" / "check_log.py"
        if p.exists():
            return p
    return None


@pytest.fixture(scope="module")
def fake_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("contract") / "fake.mcap"
    counts = write_fake_flight(p, duration_s=2.0)
    return p, counts


def test_fake_flight_passes_check_log(fake_log):
    tool = _check_log()
    if tool is None:
        pytest.skip("shared check_log.py not found (set TUNNELREPORT_SHARED)")
    r = subprocess.run([sys.executable, str(tool), str(fake_log[0])], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("log ok: 20 topics")


def test_info_json(fake_log):
    from tunnelreport.cli import app

    p, counts = fake_log
    r = CliRunner().invoke(app, ["info", str(p), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    topics = {t["topic"]: t for t in s["topics"]}
    assert {k: v["count"] for k, v in topics.items()} == counts
    assert topics["/odometry"]["rate_hz"] == pytest.approx(200, rel=0.01)
    assert topics["/depth/points"]["rate_hz"] == pytest.approx(10, rel=0.01)
    assert s["duration_s"] == pytest.approx(1.995)
    assert s["metadata"]["tunnelreport"]["preset"] == "fake"
    assert {a["name"] for a in s["attachments"]} == {"ground_truth_defects.json", "tunnel.toml"}


def test_info_table_and_topic_map(fake_log, tmp_path):
    from tunnelreport.cli import app

    tm = tmp_path / "t.toml"
    tm.write_text('[topics]\n"/range" = "/down/range"\n')
    r = CliRunner().invoke(app, ["info", str(fake_log[0]), "--topics", str(tm)])
    assert r.exit_code == 0, r.output
    assert "/odometry" in r.output and "/down/range" in r.output and "Attachments" in r.output


@pytest.mark.parametrize("kind", ["missing", "truncated", "garbage"])
def test_info_bad_file_exits_2_with_one_line(fake_log, tmp_path, kind):
    p = tmp_path / f"{kind}.mcap"
    if kind == "truncated":
        p.write_bytes(fake_log[0].read_bytes()[:50_000])
    elif kind == "garbage":
        p.write_bytes(b"\x00" * 100)
    r = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "info", str(p)], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tunnelreport: error:") and str(p) in lines[0]
