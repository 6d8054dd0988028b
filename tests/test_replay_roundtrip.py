"""Writer -> file -> readers: the mcap library (mcap_ros2 decoder), rosbags AnyReader and our reader
agree with each other and with what was written; bulk CDR equals rosbags' serialiser byte for byte."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tunnelreport import messages as m
from tunnelreport.replay import contract as C
from tunnelreport.replay.cdr import AttitudeCommandLayout, OdometryLayout, RangeLayout, decode_odometry
from tunnelreport.replay.kernels import scatter_rows, scatter_rows_ref
from tunnelreport.replay.reader import decode_image, open_log
from tunnelreport.replay.writer import FlightLogWriter

NS = 1_000_000_000
T0 = 100 * NS


def _plain(o):
    """Nested plain Python of a decoded ROS message (mcap_ros2 or rosbags objects)."""
    if isinstance(o, bytes | bytearray | memoryview):
        return bytes(o)
    if isinstance(o, np.ndarray):
        return o.tobytes() if o.dtype == np.uint8 else [float(x) for x in o.ravel()]
    if isinstance(o, list | tuple):
        if o and all(isinstance(x, int) for x in o) and len(o) > 16:
            return bytes(o)
        return [_plain(x) for x in o]
    if isinstance(o, float | int | str | bool):
        return float(o) if isinstance(o, float) else o
    if dataclasses.is_dataclass(o):
        names = [f.name for f in dataclasses.fields(o)]
    else:
        names = getattr(o, "__slots__", None) or [k for k in vars(o) if not k.startswith("_")]
    # rosbags lists message constants (upper case) as dataclass fields; mcap_ros2 does not
    return {k: _plain(getattr(o, k)) for k in names if not k.startswith("_") and not k.isupper()}


def _jpeg(rng: np.random.Generator) -> bytes:
    import cv2

    return cv2.imencode(".jpg", rng.integers(0, 255, (8, 8, 3), dtype=np.uint8))[1].tobytes()


def _sample_messages(rng: np.random.Generator) -> list[m.Message]:
    """Internal messages of every type at 10 Hz over 1 s (odometry goes through the bulk path)."""
    out: list[m.Message] = [m.TFMessage((m.Transform(T0, "base_link", "front_optical_frame", np.array([0.1, 0, 0.2]),
                                                     np.array([-0.5, 0.5, -0.5, 0.5])),), static=True,
                                        topic=C.TF_STATIC)]
    for i in range(10):
        t = T0 + i * NS // 10
        out += [
            m.Range(t, float(np.float32(1.0 + 0.25 * i)), frame_id="rangefinder_link"),
            m.Range(t + 1, float("inf")),
            m.PointCloud(t, rng.normal(size=(20, 3)).astype(np.float32)),
            m.CameraInfo(t, "front", 64, 48, np.array([[50.0, 0, 32], [0, 51, 24], [0, 0, 1]]),
                         D=np.array([0.1, -0.01, 0.001, 0.002, 0.0])),
            m.Image(t, "thermal", "mono16", pixels=rng.integers(29000, 31000, (12, 16)).astype(np.uint16)),
            m.Image(t, "front", "rgb8", data=_jpeg(rng), format="jpeg"),
            m.AttitudeCommand(t, 0.01 * i, -0.02, 0.1, 0.3),
            m.Reference(t, rng.normal(size=3), rng.normal(size=3), 0.3),
            m.PlannerGoal(t, rng.normal(size=3), -1.2),
            m.AprilTagDetection(t, 4, rng.normal(size=3), np.array([0, 0, 0.6, 0.8]), 0.16),
            m.TFMessage((m.Transform(t, "map", "odom", rng.normal(size=3), np.array([0, 0, 0, 1.0])),), static=False),
        ]
    return out


def _write(path: Path, msgs: list[m.Message], odo: dict, **kw) -> None:
    with FlightLogWriter(path, {"preset": "test", "seed": "3"}, **kw) as w:
        w.write_odometry_batch("/odometry", odo["st"], odo["p"], odo["q"], odo["v"], odo["w"])
        for msg in msgs:
            w.write(msg)
        w.add_attachment("tunnel.toml", b'name = "t"\n', "application/toml")
        w.add_metadata("flight", {"duration_s": 1.0, "note": "x"})


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    rng = np.random.default_rng(7)
    n = 200
    odo = {"st": T0 + np.arange(n) * (NS // 200), "p": rng.normal(size=(n, 3)), "q": rng.normal(size=(n, 4)),
           "v": rng.normal(size=(n, 3)), "w": rng.normal(size=(n, 3))}
    msgs = _sample_messages(rng)
    path = tmp_path_factory.mktemp("rt") / "flight.mcap"
    _write(path, msgs, odo)
    return path, msgs, odo


def test_mcap_and_rosbags_decode_identically(flight):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    path = flight[0]
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        assert r.get_header().profile == "ros2"
        a = []
        for schema, channel, msg, dec in r.iter_decoded_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert msg.publish_time == msg.log_time
            a.append((channel.topic, msg.log_time, _plain(dec)))
    with AnyReader([path]) as rb:
        b = [(c.topic, t, _plain(rb.deserialize(raw, c.msgtype))) for c, t, raw in rb.messages()]
    assert len(a) == len(b) == 200 + 1 + 10 * 11
    assert [x[1] for x in a] == sorted(x[1] for x in a)  # file is in log-time order
    assert sorted(a, key=repr) == sorted(b, key=repr)


def test_bulk_odometry_fields_read_back_exactly(flight):
    from rosbags.highlevel import AnyReader

    path, _, odo = flight
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == "/odometry"]
        got = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)]
    assert len(got) == len(odo["st"])
    for i, o in enumerate(got):
        assert o.header.stamp.sec * NS + o.header.stamp.nanosec == odo["st"][i]
        assert (o.header.frame_id, o.child_frame_id) == ("odom", "base_link")
        p, q = o.pose.pose.position, o.pose.pose.orientation
        assert [p.x, p.y, p.z] == odo["p"][i].tolist()
        assert [q.x, q.y, q.z, q.w] == odo["q"][i].tolist()
        v, w = o.twist.twist.linear, o.twist.twist.angular
        assert [v.x, v.y, v.z, w.x, w.y, w.z] == odo["v"][i].tolist() + odo["w"][i].tolist()
        assert not o.pose.covariance.any()


def _expected(msg: m.Message) -> list[m.Message]:
    """What our reader returns for a written message (defaults filled, lossy fields as logged)."""
    r = dataclasses.replace
    if isinstance(msg, m.CameraInfo):
        return [r(msg, frame_id=C.optical_frame(msg.camera), topic=C.camera_info_topic(msg.camera))]
    if isinstance(msg, m.Image):
        return [r(msg, frame_id=C.optical_frame(msg.camera), topic=C.camera_image_topic(msg.camera, True),
                  pixels=None, format=msg.format or "png", data=msg.data if msg.data is not None else b"")]
    if isinstance(msg, m.PlannerGoal):
        return [r(msg, gain=0.0, cost=0.0)]  # PoseStamped has no place for gain/cost
    if isinstance(msg, m.AttitudeCommand | m.Range):
        return [msg]
    return [msg]


def _same(a: m.Message, b: m.Message) -> None:
    assert type(a) is type(b), (a, b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "transforms":
            assert len(x) == len(y)
            for u, v in zip(x, y, strict=True):
                _same(u, v)
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert np.array_equal(np.asarray(x), np.asarray(y)), (f.name, x, y)
        elif f.name == "yaw_rad":
            assert x == pytest.approx(y, abs=1e-12)
        elif f.name == "data" and isinstance(a, m.Image) and a.format == "png":
            continue  # compared through decoded pixels
        else:
            assert x == y, (f.name, x, y)


def test_reader_returns_written_internal_messages(flight):
    path, msgs, odo = flight
    log = open_log(path)
    got = list(log.messages())
    assert log.stats.unknown == log.stats.nonfinite == log.stats.decode_errors == 0
    odom = [(t, x) for t, x in got if isinstance(x, m.Odometry)]
    rest = [(t, x) for t, x in got if not isinstance(x, m.Odometry)]
    assert [t for t, _ in got] == sorted(t for t, _ in got)
    for i, (t, o) in enumerate(odom):
        assert t == o.stamp_ns == odo["st"][i]
        assert np.array_equal(o.position, odo["p"][i]) and np.array_equal(o.quat_xyzw, odo["q"][i])
        assert np.array_equal(o.linear_velocity, odo["v"][i]) and np.array_equal(o.angular_velocity, odo["w"][i])
    want = [e for x in sorted(msgs, key=_log_time) for e in _expected(x)]
    assert len(rest) == len(want)
    for (_, a), b in zip(rest, want, strict=True):
        _same(a, b)
        if isinstance(a, m.Image) and a.format == "png":
            orig = next(x for x in msgs if isinstance(x, m.Image) and x.stamp_ns == a.stamp_ns and x.pixels is not None)
            assert a.encoding == "mono16"
            assert np.array_equal(decode_image(a), orig.pixels)


def _flatten(got):
    """Messages with each OdometryBatch expanded into its Odometry messages (log time = stamp)."""
    out = []
    for t, x in got:
        if isinstance(x, m.OdometryBatch):
            out += [(int(x.stamp_ns[i]), x.message(i)) for i in range(len(x))]
        else:
            out.append((t, x))
    return out


def test_odometry_batches_hold_the_messages_one_by_one(flight, tmp_path):
    """odometry_batches=True: a chunk's odometry comes as OdometryBatch (after its other messages) with the
    values the per-message path gives, the other messages unchanged and in order; a chunk whose odometry
    changes layout (frame ids) and non-finite samples fall back / are dropped and counted as per message."""
    path, _, _ = flight
    for p in (path, _mixed_layout_log(tmp_path / "mixed.mcap")):
        log = open_log(p)
        want = list(log.messages())
        s0 = dataclasses.replace(log.stats)
        log2 = open_log(p)
        got = list(log2.messages(odometry_batches=True))
        batched = {x.topic for _, x in got if isinstance(x, m.OdometryBatch)}
        assert batched == ({"/odometry"} if p == path else {"/ground_truth/odometry"})  # (mixed: one by one)
        flat = _flatten(got)
        odo = lambda xs: [(t, x) for t, x in xs if isinstance(x, m.Odometry)]  # noqa: E731
        rest = lambda xs: [(t, x) for t, x in xs if not isinstance(x, m.Odometry)]  # noqa: E731
        assert [t for t, _ in rest(flat)] == [t for t, _ in rest(want)]
        for (_, x), (_, y) in zip(rest(flat), rest(want), strict=True):
            _same(x, y)
        a, b = odo(flat), odo(want)
        assert len(a) == len(b) > 0
        for (ta, x), (tb, y) in zip(sorted(a, key=lambda e: (e[1].topic, e[0])),
                                    sorted(b, key=lambda e: (e[1].topic, e[0])), strict=True):
            assert ta == tb == x.stamp_ns == y.stamp_ns and x.topic == y.topic
            assert (x.frame_id, x.child_frame_id) == (y.frame_id, y.child_frame_id)
            for f in ("position", "quat_xyzw", "linear_velocity", "angular_velocity"):
                assert getattr(x, f).tobytes() == getattr(y, f).tobytes()
        assert (log2.stats.messages, log2.stats.nonfinite) == (s0.messages, s0.nonfinite)


def _mixed_layout_log(p: Path) -> Path:
    """Odometry whose frame ids change inside a chunk, ground truth with a NaN sample, and a range."""
    z3 = np.zeros((6, 3))
    q = np.tile([0, 0, 0, 1.0], (6, 1))
    p3 = np.arange(18.0).reshape(6, 3)
    with FlightLogWriter(p, {}) as w:
        w.write(m.Odometry(T0, p3[0], q[0], z3[0], z3[0], "odom", "base_link"))
        w.write(m.Odometry(T0 + 10, p3[1], q[1], z3[1], z3[1], "odom_other", "base_link"))
        w.write(m.Range(T0 + 15, 1.0))
        bad = p3.copy()
        bad[2, 1] = np.nan
        w.write_odometry_batch("/ground_truth/odometry", T0 + np.arange(6) * 20, bad, q, z3, z3)
    return p


def _log_time(x: m.Message) -> int:
    if isinstance(x, m.TFMessage):
        return max(tr.stamp_ns for tr in x.transforms)
    return x.stamp_ns


def test_info_metadata_and_attachments(flight):
    log = open_log(flight[0])
    md = log.metadata()
    assert md["tunnelreport"]["preset"] == "test" and md["tunnelreport"]["version"]
    assert md["flight"] == {"duration_s": "1.0", "note": "x"}
    assert [a.name for a in log.attachments()] == ["tunnel.toml"]
    assert log.attachment("tunnel.toml") == b'name = "t"\n'
    topics = {t.name: t for t in log.topics()}
    assert topics["/odometry"].count == 200 and topics["/odometry"].type == C.T_ODOMETRY
    assert topics["/apriltags"].type == C.T_APRILTAG_ARRAY
    assert log.duration_s == pytest.approx(0.995)


def test_time_and_topic_filters(flight):
    log = open_log(flight[0])
    got = list(log.messages(topics=["/range"], start_ns=T0 + NS // 2, end_ns=T0 + 8 * NS // 10))
    assert [t for t, _ in got] == [T0 + 5 * NS // 10, T0 + 5 * NS // 10 + 1, T0 + 6 * NS // 10,
                                   T0 + 6 * NS // 10 + 1, T0 + 7 * NS // 10, T0 + 7 * NS // 10 + 1]
    assert all(isinstance(x, m.Range) for _, x in got)


def test_keep_predicate_thins_a_topic_before_decoding(flight):
    log = open_log(flight[0])
    odometry = [t for t, x in log.messages(topics=["/range", "/odometry"]) if not isinstance(x, m.Range)]
    asked: list[int] = []

    def every_other(t: int) -> bool:
        asked.append(t)
        return len(asked) % 2 == 1

    got = list(log.messages(topics=["/range", "/odometry"], keep={"/range": every_other}))
    ranges = [t for t, x in got if isinstance(x, m.Range)]
    assert ranges == asked[::2] and len(asked) == sum(1 for _, x in log.messages(topics=["/range"]))
    assert [t for t, x in got if not isinstance(x, m.Range)] == odometry  # other topics untouched
    assert log.stats.thinned == len(asked) // 2


def test_image_compression_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    rgb = np.zeros((32, 40, 3), np.uint8)
    rgb[:, :20] = [200, 30, 10]  # flat colour blocks survive JPEG almost exactly (away from the edge)
    rgb[:, 20:] = [10, 40, 220]
    mono = np.full((32, 40), 128, np.uint8)
    th = rng.integers(0, 65535, (10, 12)).astype(np.uint16)
    p = tmp_path / "img.mcap"
    with FlightLogWriter(p, {}) as w:
        w.write(m.Image(T0, "front", "rgb8", pixels=rgb))
        w.write(m.Image(T0, "left", "mono8", pixels=mono))
        w.write(m.Image(T0, "thermal", "mono16", pixels=th))
    with FlightLogWriter(tmp_path / "raw.mcap", {}, compress_images=False) as w:
        w.write(m.Image(T0, "front", "rgb8", pixels=rgb))
        w.write(m.Image(T0, "thermal", "mono16", pixels=th))
    got = {x.camera: x for _, x in open_log(p).messages()}
    assert got["front"].format == "jpeg" and got["front"].encoding == "rgb8"
    dec = decode_image(got["front"]).astype(int)  # RGB order, not OpenCV's BGR
    assert np.abs(dec[:, :12] - [200, 30, 10]).max() <= 4 and np.abs(dec[:, 28:] - [10, 40, 220]).max() <= 4
    assert got["left"].encoding == "mono8" and np.abs(decode_image(got["left"]).astype(int) - 128).max() <= 1
    assert got["thermal"].format == "png" and got["thermal"].encoding == "mono16"
    assert np.array_equal(decode_image(got["thermal"]), th)
    raw = {x.camera: x for _, x in open_log(tmp_path / "raw.mcap").messages()}
    assert raw["front"].topic == "/cameras/front/image_raw"
    assert np.array_equal(raw["front"].pixels, rgb) and np.array_equal(raw["thermal"].pixels, th)


@pytest.mark.parametrize("frames", [("odom", "base_link"), ("", ""), ("o", "abc"), ("map_long_frame", "b")])
def test_bulk_cdr_equals_rosbags(frames):
    ts = C.typestore()
    T = ts.types
    rng = np.random.default_rng(0)
    n = 4
    st = rng.integers(0, 2**40, n)
    p, q, v, w = (rng.normal(size=(n, k)) for k in (3, 4, 3, 3))
    cov = rng.normal(size=36)
    rows = OdometryLayout(*frames).encode(st, p, q, v, w, pose_covariance=cov, twist_covariance=cov * 2)
    rr = RangeLayout(frames[0], 1).encode(st, np.array([1.5, np.inf, -np.inf, 2.0]), 0.5, 15.0, 0.035)
    cc = AttitudeCommandLayout(frames[0]).encode(st, p[:, 0], p[:, 1], p[:, 2], v[:, 0])

    def hdr(s):
        s = int(s)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s // NS, nanosec=s % NS),
                                        frame_id=frames[0])

    for i in range(n):
        V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        o = T[C.T_ODOMETRY](
            header=hdr(st[i]), child_frame_id=frames[1],
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](*p[i]), orientation=Q(*q[i])), covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                linear=V3(*v[i]), angular=V3(*w[i])), covariance=cov * 2))
        assert bytes(ts.serialize_cdr(o, C.T_ODOMETRY)) == rows[i].tobytes()
        d = decode_odometry(rows[i].tobytes())
        assert d[0] == st[i] and d[1:3] == frames and np.array_equal(d[3][7:43], cov)
        r = T[C.T_RANGE](header=hdr(st[i]), radiation_type=1, field_of_view=0.035, min_range=0.5, max_range=15.0,
                         range=[1.5, np.inf, -np.inf, 2.0][i])
        assert bytes(ts.serialize_cdr(r, C.T_RANGE)) == rr[i].tobytes()
        c = T[C.T_ATTITUDE_COMMAND](header=hdr(st[i]), roll=p[i, 0], pitch=p[i, 1], yaw_rate=p[i, 2],
                                    vertical_velocity=v[i, 0])
        assert bytes(ts.serialize_cdr(c, C.T_ATTITUDE_COMMAND)) == cc[i].tobytes()


def _chunk_reference(data: bytes) -> tuple[list[tuple[int, int, int, int]], str | None]:
    """The chunk's records through mcapio.iter_chunk_records (the Python reference) and the reader's check."""
    import struct

    from tunnelreport.replay import mcapio

    ch = mcapio.ChunkHeader(0, 0, 0, len(data), 0, "", data)
    out: list[tuple[int, int, int, int]] = []
    try:
        for op, rb in mcapio.iter_chunk_records(ch, data):
            cid, t = -1, 0
            if op == 5:
                if len(rb) < 22:
                    return out, "message record too short"
                cid, _, t, _ = struct.unpack_from("<HIQQ", rb, 0)
            out.append((op, len(rb), cid, t))
    except mcapio.McapDamage as e:
        return out, e.what
    return out, None


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([3, 4, 5, 5, 5, 9]), st.binary(max_size=40)), max_size=12),
       st.integers(0, 30), st.booleans())
def test_chunk_records_match_the_record_walk(records, cut, garble):
    """The one-pass record index of a chunk equals the record-by-record walk: opcodes, lengths, channel ids
    and log times, and where and why a cut or garbled chunk stops (header cut, record past the end, message
    record shorter than its header)."""
    import struct

    from tunnelreport.replay import kernels as RK

    buf = bytearray()
    starts = []
    for op, body in records:
        buf += struct.pack("<BQ", op, len(body))
        starts.append(len(buf))
        buf += body
    if garble and buf:
        buf[len(buf) // 2] ^= 0xFF  # may turn a length into a huge one
    data = bytes(buf[:max(0, len(buf) - cut)])
    want, why = _chunk_reference(data)
    recs, status = RK.chunk_records(data)
    got = [tuple(int(x) for x in r) for r in recs]
    # (log times as int64 bits: one of 2^63 ns or more, past the year 2262, comes out negative)
    assert [(g[0], g[2], g[3], g[4] % 2**64) for g in got] == [(w[0], w[1], w[2], w[3] % 2**64) for w in want]
    # body offsets: each record's body follows its 9-byte header
    p = 0
    for g in got:
        assert g[1] == p + 9
        p = g[1] + g[2]
    assert (None if status == RK.REC_OK else RK.REC_WHAT[status]) == why


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=12), st.integers(0, 2**32 - 1))
def test_scatter_rows_matches_reference(widths, seed):
    rng = np.random.default_rng(seed)
    L = widths[0]
    n = len(widths)
    rows = rng.integers(0, 256, size=(n, L), dtype=np.uint8)
    slots = rng.permutation(n)
    dest = slots * L + rng.integers(0, 3)  # rows land at permuted, non-overlapping places
    a = np.zeros(n * L + 3, np.uint8)
    b = a.copy()
    scatter_rows(a, rows, dest)
    scatter_rows_ref(b, rows, dest)
    assert np.array_equal(a, b)


def test_out_of_order_writes_are_merged_in_time_order(tmp_path):
    from mcap.reader import make_reader

    p = tmp_path / "o.mcap"
    z3 = np.zeros((5, 3))
    q = np.tile([0, 0, 0, 1.0], (5, 1))
    with FlightLogWriter(p, {}) as w:
        w.write_odometry_batch("/odometry", T0 + np.arange(5) * 100, z3, q, z3, z3)
        w.write(m.Range(T0 + 250, 1.0))  # earlier than the newest odometry: merged in between
        w.write_odometry_batch("/ground_truth/odometry", T0 + np.array([400, 0, 200, 100, 300]), z3, q, z3, z3)
        assert w.stats.late == 0
    with open(p, "rb") as f:
        times = [(msg.log_time, ch.topic) for _, ch, msg in make_reader(f).iter_messages(log_time_order=False)]
    assert [t for t, _ in times] == sorted(t for t, _ in times)
    assert times[6] == (T0 + 250, "/range")  # after the two messages of each of 0, 100, 200 ns


def test_failed_write_leaves_no_file(tmp_path):
    p = tmp_path / "bad.mcap"
    with pytest.raises(RuntimeError), FlightLogWriter(p, {}) as w:
        w.write(m.Range(T0, 1.0))
        raise RuntimeError("simulated crash")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(TypeError), FlightLogWriter(p, {}) as w:
        w.write("not a message")  # type: ignore[arg-type]
    assert not p.exists() and list(tmp_path.iterdir()) == []


@settings(max_examples=60, deadline=None)
@given(frame=st.text(st.characters(min_codepoint=48, max_codepoint=122), max_size=13),
       model=st.sampled_from(["plumb_bob", "equidistant", "", "rational_polynomial"]),
       nd=st.integers(0, 9), rng_val=st.sampled_from([1.5, float("inf"), float("-inf"), float("nan"), 0.123]),
       seed=st.integers(0, 2**32 - 1))
def test_fast_range_and_camera_info_decoders_equal_rosbags(frame, model, nd, rng_val, seed):
    """The reader's hand-written Range / CameraInfo / AttitudeCommand / PoseStamped decoders give the messages its
    rosbags path gives
    (every alignment: frame ids and model names of each length mod 4 and 8, D of 0-9 coefficients), and
    hand bytes they do not take (truncated, padded wrong, big-endian) back to rosbags."""
    from tunnelreport.replay.cdr import decode_attitude_command, decode_camera_info, decode_pose_stamped, decode_range
    from tunnelreport.replay.reader import (
        _conv_camera_info,
        _conv_command,
        _conv_goal,
        _conv_range,
        _fast_decoder,
        _Skip,
    )

    ts = C.typestore()
    T = ts.types
    rng = np.random.default_rng(seed)
    s = int(rng.integers(0, 2**40))
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s // NS, nanosec=s % NS),
                                   frame_id=frame)
    r = T[C.T_RANGE](header=hdr, radiation_type=int(rng.integers(0, 2)), field_of_view=float(rng.uniform(0, 1)),
                     min_range=0.5, max_range=15.0, range=rng_val)
    ci = T[C.T_CAMERA_INFO](
        header=hdr, height=int(rng.integers(1, 5000)), width=int(rng.integers(1, 5000)), distortion_model=model,
        d=rng.normal(size=nd), k=rng.normal(size=9), r=rng.normal(size=9), p=rng.normal(size=12), binning_x=1,
        binning_y=2, roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=1, y_offset=2, height=3, width=4,
                                                                do_rectify=True))
    cmd = T[C.T_ATTITUDE_COMMAND](header=hdr, roll=float(rng.normal()), pitch=float(rng.normal()),
                                  yaw_rate=float(rng.normal()), vertical_velocity=rng_val)
    q = rng.normal(size=4)
    goal = T[C.T_POSE_STAMPED](header=hdr, pose=T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(rng.normal()), y=rng_val, z=1.0),
        orientation=T["geometry_msgs/msg/Quaternion"](*(q / np.linalg.norm(q)))))
    for typ, msg, conv, dec in ((C.T_RANGE, r, _conv_range, decode_range),
                                (C.T_CAMERA_INFO, ci, _conv_camera_info, decode_camera_info),
                                (C.T_ATTITUDE_COMMAND, cmd, _conv_command, decode_attitude_command),
                                (C.T_POSE_STAMPED, goal, _conv_goal, decode_pose_stamped)):
        raw = bytes(ts.serialize_cdr(msg, typ))
        topic = {C.T_RANGE: "/range", C.T_CAMERA_INFO: "/cameras/front/camera_info",
                 C.T_POSE_STAMPED: "/planner/goal"}.get(typ, "/control/command")
        des = lambda b, typ=typ: ts.deserialize_cdr(b, typ)  # noqa: E731
        fast = _fast_decoder(typ, topic, conv, des)
        assert dec(raw) is not None
        try:
            want = conv(des(raw), topic)
        except _Skip:
            with pytest.raises(_Skip):
                fast(raw)
            continue
        assert repr(_plain(fast(raw))) == repr(_plain(want))  # (repr: nan equals nan)
        for bad in (raw[:-5], raw + b"\x00" * 5, b"\x01" + raw[1:]):
            assert dec(bad) is None


@settings(max_examples=60, deadline=None)
@given(extra=st.lists(st.tuples(st.text(st.characters(min_codepoint=97, max_codepoint=122), min_size=1, max_size=9),
                                st.sampled_from([2, 4, 7, 8])), max_size=3),
       xyz64=st.booleans(), first=st.booleans(), pad=st.sampled_from([0, 4]), h=st.integers(0, 3),
       w=st.integers(0, 40), nan=st.booleans(), seed=st.integers(0, 2**32 - 1))
def test_pointcloud_xyz_reads_the_written_points(extra, xyz64, first, pad, h, w, nan, seed):
    """A PointCloud2 read through the reader gives the points written: x y z float32 (adjacent: the strided-view
    path) or float64, before or after other fields, padded points and rows, empty clouds, non-finite rows
    dropped."""
    from tunnelreport.replay.reader import _conv_cloud

    ts = C.typestore()
    T = ts.types
    rng = np.random.default_rng(seed)
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=4), frame_id="d")
    size = {2: 1, 4: 2, 7: 4, 8: 8}
    fields, off = [], 0
    other = [(f"q{name}", dt) for name, dt in extra]  # (never x, y or z)
    xyz = [(k, 8 if xyz64 else 7) for k in "xyz"]
    for name, dt in (xyz + other if first else other + xyz):
        off += (-off) % size[dt]
        fields.append(T["sensor_msgs/msg/PointField"](name=name, offset=off, datatype=dt, count=1))
        off += size[dt]
    point_step = off + pad
    row_step = w * point_step + (pad if h > 1 else 0)
    data = rng.integers(0, 256, h * row_step, dtype=np.uint8)
    pts = rng.normal(size=(h * w, 3)).astype(np.float64 if xyz64 else np.float32)
    if nan and len(pts):
        pts[rng.integers(0, len(pts))] = np.nan
    for r in range(h):
        for c in range(w):
            for q, f in enumerate(fields[:3] if first else fields[-3:]):
                at = r * row_step + c * point_step + f.offset
                data[at:at + pts.itemsize] = np.frombuffer(pts[r * w + c, q].tobytes(), np.uint8)
    msg = T[C.T_POINTCLOUD2](header=hdr, height=h, width=w, fields=fields, is_bigendian=False, point_step=point_step,
                             row_step=row_step, data=data, is_dense=not nan)
    raw = bytes(ts.serialize_cdr(msg, C.T_POINTCLOUD2))
    got = _conv_cloud(ts.deserialize_cdr(raw, C.T_POINTCLOUD2), "/depth/points")[0]
    want = pts[np.isfinite(pts).all(axis=1)].astype(np.float32)
    assert got.points.dtype == np.float32 and np.array_equal(got.points, want)
    # the hand-written CDR decoder: the same message, and bytes it does not take go to rosbags
    from tunnelreport.replay.cdr import decode_pointcloud2
    from tunnelreport.replay.reader import _fast_decoder

    fast = _fast_decoder(C.T_POINTCLOUD2, "/depth/points", _conv_cloud,
                         lambda b: ts.deserialize_cdr(b, C.T_POINTCLOUD2))
    assert decode_pointcloud2(raw) is not None
    f = fast(raw)[0]
    assert (f.stamp_ns, f.frame_id, f.topic) == (got.stamp_ns, got.frame_id, got.topic)
    assert f.points.dtype == np.float32 and np.array_equal(f.points, want)
    for bad in (raw[:-5], raw + b"\x00" * 5, b"\x01" + raw[1:]):
        assert decode_pointcloud2(bad) is None


@settings(max_examples=40, deadline=None)
@given(frames=st.lists(st.tuples(st.sampled_from(["odom", "", "o", "map_long_frame", "abcdefg"]),
                                 st.sampled_from(["base_link", "", "b", "xyz"])), min_size=1, max_size=8),
       seed=st.integers(0, 2**32 - 1))
def test_cached_layout_odometry_decoder_equals_the_long_way_and_rosbags(frames, seed):
    """OdometryDecoder (one struct unpack for messages laid out as the last one) gives what
    decode_odometry_pose_twist gives for a stream whose frame ids change (every alignment), hands bad bytes
    back (None), and the reader's fast Odometry / Reference messages equal its rosbags path's."""
    from tunnelreport.replay.cdr import OdometryDecoder, decode_odometry_pose_twist
    from tunnelreport.replay.reader import _conv_odometry, _conv_reference, _fast_decoder, _Skip

    ts = C.typestore()
    T = ts.types
    rng = np.random.default_rng(seed)
    dec = OdometryDecoder()
    fast = {tp: _fast_decoder(C.T_ODOMETRY, tp, conv, lambda b: ts.deserialize_cdr(b, C.T_ODOMETRY))
            for tp, conv in (("/odometry", _conv_odometry), (C.CONTROL_REFERENCE, _conv_reference))}
    for frame, child in frames + frames[:1]:
        s = int(rng.integers(0, 2**40))
        vals = rng.normal(size=13)
        if rng.random() < 0.2:
            vals[int(rng.integers(0, 13))] = float(rng.choice([np.nan, np.inf]))
        V3 = T["geometry_msgs/msg/Vector3"]
        o = T[C.T_ODOMETRY](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s // NS, nanosec=s % NS),
                                            frame_id=frame), child_frame_id=child,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](*vals[0:3]), orientation=T["geometry_msgs/msg/Quaternion"](
                    *vals[3:7])), covariance=rng.normal(size=36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                linear=V3(*vals[7:10]), angular=V3(*vals[10:13])), covariance=rng.normal(size=36)))
        raw = bytes(ts.serialize_cdr(o, C.T_ODOMETRY))
        for b in (raw, raw[:-9], b"\x01" + raw[1:], raw):
            want = decode_odometry_pose_twist(b)
            got = dec(b)
            if want is None:
                assert got is None
                continue
            assert got[:3] == want[:3] and repr(got[3]) == repr(want[3] + want[4])
        for tp, conv in (("/odometry", _conv_odometry), (C.CONTROL_REFERENCE, _conv_reference)):
            try:
                ref = conv(ts.deserialize_cdr(raw, C.T_ODOMETRY), tp)
            except _Skip:
                with pytest.raises(_Skip):
                    fast[tp](raw)
                continue
            assert repr(_plain(fast[tp](raw))) == repr(_plain(ref))


@settings(max_examples=300, deadline=None)
@given(st.floats(width=32, allow_nan=False) | st.floats(-3e38, 3e38))
def test_f32_decimal_is_the_shortest_decimal_of_the_float32(x):
    """A float32 field as the readers return it: the float32's value rounds back to itself, and it is
    numpy's shortest round-trip repr of that float32 (what rosbags' float32 gives, printed as a decimal)."""
    y = m.f32_decimal(x)
    assert np.float32(y) == np.float32(x)
    assert repr(y) == repr(float(np.format_float_positional(np.float32(x), unique=True, trim="-")))
    assert m.f32_decimal(0.035) == 0.035 and m.f32_decimal(15.0) == 15.0
