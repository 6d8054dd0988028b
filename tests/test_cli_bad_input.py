"""Bad command-line input across commands: one readable line, exit 2, checked before the work starts, and
what was already written kept (``--json`` output valid JSON)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from tunnelreport.cli import app


@pytest.fixture(scope="module")
def noimg_log(tmp_path_factory):
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    log = tmp_path_factory.mktemp("noimg") / "noimg.mcap"
    simulate_to_log(SimConfig(duration_s=1.0, images=False), log)
    return log


def _err(r) -> str:
    """The one-line message of a command that failed on bad input (``cli.main`` prints it and exits 2)."""
    from tunnelreport.errors import TunnelReportError

    e = r.exception
    assert isinstance(e, TunnelReportError) and e.exit_code == 2, (r.exit_code, r.output, e)
    assert "\n" not in str(e)
    return str(e)


def test_the_console_entry_prints_one_line_and_exits_2(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "tunnelreport.cli", "gsd", "--distance", "inf"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == ["tunnelreport: error: --distance must be a finite distance > 0 m, got inf"]


def test_outputs_that_cannot_be_written_fail_before_the_work(tmp_path, noimg_log):
    a_file = tmp_path / "taken.txt"
    a_file.write_text("x")
    a_dir = tmp_path / "adir"
    a_dir.mkdir()
    cli = CliRunner()
    assert "not a folder" in _err(cli.invoke(app, ["replay", str(noimg_log), "-o", str(a_file)]))
    assert "is a folder" in _err(cli.invoke(app, ["replay", str(noimg_log), "-o", str(tmp_path / "r"),
                                                  "--rerun", str(a_dir)]))
    assert not (tmp_path / "r").exists()  # nothing replayed
    assert "is a folder" in _err(cli.invoke(app, ["simulate", "--no-images", "--duration", "0.5", "-o", str(a_dir)]))
    assert "is a file" in _err(cli.invoke(app, ["simulate", "--no-images", "--duration", "0.5", "-o",
                                                str(a_file / "f.mcap")]))
    assert "is a folder" in _err(cli.invoke(app, ["view", str(noimg_log), "--save", str(a_dir)]))
    for cmd in (["detect", str(noimg_log)], ["report", str(noimg_log)], ["evaluate", "--runs", "1"]):
        assert "not a folder" in _err(cli.invoke(app, [*cmd, "-o", str(a_file)]))
    assert a_file.read_text() == "x" and not any(a_dir.iterdir())


def test_bad_values_are_one_line_and_exit_2(tmp_path, noimg_log):
    cli = CliRunner()
    for d in ("inf", "0", "-1", "nan"):
        assert "--distance" in _err(cli.invoke(app, ["gsd", "--distance", d, "--json"]))
    out = cli.invoke(app, ["gsd", "--distance", "2.5", "--json"])
    assert out.exit_code == 0 and json.loads(out.output)[0]["gsd_mm"] > 0
    assert "unknown 'bogus'" in _err(cli.invoke(app, ["detect", str(noimg_log), "--method", "bogus",
                                                      "-o", str(tmp_path / "d")]))
    assert "unknown 'bogus'" in _err(cli.invoke(app, ["report", str(noimg_log), "--method", "bogus",
                                                      "-o", str(tmp_path / "rep")]))
    for c in ("0", "1.5", "nan"):
        assert "--crack-contrast" in _err(cli.invoke(app, ["detect", str(noimg_log), "--crack-contrast", c,
                                                           "-o", str(tmp_path / "d")]))
    for g in ("0", "inf", "nan"):
        for cmd in ("detect", "report"):
            assert "--max-crack-gsd" in _err(cli.invoke(app, [cmd, str(noimg_log), "--max-crack-gsd", g,
                                                              "-o", str(tmp_path / cmd)]))
    assert "--crack-contrast" in _err(cli.invoke(app, ["report", str(noimg_log), "--crack-contrast", "2",
                                                       "-o", str(tmp_path / "rep")]))
    assert not (tmp_path / "rep").exists()  # checked before the replay
    assert "--max-height" in _err(cli.invoke(app, ["simulate", "--no-images", "--max-height", "-1",
                                                   "-o", str(tmp_path / "s.mcap")]))
    ev = ["evaluate", "--runs", "1", "--duration", "1", "--oracle-runs", "0", "-o", str(tmp_path / "ev")]
    assert "unknown tunnel preset 'nosuch'" in _err(cli.invoke(app, [*ev, "--tunnel", "nosuch"]))
    assert "--methods is empty" in _err(cli.invoke(app, [*ev, "--methods", " , "]))
    assert "ours given more than once" in _err(cli.invoke(app, [*ev, "--methods", "ours,ours"]))
    assert "2.5 given more than once" in _err(cli.invoke(app, [*ev, "--methods", "ours", "--d-sensed", "2.5,2.50"]))
    assert "tcp://HOST:PORT" in _err(cli.invoke(app, [*ev, "--methods", "ours", "--scheduler", "bogus"]))
    assert not (tmp_path / "ev").exists()


def test_detect_on_a_log_without_images_says_so_and_keeps_its_summary(tmp_path, noimg_log):
    r = CliRunner().invoke(app, ["detect", str(noimg_log), "-o", str(tmp_path / "d")])
    assert "no camera images" in _err(r)
    s = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert s["images_present"] is False and s["defects"] == []


def test_view_refuses_a_file_that_is_not_a_recording(tmp_path):
    bad = tmp_path / "bad.rrd"
    bad.write_text("not a recording")
    r = CliRunner().invoke(app, ["view", str(bad), "--save", str(tmp_path / "copy.rrd")])
    assert "not a Rerun recording" in _err(r) and not (tmp_path / "copy.rrd").exists()


def test_a_damaged_replay_says_so_once_and_keeps_its_outputs(tmp_path):
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    log = tmp_path / "six.mcap"
    simulate_to_log(SimConfig(duration_s=6.0, images=False), log)  # 4 chunks of about 1.5 s
    data = log.read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[: len(data) * 8 // 10])  # truncated in the third of four chunks (after 544 kB of attachments)
    r = CliRunner().invoke(app, ["replay", str(bad), "-o", str(tmp_path / "r"), "--no-shadow"])
    msg = _err(r)
    assert "at byte" in msg and f"the outputs in {tmp_path / 'r'} cover the flight up to it" in msg
    assert "warning" not in r.output  # the damage is not repeated as warnings
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["input"]["damage"] is not None and (tmp_path / "r" / "coverage.parquet").exists()
