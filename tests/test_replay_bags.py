"""ROS 1 .bag and ROS 2 .db3 fixtures written here with rosbags' writers read into the same internal
messages as our own MCAP log of the same flight."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tunnelreport import messages as m
from tunnelreport.replay import contract as C
from tunnelreport.replay.reader import open_log
from tunnelreport.replay.writer import FlightLogWriter

NS = 1_000_000_000
T0 = 50 * NS


def _flight() -> list[m.Message]:
    rng = np.random.default_rng(11)
    out: list[m.Message] = [m.TFMessage((m.Transform(T0, "base_link", "front_optical_frame", np.array([0.1, 0, 0]),
                                                     np.array([-0.5, 0.5, -0.5, 0.5])),), static=True,
                                        topic=C.TF_STATIC)]
    for i in range(6):
        t = T0 + i * NS // 5
        out += [
            m.Odometry(t, rng.normal(size=3), np.array([0, 0, np.sin(0.1 * i), np.cos(0.1 * i)]), rng.normal(size=3),
                       rng.normal(size=3)),
            m.Range(t, 1.5 + 0.25 * i),
            m.PointCloud(t, rng.normal(size=(7, 3)).astype(np.float32)),
            m.CameraInfo(t, "front", 16, 12, np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])),
            m.Image(t, "left", "mono8", pixels=rng.integers(0, 255, (12, 16), dtype=np.uint8)),
            m.TFMessage((m.Transform(t, "map", "odom", rng.normal(size=3), np.array([0, 0, 0, 1.0])),), static=False),
            m.AttitudeCommand(t, 0.1, 0.2, 0.3, 0.4),
        ]
    return out


def _same(a, b) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "transforms":
            for u, v in zip(x, y, strict=True):
                _same(u, v)
        elif isinstance(x, np.ndarray):
            assert np.array_equal(x, y), f.name
        else:
            assert x == y, (f.name, x, y)


@pytest.fixture(scope="module")
def mcap_flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    p = d / "f.mcap"
    with FlightLogWriter(p, {}, compress_images=False) as w:
        for msg in _flight():
            w.write(msg)
    return d, p, list(open_log(p).messages())


def test_ros2_db3_reads_like_the_mcap(mcap_flight):
    """Copy the CDR payloads into a rosbag2 sqlite3 bag (latched /tf_static) with rosbags' writer: read through
    rosbags, decoded by the hand-written CDR decoders where the bag defines the types as the contract does."""
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    from rosbags.rosbag2 import Writer

    d, p, want = mcap_flight
    bag = d / "db3bag"
    never = QosTime(2**31 - 1, 2**32 - 1)
    latched = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, never, never,
                  QosLiveliness.AUTOMATIC, never, False)
    with AnyReader([p]) as r, Writer(bag, version=8) as w:
        conns = {}
        for c in r.connections:
            qos = [latched] if c.topic == C.TF_STATIC else []
            conns[c.id] = w.add_connection(c.topic, c.msgtype, typestore=C.typestore(), offered_qos_profiles=qos)
        for c, t, raw in r.messages():
            w.write(conns[c.id], t, raw)
    assert (bag / "db3bag.db3").exists()
    log = open_log(bag)
    assert log.kind == "rosbag2"
    assert {C.T_ODOMETRY, C.T_POINTCLOUD2, C.T_RANGE} <= log._src._fast_types  # (the hand-written CDR decoders)
    got = list(log.messages())
    assert len(got) == len(want)
    for (ta, a), (tb, b) in zip(got, want, strict=True):
        assert ta == tb
        _same(a, b)
    assert {t.name: t.count for t in log.topics()}["/odometry"] == 6
    assert open_log(bag / "db3bag.db3").kind == "rosbag2"  # the .db3 file itself opens its folder


@pytest.mark.parametrize("compression", [None, "message"])
def test_ros2_mcap_bag_folder_reads_like_the_mcap(mcap_flight, compression):
    """A rosbag2 folder with MCAP storage (metadata.yaml + .mcap) written by rosbags: read with this package's
    MCAP reader (odometry batches included) and its custom_data as metadata; with rosbag2's own compression
    (per message here) through rosbags. The same messages either way."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.writer import CompressionFormat, CompressionMode

    from tunnelreport.replay.reader import _McapSource

    d, p, want = mcap_flight
    bag = d / f"mcapbag_{compression}"
    w = Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP)
    if compression:
        w.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)  # (before the bag opens)
    with AnyReader([p]) as r, w:
        w.set_custom_data("flight", "tunnel-7")
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=C.typestore()) for c in r.connections}
        for c, t, raw in r.messages():
            w.write(conns[c.id], t, raw)
    log = open_log(bag)
    assert log.kind == "rosbag2" and isinstance(log._src, _McapSource) == (compression is None)
    assert log.metadata()["rosbag2"] == {"flight": "tunnel-7"}
    got = list(log.messages())
    assert [t for t, _ in got] == [t for t, _ in want]
    for (_, a), (_, b) in zip(got, want, strict=True):
        _same(a, b)
    batched = list(open_log(bag).messages(odometry_batches=True))
    assert any(isinstance(x, m.OdometryBatch) for _, x in batched) == (compression is None)


def test_empty_log(tmp_path):
    p = tmp_path / "empty.mcap"
    with FlightLogWriter(p, {"preset": "none"}):
        pass
    log = open_log(p)
    assert log.topics() == [] and log.duration_s == 0.0 and list(log.messages()) == []
    assert log.start_ns is None and log.metadata()["tunnelreport"]["preset"] == "none"


def _ros1_bag(path, msgs: list[m.Message]) -> None:
    """Write ``msgs`` as a ROS 1 bag with Noetic types (Header.seq, upper-case CameraInfo fields, tf/tfMessage)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf/msg/tfMessage"))
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = ts.types

    def hdr(s, frame):
        return T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=s // NS, nanosec=s % NS),
                                        frame_id=frame)

    def v3(a, cls="geometry_msgs/msg/Vector3"):
        return T[cls](x=a[0], y=a[1], z=a[2])

    def quat(q):
        return T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])

    with Writer(path) as w:
        conns: dict = {}

        def put(topic, typ, obj, t, latching=0):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts, latching=latching)
            w.write(conns[topic], t, ts.serialize_ros1(obj, typ))

        for x in msgs:
            if isinstance(x, m.Odometry):
                o = T["nav_msgs/msg/Odometry"](
                    header=hdr(x.stamp_ns, x.frame_id), child_frame_id=x.child_frame_id,
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                        position=v3(x.position, "geometry_msgs/msg/Point"), orientation=quat(x.quat_xyzw)),
                        covariance=np.zeros(36)),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                        linear=v3(x.linear_velocity), angular=v3(x.angular_velocity)), covariance=np.zeros(36)))
                put(x.topic, "nav_msgs/msg/Odometry", o, x.stamp_ns)
            elif isinstance(x, m.Range):
                put(x.topic, "sensor_msgs/msg/Range", T["sensor_msgs/msg/Range"](
                    header=hdr(x.stamp_ns, x.frame_id), radiation_type=1, field_of_view=x.field_of_view_rad,
                    min_range=x.min_range_m, max_range=x.max_range_m, range=x.range_m), x.stamp_ns)
            elif isinstance(x, m.PointCloud):
                # x, y, z plus an intensity field and padding: point_step 20, z before y in memory
                n = len(x.points)
                buf = np.zeros((n, 20), np.uint8)
                buf[:, 0:4] = x.points[:, 0:1].astype("<f4").view(np.uint8)
                buf[:, 4:8] = x.points[:, 2:3].astype("<f4").view(np.uint8)
                buf[:, 12:16] = x.points[:, 1:2].astype("<f4").view(np.uint8)
                PF = T["sensor_msgs/msg/PointField"]
                fields = [PF(name="x", offset=0, datatype=7, count=1), PF(name="z", offset=4, datatype=7, count=1),
                          PF(name="intensity", offset=8, datatype=7, count=1),
                          PF(name="y", offset=12, datatype=7, count=1)]
                put(x.topic, "sensor_msgs/msg/PointCloud2", T["sensor_msgs/msg/PointCloud2"](
                    header=hdr(x.stamp_ns, x.frame_id), height=1, width=n, fields=fields, is_bigendian=False,
                    point_step=20, row_step=20 * n, data=buf.reshape(-1), is_dense=True), x.stamp_ns)
            elif isinstance(x, m.CameraInfo):
                P = np.zeros((3, 4))
                P[:, :3] = x.K
                RO = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                           do_rectify=False)
                put(C.camera_info_topic(x.camera), "sensor_msgs/msg/CameraInfo", T["sensor_msgs/msg/CameraInfo"](
                    header=hdr(x.stamp_ns, C.optical_frame(x.camera)), height=x.height, width=x.width,
                    distortion_model=x.distortion_model, D=np.asarray(x.D, float), K=x.K.reshape(9),
                    R=np.eye(3).reshape(9), P=P.reshape(12), binning_x=0, binning_y=0, roi=RO), x.stamp_ns)
            elif isinstance(x, m.Image):
                h, wd = x.pixels.shape
                put(C.camera_image_topic(x.camera, False), "sensor_msgs/msg/Image", T["sensor_msgs/msg/Image"](
                    header=hdr(x.stamp_ns, C.optical_frame(x.camera)), height=h, width=wd, encoding=x.encoding,
                    is_bigendian=0, step=wd, data=x.pixels.reshape(-1)), x.stamp_ns)
            elif isinstance(x, m.TFMessage):
                tfs = [T["geometry_msgs/msg/TransformStamped"](
                    header=hdr(tr.stamp_ns, tr.parent), child_frame_id=tr.child,
                    transform=T["geometry_msgs/msg/Transform"](translation=v3(tr.translation),
                                                               rotation=quat(tr.quat_xyzw))) for tr in x.transforms]
                # old-style tf/tfMessage on /tf, tf2 on /tf_static, latched
                typ = "tf2_msgs/msg/TFMessage" if x.static else "tf/msg/tfMessage"
                topic = C.TF_STATIC if x.static else C.TF
                put(topic, typ, T[typ](transforms=tfs), max(tr.stamp_ns for tr in x.transforms),
                    latching=int(x.static))


def test_ros1_bag_reads_into_the_same_messages(mcap_flight):
    d, _, want = mcap_flight
    bag = d / "flight.bag"
    msgs = [x for x in _flight() if not isinstance(x, m.AttitudeCommand)]  # no custom types in the ROS 1 bag
    _ros1_bag(bag, msgs)
    log = open_log(bag)
    assert log.kind == "rosbag1"
    got = list(log.messages())
    exp = [(t, x) for t, x in want if not isinstance(x, m.AttitudeCommand)]
    assert len(got) == len(exp)
    for (ta, a), (tb, b) in zip(got, exp, strict=True):
        assert ta == tb
        _same(a, b)
    types = {t.name: t.type for t in log.topics()}
    assert types["/tf"] == "tf/msg/tfMessage" and types["/odometry"] == "nav_msgs/msg/Odometry"


def test_truncated_ros1_bag_is_a_log_error(mcap_flight, tmp_path):
    from tunnelreport.errors import LogError

    src = mcap_flight[0] / "flight.bag"
    if not src.exists():
        _ros1_bag(src, [x for x in _flight() if not isinstance(x, m.AttitudeCommand)])
    data = src.read_bytes()
    bad = tmp_path / "cut.bag"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError):
        log = open_log(bad)
        list(log.messages())
