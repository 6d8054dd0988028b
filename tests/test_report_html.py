"""The HTML report: escaping, key sections from a tiny simulated flight, coverage-only, headless Chromium."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from tunnelreport.report.html import defects_csv, defects_geojson, render_report

EVIL = '<script>alert("x")</script><img src=x onerror=alert(1)>'


def test_every_log_string_is_escaped():
    det = {"images_present": True, "images": {EVIL: 1}, "counts": {"crack": 1},
           "defects": [{"id": 1, "type": "crack", "chainage_m": 1.0, "ring_m": 2.0, "length_mm": 10.0,
                        "width_mm": 0.5, "area_m2": None, "delta_t_k": None, "severity": "fine",
                        "source_image": f"{EVIL}@1", "views": 1}],
           "warnings": [EVIL], "crack_classes": [["fine", 1.0]]}
    html = render_report(tunnel=EVIL, flight=EVIL, detect=det, replay={"warnings": [EVIL]},
                         changes=[{"defect_id": 1, "kind": EVIL, "status": "new", "chainage_m": 1.0, "ring_m": 2.0,
                                   "reason": EVIL, "growth_mm": None, "growth_m2": None}])
    assert "<script>" not in html and "<img src=x" not in html
    assert "&lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt;" in html
    assert "script-src" not in html and "default-src 'none'" in html  # no script may run at all


def test_exports():
    rows = [{"id": 1, "type": "water_inlet", "chainage_m": 3.0, "ring_m": 4.0, "area_m2": 0.1, "severity": "damp spot",
             "point_map": [1.0, 2.0, 3.0]}]
    text = defects_csv(rows)
    r = list(csv.DictReader(text.splitlines()))
    assert r[0]["type"] == "water_inlet" and r[0]["area_m2"] == "0.1" and r[0]["length_mm"] == ""
    gj = defects_geojson(rows, "T")
    assert gj["features"][0]["geometry"]["coordinates"] == [3.0, 4.0]
    assert gj["features"][0]["properties"]["point_map"] == [1.0, 2.0, 3.0]


@pytest.fixture(scope="module")
def tiny_thermal_log(tmp_path_factory) -> Path:
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    p = tmp_path_factory.mktemp("rep") / "report_tiny.mcap"
    simulate_to_log(SimConfig(duration_s=3.0, image_scale=0.1, image_rate_hz=3.0), p)
    return p


@pytest.fixture(scope="module")
def tiny_report(tiny_thermal_log, tmp_path_factory):
    from tunnelreport.commands.report import report_flight

    out = tmp_path_factory.mktemp("rep_out")
    db = out / "register.sqlite"
    s1 = report_flight(tiny_thermal_log, out / "r1", db=str(db))
    s2 = report_flight(tiny_thermal_log, out / "r2", db=str(db))
    return out, s1, s2


def test_report_of_a_tiny_flight_has_the_key_sections(tiny_report):
    out, s1, s2 = tiny_report
    html = Path(s2["report"]).read_text(encoding="utf-8")
    for sec in ('id="summary"', 'id="coverage"', 'id="gsd-table"', 'id="defects"', 'id="changes"', 'id="inlets"'):
        assert sec in html, sec
    assert "data:image/png;base64," in html  # Figure 11 plots inlined
    assert "http://" not in html and "https://" not in html  # nothing to fetch
    assert "rome-sim" in html
    assert "Images analysed" in html and "images logged" in html and ">None<" not in html  # no Python None shown
    summ = json.loads((out / "r1" / "detect" / "summary.json").read_text())
    assert set(summ["counts"]) >= {"crack", "water_inlet"} and summ["images_present"]
    for d in summ["defects"]:
        assert {"type", "chainage_m", "ring_m", "severity", "width_mm"} <= set(d)
    assert "evaluation" in summ and {"precision", "recall", "f1"} <= set(summ["evaluation"])
    # the same flight recorded twice: nothing new the second time, every defect found again
    n = sum(summ["counts"].values())
    assert s1["changes"].get("new", 0) == n
    assert s2["changes"].get("new", 0) == 0 and s2["changes"].get("unchanged", 0) == n
    assert (out / "r2" / "defects.csv").exists() and (out / "r2" / "defects.geojson").exists()


def test_flight_without_images_gets_a_coverage_only_report(tmp_path):
    from tunnelreport.commands.report import report_flight
    from tunnelreport.sim.run import simulate_to_log
    from tunnelreport.sim.world import SimConfig

    log = tmp_path / "noimg.mcap"
    simulate_to_log(SimConfig(duration_s=2.0, image_scale=0.1, image_rate_hz=3.0, cameras=()), log)
    s = report_flight(log, tmp_path / "out", db=None)
    html = Path(s["report"]).read_text(encoding="utf-8")
    assert not s["images_present"]
    assert 'id="coverage-only"' in html and "coverage-only report" in html
    assert 'id="coverage"' in html and "data:image/png;base64," in html


CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium not installed (the Makefile's test set-up installs it)")
def test_report_renders_in_headless_chromium_without_errors(tiny_report, tmp_path):
    _, _, s2 = tiny_report
    page = Path(s2["report"]).resolve()
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0",
           "--virtual-time-budget=3000", "--dump-dom", page.as_uri()]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    dom = p.stdout
    for key in ('id="summary"', 'id="coverage"', 'id="gsd-table"', 'id="defects"', 'id="changes"', 'id="inlets"'):
        assert key in dom, key
    console = [ln for ln in p.stderr.splitlines() if "CONSOLE" in ln or "Refused to" in ln
               or "Failed to load" in ln or "net::ERR" in ln]
    assert not console, "\n".join(console)


def test_subpixel_crack_width_is_shown_as_approximate():
    row = {"id": 1, "type": "crack", "chainage_m": 1.0, "ring_m": 2.0, "length_mm": 300.0, "area_m2": None,
           "delta_t_k": None, "severity": "fine", "source_image": "right@1", "views": 1}
    det = {"images_present": True, "images": {"right": 1}, "counts": {"crack": 1}, "warnings": [],
           "crack_classes": [["fine", 1.0]]}
    html = render_report(tunnel="t", flight="f", detect={**det, "defects": [{**row, "width_mm": 0.62,
                                                                            "width_resolved": False}]})
    assert "width ≈ 0.62 mm (narrower than a pixel" in html
    html = render_report(tunnel="t", flight="f", detect={**det, "defects": [{**row, "width_mm": 2.4,
                                                                            "width_resolved": True}]})
    assert "width 2.4 mm" in html and "≈" not in html
