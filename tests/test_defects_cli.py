"""``tunnelreport detect --images DIR -o OUT``: one mask per image, bad inputs rejected, others kept."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
from typer.testing import CliRunner

from tunnelreport.cli import app


def _crack_image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = (128 + 6 * rng.standard_normal((120, 160))).astype(np.float32)
    t = np.linspace(0, 1, 200)
    pts = np.stack([10 + 140 * t, 60 + 15 * np.sin(2 * np.pi * t)], 1)
    lay = np.zeros_like(img, np.uint8)
    cv2.polylines(lay, [np.round(pts).astype(np.int32)], False, 1, 2)
    img[lay > 0] -= 60
    return np.clip(img, 0, 255).astype(np.uint8)


def _huge_png_header(w: int, h: int) -> bytes:
    """A PNG whose IHDR declares w x h pixels (the data is a stub: it must be rejected before decoding)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def _main(*args: str) -> subprocess.CompletedProcess:
    """Run the real entry point (BadInput -> one line on stderr, exit 2)."""
    return subprocess.run([sys.executable, "-m", "tunnelreport.cli", *args], capture_output=True, text=True)


def test_detect_writes_one_mask_per_image(tmp_path):
    src = tmp_path / "imgs"
    src.mkdir()
    cv2.imwrite(str(src / "a.jpg"), _crack_image(1))
    cv2.imwrite(str(src / "b.png"), cv2.cvtColor(_crack_image(2), cv2.COLOR_GRAY2BGR))
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["detect", "--images", str(src), "-o", str(out), "--method", "classical",
                                 "--gsd-mm", "0.5"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.glob("*.png")) == ["a.png", "b.png"]
    for stem in "ab":
        m = cv2.imread(str(out / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert m.shape == (120, 160) and m.dtype == np.uint8 and m.any()
    s = json.loads((out / "cracks.json").read_text())
    assert [i["image"] for i in s["images"]] == ["a.jpg", "b.png"]
    assert s["images"][0]["cracks"][0]["length_mm"] > 0.5 * 140 * 0.8


def test_bad_inputs_rejected_others_kept(tmp_path):
    src = tmp_path / "imgs"
    src.mkdir()
    cv2.imwrite(str(src / "good.png"), _crack_image(3))
    (src / "huge.png").write_bytes(_huge_png_header(200_000, 100_000))
    (src / "notes.png").write_text("not an image")
    out = tmp_path / "out"
    r = _main("detect", "--images", str(src), "-o", str(out), "--method", "classical")
    assert r.returncode == 2, r.stderr
    assert "2 of 3 inputs rejected" in r.stderr and "Traceback" not in r.stderr
    assert [p.name for p in out.glob("*.png")] == ["good.png"]
    rej = json.loads((out / "cracks.json").read_text())["rejected"]
    assert len(rej) == 2 and any("huge.png" in x and "declares" in x for x in rej)
    assert not list(out.glob(".*part"))


def test_flight_mode_missing_log_exits_2(tmp_path):
    r = _main("detect", str(tmp_path / "flight.mcap"), "-o", str(tmp_path / "o"))
    assert r.returncode == 2
    assert "flight log not found" in r.stderr and "Traceback" not in r.stderr


def test_flight_mode_on_a_tiny_flight(tiny_camera_log, tmp_path):
    out = tmp_path / "det"
    r = _main("detect", str(tiny_camera_log), "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert "defects" in s and isinstance(s["defects"], list)
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["defects"] == s["defects"]
    for d in s["defects"]:
        assert {"type", "chainage_m", "ring_m", "severity"} <= set(d)
