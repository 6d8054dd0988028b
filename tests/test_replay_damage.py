"""Damaged and awkward logs: truncation, corruption, unknown types, NaN poses, out-of-order records,
missing topics, topic remapping, absurd image sizes."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport import messages as m
from tunnelreport.errors import BadInput, LogError
from tunnelreport.replay import contract as C
from tunnelreport.replay.reader import LogDamageError, decode_image, open_log
from tunnelreport.replay.writer import FlightLogWriter

NS = 1_000_000_000
T0 = 10 * NS


def _odo_log(path, n=2000, chunk_size=16 << 10, **kw):
    rng = np.random.default_rng(0)
    st = T0 + np.arange(n) * (NS // 200)
    with FlightLogWriter(path, {"preset": "p"}, chunk_size=chunk_size, **kw) as w:
        w.add_attachment("tunnel.toml", b"x = 1\n", "application/toml", log_time_ns=T0)
        for a in range(0, n, 200):
            s = slice(a, a + 200)
            q = np.tile([0, 0, 0, 1.0], (len(st[s]), 1))
            w.write_odometry_batch("/odometry", st[s], rng.normal(size=(len(st[s]), 3)), q, q[:, :3], q[:, :3])
            w.write_range_batch("/range", st[s][::4], np.full(len(st[s][::4]), 2.0))
    return st


def test_truncated_log_keeps_everything_before_the_cut(tmp_path):
    p = tmp_path / "f.mcap"
    _odo_log(p)
    full = [t for t, _ in open_log(p).messages()]
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    log = open_log(cut)
    got = []
    with pytest.raises(LogDamageError) as ei:
        for t, _ in log.messages():
            got.append(t)
    e = ei.value
    assert isinstance(e, LogError) and e.exit_code == 2
    assert 0 < e.offset < int(len(data) * 0.6)
    assert got and got == full[: len(got)] and e.last_good_ns == got[-1]
    assert len(got) > 0.4 * len(full)
    assert "truncated" in str(e) and str(e.offset) in str(e)
    with pytest.raises(LogDamageError):
        log.topics()
    # allow_partial: same messages, a warning instead of an exception
    part = open_log(cut, allow_partial=True)
    assert [t for t, _ in part.messages()] == got
    assert part.stats.damage == (e.offset, got[-1]) and "truncated" in part.stats.warnings[0]
    assert part.metadata()["tunnelreport"]["preset"] == "p"
    assert part.attachment("tunnel.toml") == b"x = 1\n"
    counts = {t.name: t.count for t in part.topics()}
    assert counts["/odometry"] + counts["/range"] == len(got)


def test_cut_inside_a_record_header_and_before_any_chunk(tmp_path):
    p = tmp_path / "f.mcap"
    _odo_log(p, n=400)
    data = p.read_bytes()
    for n_bytes in (12, 40, 200):
        q = tmp_path / f"c{n_bytes}.mcap"
        q.write_bytes(data[:n_bytes])
        with pytest.raises(LogDamageError) as ei:
            list(open_log(q).messages())
        assert ei.value.last_good_ns is None and ei.value.offset <= n_bytes


def test_corrupt_chunk_is_reported_with_its_offset(tmp_path):
    p = tmp_path / "f.mcap"
    _odo_log(p)
    data = bytearray(p.read_bytes())
    i = len(data) // 2
    data[i] ^= 0xFF
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    got = []
    with pytest.raises(LogDamageError) as ei:
        for t, _ in open_log(bad).messages():
            got.append(t)
    assert ei.value.offset <= i and got and ei.value.last_good_ns == got[-1]
    # info reads only the index: it does not see the damage; info --check reads every record and does
    from typer.testing import CliRunner

    from tunnelreport.cli import app

    assert CliRunner().invoke(app, ["info", str(bad), "--json"]).exit_code == 0
    r = CliRunner().invoke(app, ["info", str(bad), "--check", "--json"])
    assert isinstance(r.exception, LogDamageError) and r.exception.exit_code == 2
    assert f"at byte {ei.value.offset}" in str(r.exception)
    r = CliRunner().invoke(app, ["info", str(p), "--check", "--json"])
    import json

    assert r.exit_code == 0 and json.loads(r.output)["check"] == {"records_read": 2000 + 500, "damage": None}


def test_unknown_types_are_counted_and_nan_poses_skipped(tmp_path):
    from mcap.writer import Writer

    p = tmp_path / "u.mcap"
    ts = C.typestore()
    T = ts.types
    # a type our reader does not know (sensor_msgs/Temperature) next to odometry with a NaN pose
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        s_t = w.register_schema("sensor_msgs/msg/Temperature", "ros2msg",
                                C.typestore().generate_msgdef("sensor_msgs/msg/Temperature", ros_version=2)[0].encode())
        s_o = w.register_schema(C.T_ODOMETRY, "ros2msg", C.msgdef(C.T_ODOMETRY).encode())
        c_t = w.register_channel("/temperature", "cdr", s_t)
        c_o = w.register_channel("/odometry", "cdr", s_o)
        hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="x")
        temp = ts.serialize_cdr(T["sensor_msgs/msg/Temperature"](header=hdr, temperature=20.0, variance=0.0),
                                "sensor_msgs/msg/Temperature")
        from tunnelreport.replay.cdr import OdometryLayout

        lay = OdometryLayout("odom", "base_link")
        pos = np.array([[0, 0, 0], [np.nan, 0, 0], [1, 2, 3], [np.inf, 0, 0.0]])
        rows = lay.encode(np.arange(4) * 10 + NS, pos, np.tile([0, 0, 0, 1.0], (4, 1)), np.zeros((4, 3)),
                          np.zeros((4, 3)))
        for i in range(4):
            t = NS + i * 10
            w.add_message(c_t, t, bytes(temp), t)
            w.add_message(c_o, t + 1, rows[i].tobytes(), t + 1)
        w.finish()
    log = open_log(p)
    got = list(log.messages())
    assert [x.position.tolist() for _, x in got] == [[0, 0, 0], [1, 2, 3]]
    assert log.stats.unknown == 4 and log.stats.unknown_types == {"sensor_msgs/msg/Temperature": 4}
    assert log.stats.nonfinite == 2
    assert {t.name for t in log.topics()} == {"/temperature", "/odometry"}


def _range_log(p, times: list[int], ranges: np.ndarray, max_range: float) -> None:
    """One /range channel with records in exactly this file order (log time = stamp = T0 + t)."""
    from mcap.writer import Writer

    from tunnelreport.replay.cdr import RangeLayout

    rows = RangeLayout("r", 1).encode(np.array(times), ranges, 0.5, max_range, 0.03)
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(C.T_RANGE, "ros2msg", C.msgdef(C.T_RANGE).encode())
        cid = w.register_channel("/range", "cdr", sid)
        for t, r in zip(times, rows, strict=True):
            w.add_message(cid, T0 + t, r.tobytes(), T0 + t)
        w.finish()


def test_out_of_order_records_are_reordered_and_counted(tmp_path):
    p = tmp_path / "ooo.mcap"
    # one chunk, records in this file order; 600 ns comes after 6.5 s was delivered: beyond the window
    times = [100, 300, 200, 400, 350, 500, 5 * NS, 6500 * NS // 1000, 600]
    _range_log(p, times, np.ones(len(times)), 15.0)
    log = open_log(p, reorder_window_ns=NS)
    got = [t - T0 for t, _ in log.messages()]
    assert got == [100, 200, 300, 350, 400, 500, 5 * NS, 6500 * NS // 1000]
    assert log.stats.reordered == 3 and log.stats.late_dropped == 1


def _reorder_reference(times: list[int], window: int) -> tuple[list[int], int, int]:
    """The reader's contract with one heap: (delivered times, reordered, late_dropped)."""
    import heapq

    heap: list = []
    out: list[int] = []
    max_seen = last_out = -(2**63)
    reordered = late = 0
    for n, t in enumerate(times):
        if t < max_seen:
            reordered += 1
        else:
            max_seen = t
        if t < last_out:
            late += 1
            continue
        heapq.heappush(heap, (t, n))
        while heap and heap[0][0] <= max_seen - window:
            last_out = heapq.heappop(heap)[0]
            out.append(last_out)
    out += [heapq.heappop(heap)[0] for _ in range(len(heap))]
    return out, reordered, late


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=1, max_size=60), st.integers(0, 12))
def test_reordering_matches_a_single_heap(tmp_path_factory, steps, window):
    """Records arriving in any order (ties, late ones, ones beyond the window) come out as one heap over the
    window would deliver them."""
    times = [(s * 7919) % 41 + (i // 3) * 5 for i, s in enumerate(steps)]  # jittered, slowly rising
    p = tmp_path_factory.mktemp("ro") / "ro.mcap"
    _range_log(p, times, np.arange(len(times), dtype=float) + 1.0, 1e9)
    log = open_log(p, reorder_window_ns=window)
    got = [(t - T0, x.range_m) for t, x in log.messages()]
    want, reordered, late = _reorder_reference(times, window)
    assert [t for t, _ in got] == want
    # equal stamps leave in arrival order (the range value is the arrival index + 1)
    for (t0, r0), (t1, r1) in zip(got, got[1:], strict=False):
        assert t0 < t1 or r0 < r1
    assert (log.stats.reordered, log.stats.late_dropped) == (reordered, late)


def test_require_topics_lists_what_is_present(tmp_path):
    p = tmp_path / "f.mcap"
    _odo_log(p, n=200)
    log = open_log(p)
    log.require_topics(["/odometry", "/range"])
    with pytest.raises(LogError, match=r"missing required topic\(s\) /depth/points; present: /odometry, /range"):
        log.require_topics(["/odometry", "/depth/points"])


def test_topic_map_file_renames_topics(tmp_path):
    p = tmp_path / "f.mcap"
    with FlightLogWriter(p, {}) as w:
        z = np.zeros((3, 3))
        w.write_odometry_batch("/mavros/odom", T0 + np.arange(3), z, np.tile([0, 0, 0, 1.0], (3, 1)), z, z)
        w.write(m.Range(T0, 1.0, topic="/lidar_lite/range"))
    tm = tmp_path / "topics.toml"
    tm.write_text('[topics]\n"/mavros/odom" = "/odometry"\n"/lidar_lite/range" = "/range"\n')
    tmap = C.load_topic_map(tm)
    assert tmap == {"/mavros/odom": "/odometry", "/lidar_lite/range": "/range"}
    log = open_log(p, tmap)
    assert {(t.name, t.file_topic) for t in log.topics()} == {("/odometry", "/mavros/odom"),
                                                              ("/range", "/lidar_lite/range")}
    got = list(log.messages(topics=["/odometry"]))
    assert len(got) == 3 and all(x.topic == "/odometry" for _, x in got)
    log.require_topics(["/odometry", "/range"])


@pytest.mark.parametrize("text, what", [
    ("[topics]\n\"/a\" = 3\n", "must map to a string"),
    ("[topics]\n\"a\" = \"/b\"\n", "not an absolute topic"),
    ("[topics]\n\"/a\" = \"/c\"\n\"/b\" = \"/c\"\n", "both map to"),
    ("[other]\n", "unknown table"),
    ("topics = 3\n", "needs a [topics] table"),
    ("[topics\n", "not valid TOML"),
])
def test_bad_topic_map_files(tmp_path, text, what):
    f = tmp_path / "t.toml"
    f.write_text(text)
    with pytest.raises(BadInput, match=what.replace("[", r"\[")):
        C.load_topic_map(f)
    with pytest.raises(BadInput, match="not found"):
        C.load_topic_map(tmp_path / "missing.toml")


def test_topic_map_conflict_with_existing_topic(tmp_path):
    p = tmp_path / "f.mcap"
    with FlightLogWriter(p, {}) as w:
        w.write(m.Range(T0, 1.0, topic="/range"))
        w.write(m.Range(T0, 2.0, topic="/other/range"))
    with pytest.raises(BadInput, match="also has /range"):
        open_log(p, {"/other/range": "/range"}).topics()


def _png_header(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def test_decode_image_rejects_absurd_sizes_before_decoding():
    bomb = m.Image(0, "thermal", "mono16", data=_png_header(100_000, 100_000) + b"\x00" * 16, format="png")
    with pytest.raises(BadInput, match="100000x100000"):
        decode_image(bomb)
    jpeg = b"\xff\xd8\xff\xc0\x00\x11\x08" + struct.pack(">HH", 60000, 60000) + b"\x03" + b"\x00" * 9
    with pytest.raises(BadInput, match="60000x60000"):
        decode_image(m.Image(0, "front", "rgb8", data=jpeg, format="jpeg"))
    with pytest.raises(BadInput, match="unsupported or corrupt"):
        decode_image(m.Image(0, "front", "rgb8", data=b"GIF89a....", format="gif"))
    with pytest.raises(BadInput, match="do not decode"):
        decode_image(m.Image(0, "t", "mono16", data=_png_header(4, 4), format="png"))


def test_missing_and_unrecognised_files(tmp_path):
    with pytest.raises(LogError, match="not found"):
        open_log(tmp_path / "nope.mcap")
    (tmp_path / "x.mcap").write_bytes(b"hello world, not mcap")
    with pytest.raises(LogError, match="not a flight log"):
        open_log(tmp_path / "x.mcap")
    (tmp_path / "e.mcap").write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        open_log(tmp_path / "e.mcap")


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 6), st.booleans(), st.booleans())
def test_pointcloud_any_layout(seed, n_extra, big_endian, f64):
    """x/y/z found by name at any offsets, any point_step, row padding, either endianness and float width."""
    from types import SimpleNamespace

    from tunnelreport.replay.reader import pointcloud_xyz

    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 4)), int(rng.integers(0, 6))
    size = 8 if f64 else 4
    names = ["x", "y", "z"] + [f"e{i}" for i in range(n_extra)]
    rng.shuffle(names)
    offs = {nm: i * size for i, nm in enumerate(names)}
    step = len(names) * size + int(rng.integers(0, 5))
    row_step = w * step + int(rng.integers(0, 7))
    pts = rng.normal(size=(h * w, 3))
    buf = np.zeros((h, row_step), np.uint8)
    dt = (">" if big_endian else "<") + ("f8" if f64 else "f4")
    for r in range(h):
        for c in range(w):
            for k, nm in enumerate("xyz"):
                o = c * step + offs[nm]
                buf[r, o:o + size] = np.frombuffer(np.array(pts[r * w + c, k], dtype=dt).tobytes(), np.uint8)
    fields = [SimpleNamespace(name=nm, offset=offs[nm], datatype=8 if f64 else 7, count=1) for nm in names]
    got = pointcloud_xyz(h, w, step, row_step, fields, big_endian, buf.tobytes())
    assert got.dtype == np.float32 and got.shape == (h * w, 3)
    assert np.array_equal(got, pts.astype(dt).astype(np.float32))


def test_pointcloud_rejects_short_data_and_drops_nan():
    from types import SimpleNamespace

    from tunnelreport.replay.reader import pointcloud_xyz

    f = [SimpleNamespace(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    with pytest.raises(ValueError, match="only 12 bytes"):
        pointcloud_xyz(1, 2, 12, 24, f, False, bytes(12))
    with pytest.raises(ValueError, match="limit"):
        pointcloud_xyz(100_000, 100_000, 12, 1_200_000, f, False, bytes(12))
    data = np.array([[1, 2, 3], [np.nan, 0, 0]], "<f4").tobytes()
    assert pointcloud_xyz(1, 2, 12, 24, f, False, data).tolist() == [[1, 2, 3]]


def test_raw_image_row_padding_and_big_endian():
    from tunnelreport.replay.reader import image_pixels

    px = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    rows = np.zeros((3, 10), np.uint8)  # step 10 = 8 bytes of pixels + 2 padding
    rows[:, :8] = px.astype(">u2").view(np.uint8).reshape(3, 8)
    got, enc = image_pixels(3, 4, "16UC1", 1, 10, rows.tobytes())
    assert enc == "mono16" and np.array_equal(got, px) and got.dtype == np.uint16
    with pytest.raises(ValueError, match="only"):
        image_pixels(3, 4, "mono16", 0, 8, bytes(20))
    with pytest.raises(ValueError, match="unsupported image encoding"):
        image_pixels(1, 1, "yuv422", 0, 2, bytes(2))
