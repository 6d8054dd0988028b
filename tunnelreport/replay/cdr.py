"""Bulk CDR encoding of fixed-layout ROS 2 messages with numpy, and a fast Odometry decoder.

A 1750 s simulated flight holds ~700k odometry messages; serialising them one by one with rosbags
(~30k msg/s) would dominate the simulator's run time. With fixed frame-id strings the CDR layout of
``nav_msgs/Odometry``, ``sensor_msgs/Range`` and the custom ``AttitudeCommand`` is fixed, so a batch
is a template row broadcast into an ``(N, L)`` byte array plus strided writes of the numeric fields
through a structured view. Byte-for-byte equality with rosbags' ``serialize_cdr`` is tested.

CDR (XCDR1, little endian): a 4-byte encapsulation header ``00 01 00 00``, then fields aligned to
their size relative to the end of that header; strings are ``uint32 length`` (with the NUL) + bytes
+ NUL.
"""

from __future__ import annotations

import struct

import numpy as np

from tunnelreport import messages as m

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
_NS = 1_000_000_000


def _align(n: int, a: int) -> int:
    return (n + a - 1) // a * a


class _Layout:
    """Builds a CDR template; offsets returned are relative to the start of the whole message."""

    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION_CDR_LE)

    @property
    def pos(self) -> int:  # position relative to the CDR payload start (alignment origin)
        return len(self.buf) - 4

    def align(self, a: int) -> None:
        self.buf.extend(b"\x00" * (_align(self.pos, a) - self.pos))

    def reserve(self, nbytes: int, align: int) -> int:
        self.align(align)
        off = len(self.buf)
        self.buf.extend(b"\x00" * nbytes)
        return off

    def string(self, s: str) -> None:
        b = s.encode("utf-8")
        self.align(4)
        self.buf.extend(struct.pack("<I", len(b) + 1) + b + b"\x00")

    def u8(self, v: int) -> None:
        self.buf.append(v & 0xFF)


def _stamp_fields(stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """builtin_interfaces/Time (int32 sec, uint32 nanosec) of integer nanosecond stamps (floor)."""
    s = np.asarray(stamps_ns, dtype=np.int64)
    sec, nsec = np.divmod(s, _NS)
    if sec.size and (sec.min() < -(2**31) or sec.max() >= 2**31):
        raise ValueError("stamp outside the int32 seconds range of builtin_interfaces/Time")
    return sec.astype(np.int32), nsec.astype(np.uint32)


def _fill(template: bytes, n: int, reserve: int, fields: dict[str, tuple[int, str, tuple[int, ...]]],
          values: dict[str, np.ndarray]) -> np.ndarray:
    """An ``(n, reserve + len(template))`` uint8 array: template rows with ``values`` written in."""
    L = reserve + len(template)
    rows = np.empty((n, L), dtype=np.uint8)
    rows[:, reserve:] = np.frombuffer(template, dtype=np.uint8)
    if reserve:
        rows[:, :reserve] = 0
    dt = np.dtype({
        "names": list(fields),
        "formats": [(f, shape) if shape else f for _, f, shape in fields.values()],
        "offsets": [reserve + off for off, _, _ in fields.values()],
        "itemsize": L,
    })
    view = rows.view(dt).reshape(n)
    for name, v in values.items():
        view[name] = v
    return rows


def _check_rows(name: str, a: np.ndarray, n: int, width: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (n, width):
        raise ValueError(f"{name}: expected shape ({n}, {width}), got {a.shape}")
    return a


class OdometryLayout:
    """Fixed CDR layout of nav_msgs/Odometry for given frame ids (covariances written as given)."""

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        lay = _Layout()
        self.off_stamp = lay.reserve(8, 4)
        lay.string(frame_id)
        lay.string(child_frame_id)
        # PoseWithCovariance: Point(3) + Quaternion(4) + covariance[36]; TwistWithCovariance: 3+3+36
        self.off_f64 = lay.reserve(85 * 8, 8)
        self.template = bytes(lay.buf)
        self.size = len(self.template)

    def encode(self, stamps_ns: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray,
               lin_vel: np.ndarray, ang_vel: np.ndarray, reserve: int = 0,
               pose_covariance: np.ndarray | None = None,
               twist_covariance: np.ndarray | None = None) -> np.ndarray:
        """``(N, reserve + size)`` uint8 rows, one serialised message each (``reserve`` bytes free)."""
        n = len(stamps_ns)
        sec, nsec = _stamp_fields(stamps_ns)
        o = self.off_f64
        fields = {"sec": (self.off_stamp, "<i4", ()), "nsec": (self.off_stamp + 4, "<u4", ()),
                  "p": (o, "<f8", (3,)), "q": (o + 3 * 8, "<f8", (4,)),
                  "v": (o + 43 * 8, "<f8", (3,)), "w": (o + 46 * 8, "<f8", (3,))}
        values = {"sec": sec, "nsec": nsec, "p": _check_rows("positions", positions, n, 3),
                  "q": _check_rows("quats_xyzw", quats_xyzw, n, 4),
                  "v": _check_rows("lin_vel", lin_vel, n, 3), "w": _check_rows("ang_vel", ang_vel, n, 3)}
        if pose_covariance is not None:
            fields["pc"] = (o + 7 * 8, "<f8", (36,))
            values["pc"] = np.broadcast_to(np.asarray(pose_covariance, float).reshape(-1, 36), (n, 36))
        if twist_covariance is not None:
            fields["tc"] = (o + 49 * 8, "<f8", (36,))
            values["tc"] = np.broadcast_to(np.asarray(twist_covariance, float).reshape(-1, 36), (n, 36))
        return _fill(self.template, n, reserve, fields, values)


class RangeLayout:
    """Fixed CDR layout of sensor_msgs/Range (Humble: no variance field)."""

    def __init__(self, frame_id: str, radiation_type: int) -> None:
        lay = _Layout()
        self.off_stamp = lay.reserve(8, 4)
        lay.string(frame_id)
        lay.u8(radiation_type)
        self.off_f32 = lay.reserve(16, 4)  # field_of_view, min_range, max_range, range
        self.template = bytes(lay.buf)
        self.size = len(self.template)

    def encode(self, stamps_ns: np.ndarray, ranges_m: np.ndarray, min_range_m: float, max_range_m: float,
               field_of_view_rad: float, reserve: int = 0) -> np.ndarray:
        n = len(stamps_ns)
        sec, nsec = _stamp_fields(stamps_ns)
        f = np.empty((n, 4), dtype=np.float32)
        f[:, 0], f[:, 1], f[:, 2] = field_of_view_rad, min_range_m, max_range_m
        f[:, 3] = np.asarray(ranges_m, dtype=np.float32).reshape(n)
        return _fill(self.template, n, reserve,
                     {"sec": (self.off_stamp, "<i4", ()), "nsec": (self.off_stamp + 4, "<u4", ()),
                      "f": (self.off_f32, "<f4", (4,))},
                     {"sec": sec, "nsec": nsec, "f": f})


class AttitudeCommandLayout:
    """Fixed CDR layout of tunnelreport_msgs/AttitudeCommand."""

    def __init__(self, frame_id: str = "base_link") -> None:
        lay = _Layout()
        self.off_stamp = lay.reserve(8, 4)
        lay.string(frame_id)
        self.off_f64 = lay.reserve(32, 8)
        self.template = bytes(lay.buf)
        self.size = len(self.template)

    def encode(self, stamps_ns: np.ndarray, roll_rad: np.ndarray, pitch_rad: np.ndarray,
               yaw_rate_rad_s: np.ndarray, vertical_velocity_m_s: np.ndarray, reserve: int = 0) -> np.ndarray:
        n = len(stamps_ns)
        sec, nsec = _stamp_fields(stamps_ns)
        f = np.empty((n, 4))
        for i, v in enumerate((roll_rad, pitch_rad, yaw_rate_rad_s, vertical_velocity_m_s)):
            f[:, i] = np.asarray(v, dtype=np.float64).reshape(n)
        return _fill(self.template, n, reserve,
                     {"sec": (self.off_stamp, "<i4", ()), "nsec": (self.off_stamp + 4, "<u4", ()),
                      "f": (self.off_f64, "<f8", (4,))},
                     {"sec": sec, "nsec": nsec, "f": f})


def _at(p: int, a: int) -> int:
    """Absolute offset ``p`` aligned to ``a`` relative to the CDR payload (which starts at byte 4)."""
    return 4 + _align(p - 4, a)


def _string(mv: memoryview, p: int) -> tuple[str, int] | None:
    """The CDR string at absolute offset ``p`` (aligned to 4 here) and the offset after it, or None."""
    p = _at(p, 4)
    if p + 4 > len(mv):
        return None
    (ln,) = struct.unpack_from("<I", mv, p)
    p += 4
    if ln == 0 or p + ln > len(mv):
        return None
    return bytes(mv[p:p + ln - 1]).decode("utf-8", "replace"), p + ln


def _header(mv: memoryview) -> tuple[int, str, int] | None:
    """(stamp_ns, frame_id, offset just after the frame_id string) of a little-endian CDR message that
    starts with a std_msgs/Header, or None (not little-endian CDR, or too short)."""
    if len(mv) < 16 or mv[0] != 0 or mv[1] != 1:
        return None
    sec, nsec = struct.unpack_from("<iI", mv, 4)
    f = _string(mv, 12)  # payload offset 8
    return None if f is None else (sec * _NS + nsec, f[0], f[1])


def _odometry_head(mv: memoryview) -> tuple[int, str, str, int] | None:
    """(stamp_ns, frame_id, child_frame_id, offset of the 85 float64) of a CDR Odometry, or None."""
    h = _header(mv)
    if h is None:
        return None
    stamp, frame_id, p = h
    c = _string(mv, p)
    if c is None:
        return None
    child, p = c
    p = _at(p, 8)
    if p + 85 * 8 > len(mv):
        return None
    return stamp, frame_id, child, p


def _u32s(mv: memoryview, p: int, count: int) -> tuple[tuple[int, ...], int] | None:
    """``count`` uint32 at absolute offset ``p`` (aligned to 4 here) and the offset after them, or None."""
    p = _at(p, 4)
    if p + 4 * count > len(mv):
        return None
    return struct.unpack_from(f"<{count}I", mv, p), p + 4 * count


_RANGE = struct.Struct("<4f")


def decode_range(raw: bytes | memoryview) -> tuple[int, str, int, float, float, float, float] | None:
    """A little-endian CDR sensor_msgs/Range without rosbags: ``(stamp_ns, frame_id, radiation_type,
    field_of_view, min_range, max_range, range)`` (float32 values as Python floats), or None when the bytes
    do not have exactly that layout (the caller then falls back to rosbags)."""
    mv = memoryview(raw)
    h = _header(mv)
    if h is None:
        return None
    stamp, frame_id, p = h
    pf = _at(p + 1, 4)  # the four float32 after radiation_type
    if not pf + 16 <= len(mv) <= pf + 19:  # (writers may pad the message to 4 bytes)
        return None
    return (stamp, frame_id, mv[p], *_RANGE.unpack_from(mv, pf))


class PointField:
    """A sensor_msgs/PointField as :func:`decode_pointcloud2` returns it (the attributes rosbags' has)."""

    __slots__ = ("count", "datatype", "name", "offset")

    def __init__(self, name: str, offset: int, datatype: int, count: int) -> None:
        self.name, self.offset, self.datatype, self.count = name, offset, datatype, count


_PC_MAX_FIELDS = 64


def decode_pointcloud2(raw: bytes | memoryview) -> tuple[int, str, int, int, list[PointField], bool, int, int,
                                                           memoryview] | None:
    """A little-endian CDR sensor_msgs/PointCloud2 without rosbags: ``(stamp_ns, frame_id, height, width,
    fields, is_bigendian, point_step, row_step, data)`` (``data`` a view of ``raw``), or None when the bytes
    do not have exactly that layout."""
    mv = memoryview(raw)
    h = _header(mv)
    if h is None:
        return None
    stamp, frame_id, p = h
    g = _u32s(mv, p, 3)  # height, width, number of fields
    if g is None or g[0][2] > _PC_MAX_FIELDS:
        return None
    (height, width, nf), p = g
    fields = []
    for _ in range(nf):
        s = _string(mv, p)
        off = None if s is None else _u32s(mv, s[1], 1)
        if off is None or off[1] >= len(mv):
            return None
        cnt = _u32s(mv, off[1] + 1, 1)  # after the datatype byte
        if cnt is None:
            return None
        fields.append(PointField(s[0], off[0][0], mv[off[1]], cnt[0][0]))
        p = cnt[1]
    if p >= len(mv):
        return None
    big = mv[p] != 0
    g = _u32s(mv, p + 1, 3)  # point_step, row_step, data length
    if g is None:
        return None
    (point_step, row_step, nd), p = g
    end = p + nd + 1  # data, is_dense
    if not end <= len(mv) <= end + 3:
        return None
    return stamp, frame_id, int(height), int(width), fields, big, int(point_step), int(row_step), mv[p:p + nd]


def _header_then_f64(raw: bytes | memoryview, st: struct.Struct) -> tuple[int, str, tuple] | None:
    """(stamp_ns, frame_id, values) of a little-endian CDR message that is a std_msgs/Header followed by the
    float64 block ``st`` and nothing else (up to 3 bytes of padding), or None."""
    mv = memoryview(raw)
    h = _header(mv)
    if h is None:
        return None
    stamp, frame_id, p = h
    p = _at(p, 8)
    if not p + st.size <= len(mv) <= p + st.size + 3:
        return None
    return stamp, frame_id, st.unpack_from(mv, p)


_POSE7 = struct.Struct("<7d")
_CMD = struct.Struct("<4d")


def decode_pose_stamped(raw: bytes | memoryview) -> tuple[int, str, tuple] | None:
    """A little-endian CDR geometry_msgs/PoseStamped without rosbags: ``(stamp_ns, frame_id, (x, y, z, qx, qy,
    qz, qw))``, or None when the bytes do not have exactly that layout."""
    return _header_then_f64(raw, _POSE7)


def decode_attitude_command(raw: bytes | memoryview) -> tuple[int, str, float, float, float, float] | None:
    """A little-endian CDR tunnelreport_msgs/AttitudeCommand without rosbags: ``(stamp_ns, frame_id, roll,
    pitch, yaw_rate, vertical_velocity)``, or None when the bytes do not have exactly that layout."""
    d = _header_then_f64(raw, _CMD)
    return None if d is None else (d[0], d[1], *d[2])


def decode_camera_info(raw: bytes | memoryview) -> tuple[int, str, int, int, str, np.ndarray, np.ndarray] | None:
    """A little-endian CDR sensor_msgs/CameraInfo without rosbags: ``(stamp_ns, frame_id, height, width,
    distortion_model, D (n,), K (3, 3))`` (copies), or None when the bytes do not have exactly that layout.
    R, P, binning and ROI are checked for length only."""
    mv = memoryview(raw)
    h = _header(mv)
    if h is None:
        return None
    stamp, frame_id, p = h
    n = len(mv)
    p = _at(p, 4)
    if p + 8 > n:
        return None
    height, width = struct.unpack_from("<II", mv, p)
    m = _string(mv, p + 8)
    if m is None:
        return None
    model, p = m
    p = _at(p, 4)
    if p + 4 > n:
        return None
    (nd,) = struct.unpack_from("<I", mv, p)
    p += 4
    if nd > 64:
        return None
    p = _at(p, 8)
    pk = p + 8 * nd
    end = pk + 8 * (9 + 9 + 12) + 4 * 6 + 1  # k r p, binning x y, roi x y h w, do_rectify
    if not end <= n <= end + 3:
        return None
    D = np.frombuffer(mv, dtype="<f8", count=nd, offset=p).astype(np.float64)
    K = np.frombuffer(mv, dtype="<f8", count=9, offset=pk).astype(np.float64).reshape(3, 3)
    return stamp, frame_id, int(height), int(width), model, D, K


def decode_odometry(raw: bytes | memoryview) -> tuple[int, str, str, np.ndarray] | None:
    """Decode a little-endian CDR nav_msgs/Odometry without rosbags.

    Returns ``(stamp_ns, frame_id, child_frame_id, f64 (85,))`` where the 85 float64 are position(3),
    quaternion xyzw(4), pose covariance(36), linear(3), angular(3), twist covariance(36); or None when
    the bytes are not little-endian CDR or too short (the caller then falls back to rosbags).
    """
    mv = memoryview(raw)
    h = _odometry_head(mv)
    if h is None:
        return None
    return h[0], h[1], h[2], np.frombuffer(mv, dtype="<f8", count=85, offset=h[3])


_POSE = struct.Struct("<7d")
_TWIST = struct.Struct("<6d")


def decode_odometry_pose_twist(raw: bytes | memoryview) -> tuple[int, str, str, tuple, tuple] | None:
    """Like :func:`decode_odometry` but only pose (x y z qx qy qz qw) and twist (vx vy vz wx wy wz) as
    tuples of floats: ~3x cheaper per message than numpy views for the reader's hot path."""
    mv = memoryview(raw)
    h = _odometry_head(mv)
    if h is None:
        return None
    p = h[3]
    return h[0], h[1], h[2], _POSE.unpack_from(mv, p), _TWIST.unpack_from(mv, p + 43 * 8)


class OdometryDecoder:
    """:func:`decode_odometry_pose_twist` for a stream of messages with the same frame ids (one channel).

    The bytes between the stamp and the float64 block (both frame-id strings and their padding) of the
    last message decoded the long way are kept with a ``struct.Struct`` of the whole layout; a message with
    those same bytes (and the CDR little-endian header, and the length) is then read in one unpack. Anything
    else takes the long way and becomes the new layout. Returns ``(stamp_ns, frame_id, child_frame_id,
    values)`` with values = position(3), quaternion xyzw(4), linear(3), angular(3) as floats, or None as
    :func:`decode_odometry_pose_twist` does."""

    __slots__ = ("_child", "_frame", "_need", "_p", "_pre", "_st")

    def __init__(self) -> None:
        self._pre: bytes | None = None
        self._p = self._need = 0
        self._st = struct.Struct("<iI")
        self._frame = self._child = ""

    def __call__(self, raw: bytes | memoryview) -> tuple[int, str, str, tuple] | None:
        p = self._p
        if self._pre is not None and raw[:2] == b"\x00\x01" and len(raw) >= self._need and raw[12:p] == self._pre:
            v = self._st.unpack_from(raw, 4)
            return v[0] * _NS + v[1], self._frame, self._child, v[2:]
        mv = memoryview(raw)
        h = _odometry_head(mv)
        if h is None:
            return None
        stamp, self._frame, self._child, p = h
        self._pre, self._p, self._need = bytes(mv[12:p]), p, p + 85 * 8
        self._st = struct.Struct(f"<iI{p - 12}x7d{36 * 8}x6d")
        return stamp, self._frame, self._child, self._st.unpack_from(mv, 4)[2:]

    def batch(self, data: bytes, offsets: np.ndarray, lengths: np.ndarray,
              topic: str) -> tuple[m.OdometryBatch, int] | None:
        """The messages at ``offsets`` / ``lengths`` (int64 arrays into ``data``) decoded at once, when they
        all have the layout of the last message decoded the long way (the first one is, if none was yet):
        ``(OdometryBatch of the finite ones, number of non-finite ones dropped)``; None when they do not
        (decode them one by one). The values are those of :meth:`__call__`, byte for byte."""
        if len(offsets) == 0:
            return None
        if self._pre is None and self(memoryview(data)[int(offsets[0]):int(offsets[0] + lengths[0])]) is None:
            return None
        p = self._p
        buf = np.frombuffer(data, np.uint8)
        if int(offsets.min()) < 0 or int((offsets + lengths).max()) > len(buf) or int(lengths.min()) < self._need:
            return None
        o = offsets[:, None]
        head = buf[o + np.arange(2)]
        pre = buf[o + np.arange(12, p)]
        if not ((head[:, 0] == 0) & (head[:, 1] == 1)).all() or \
                not (pre == np.frombuffer(self._pre, np.uint8)).all():
            return None
        st = buf[o + np.arange(4, 12)].copy().view("<u4")  # sec (int32 bits), nanosec
        stamp = st[:, 0].view("<i4").astype(np.int64) * _NS + st[:, 1].astype(np.int64)
        cols = np.concatenate([p + np.arange(7 * 8), p + 43 * 8 + np.arange(6 * 8)])
        v = buf[o + cols].view("<f8").astype(np.float64)
        fin = np.isfinite(v).all(axis=1)
        nbad = int(len(fin) - fin.sum())
        if nbad:
            v, stamp = v[fin], stamp[fin]
        return m.OdometryBatch(stamp, v, self._frame, self._child, topic), nbad
