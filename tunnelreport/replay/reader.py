"""Flight-log reader: bare MCAP, ROS 1 ``.bag`` and ROS 2 bag folders -> internal messages.

- MCAP files are read with this package's own bounded-memory record reader (one chunk at a time,
  record lengths checked against the bytes present before reading) and decoded with a rosbags
  typestore built from the file's schemas (ROS 2 Humble definitions fill the gaps). A truncated or
  corrupt file yields everything before the damage, then raises :class:`LogDamageError` with the
  byte offset and the last good log time (or records a warning with ``allow_partial=True``).
- Bags (ROS 1 ``.bag``, ROS 2 folders with ``.db3`` or ``.mcap``) go through rosbags' ``AnyReader``.

Messages come out in log-time order. A small reorder buffer (``reorder_window_ns``) puts slightly
out-of-order records back in order (counted in ``stats.reordered``); records older than what was
already delivered are dropped and counted (``stats.late_dropped``). Unknown types are counted in
``stats.unknown``; non-finite poses are skipped and counted in ``stats.nonfinite``.
"""

from __future__ import annotations

import functools
import heapq
import math
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport import messages as m
from tunnelreport.errors import BadInput, LogError
from tunnelreport.replay import contract as C

_NS = 1_000_000_000
MAX_IMAGE_PIXELS = 100_000_000  # 10x the largest inspection camera; bigger declared sizes are absurd
MAX_POINTS = 50_000_000


class LogDamageError(LogError):
    """A flight log is truncated or corrupt.

    Attributes
    ----------
    path : the file.
    offset : byte offset of the first damaged record (None when the bag library does not say).
    last_good_ns : log time of the last message read before the damage (None if none was).
    note : appended to the message (what the command did about it).
    """

    def __init__(self, path: Path, offset: int | None, last_good_ns: int | None, what: str, note: str = "") -> None:
        where = f" at byte {offset}" if offset is not None else ""
        good = f"; last good message at log time {last_good_ns} ns" if last_good_ns is not None else ""
        super().__init__(f"{path}: {what}{where}{good}" + (f"; {note}" if note else ""))
        self.path = path
        self.offset = offset
        self.last_good_ns = last_good_ns
        self.what = what


@dataclass
class ReadStats:
    """What the reader skipped or repaired (cumulative over the iterations of one FlightLog)."""

    messages: int = 0
    unknown: int = 0
    unknown_types: dict[str, int] = field(default_factory=dict)
    nonfinite: int = 0
    reordered: int = 0
    late_dropped: int = 0
    decode_errors: int = 0
    thinned: int = 0  # records a caller's ``keep`` predicate declined before decoding (not counted above)
    warnings: list[str] = field(default_factory=list)
    damage: tuple[int | None, int | None] | None = None  # (offset, last_good_ns) with allow_partial


@dataclass(frozen=True, slots=True)
class TopicInfo:
    name: str  # contract name (after remapping)
    type: str  # ROS type, e.g. nav_msgs/msg/Odometry
    count: int
    file_topic: str  # name in the file


@dataclass(frozen=True, slots=True)
class AttachmentInfo:
    name: str
    media_type: str
    size: int
    log_time_ns: int


@dataclass(frozen=True, slots=True)
class _Chan:
    id: int
    file_topic: str
    msgtype: str
    count: int


# =============================================================================================
# Conversion: ROS message objects -> internal messages


def _stamp(header: Any) -> int:
    st = header.stamp
    return int(st.sec) * _NS + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))


def _vec(v: Any, names: str = "xyz") -> np.ndarray:
    return np.array([float(getattr(v, n)) for n in names])


def _yaw(q_xyzw: np.ndarray) -> float:
    x, y, z, w = q_xyzw
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _finite(*arrs: np.ndarray) -> bool:
    return all(bool(np.isfinite(a).all()) for a in arrs)


class _Skip(Exception):  # noqa: N818 - control flow: message skipped and counted
    def __init__(self, kind: str) -> None:
        self.kind = kind


def _conv_odometry(o: Any, topic: str) -> list[m.Message]:
    p = _vec(o.pose.pose.position)
    q = _vec(o.pose.pose.orientation, "xyzw")
    v = _vec(o.twist.twist.linear)
    w = _vec(o.twist.twist.angular)
    if not _finite(p, q, v, w):
        raise _Skip("nonfinite")
    return [m.Odometry(_stamp(o.header), p, q, v, w, o.header.frame_id, o.child_frame_id, topic)]


def _odometry_from_values(stamp: int, frame: str, child: str, v: tuple, topic: str) -> m.Message:
    """``v``: position(3), quaternion xyzw(4), linear(3), angular(3) velocity; the message's arrays are views
    of one array (one allocation instead of four)."""
    if topic == C.CONTROL_REFERENCE:  # (its angular velocity is not read: may be anything, as on rosbags' path)
        if not math.isfinite(sum(v[0:10])):
            raise _Skip("nonfinite")
        a = np.array(v[0:10])
        return m.Reference(stamp, a[0:3], a[7:10], _yaw(a[3:7]), topic)
    if not math.isfinite(sum(v)):  # NaN/inf anywhere propagate to the sum
        raise _Skip("nonfinite")
    a = np.array(v)
    return m.Odometry(stamp, a[0:3], a[3:7], a[7:10], a[10:13], frame, child, topic)


def _conv_reference(o: Any, topic: str) -> list[m.Message]:
    p = _vec(o.pose.pose.position)
    q = _vec(o.pose.pose.orientation, "xyzw")
    v = _vec(o.twist.twist.linear)
    if not _finite(p, q, v):
        raise _Skip("nonfinite")
    return [m.Reference(_stamp(o.header), p, v, _yaw(q), topic)]


def _conv_goal(o: Any, topic: str) -> list[m.Message]:
    p = _vec(o.pose.position)
    q = _vec(o.pose.orientation, "xyzw")
    if not _finite(p, q):
        raise _Skip("nonfinite")
    return [m.PlannerGoal(_stamp(o.header), p, _yaw(q), topic=topic)]


def _conv_range(o: Any, topic: str) -> list[m.Message]:
    r = float(o.range)
    if math.isnan(r):
        raise _Skip("nonfinite")
    return [m.Range(_stamp(o.header), _f32(r), _f32(float(o.min_range)), _f32(float(o.max_range)),
                    _f32(float(o.field_of_view)), o.header.frame_id, topic)]


@functools.lru_cache(maxsize=1 << 12)
def _f32(x: Any) -> float:
    """The shortest decimal that rounds to this float32 (0.035, not 0.03500000014901161)."""
    return m.f32_decimal(x)


def _conv_command(o: Any, topic: str) -> list[m.Message]:
    return [m.AttitudeCommand(_stamp(o.header), float(o.roll), float(o.pitch), float(o.yaw_rate),
                              float(o.vertical_velocity), topic)]


def _conv_apriltags(o: Any, topic: str) -> list[m.Message]:
    st = _stamp(o.header)
    out: list[m.Message] = []
    for d in o.detections:
        p = _vec(d.pose.position)
        q = _vec(d.pose.orientation, "xyzw")
        if not _finite(p, q):
            continue
        out.append(m.AprilTagDetection(st, int(d.id), p, q, float(d.size), o.header.frame_id, topic))
    if len(out) < len(o.detections) and not out:
        raise _Skip("nonfinite")
    return out


def _conv_tf(o: Any, topic: str) -> list[m.Message]:
    trs = []
    for t in o.transforms:
        tr = _vec(t.transform.translation)
        q = _vec(t.transform.rotation, "xyzw")
        if not _finite(tr, q):
            continue
        trs.append(m.Transform(_stamp(t.header), t.header.frame_id, t.child_frame_id, tr, q))
    if not trs and len(o.transforms):
        raise _Skip("nonfinite")
    return [m.TFMessage(tuple(trs), static=topic == C.TF_STATIC, topic=topic)]


def _camera_name(topic: str, frame_id: str) -> str:
    return C.camera_from_topic(topic) or frame_id.removesuffix("_optical_frame") or topic


def _conv_camera_info(o: Any, topic: str) -> list[m.Message]:
    K = np.asarray(getattr(o, "k", None) if hasattr(o, "k") else o.K, dtype=float).reshape(3, 3)
    D = np.asarray(getattr(o, "d", None) if hasattr(o, "d") else o.D, dtype=float).reshape(-1)
    return [m.CameraInfo(_stamp(o.header), _camera_name(topic, o.header.frame_id), int(o.width), int(o.height), K,
                         D, o.distortion_model, o.header.frame_id, topic)]


# raw Image encodings we decode: encoding -> (numpy base type, channels, internal encoding)
_RAW_ENCODINGS = {
    "mono8": ("u1", 1, "mono8"), "8UC1": ("u1", 1, "mono8"), "mono16": ("u2", 1, "mono16"),
    "16UC1": ("u2", 1, "mono16"), "rgb8": ("u1", 3, "rgb8"), "bgr8": ("u1", 3, "bgr8"),
    "8UC3": ("u1", 3, "bgr8"), "rgba8": ("u1", 4, "rgb8"), "bgra8": ("u1", 4, "bgr8"),
}


def image_pixels(height: int, width: int, encoding: str, is_bigendian: int, step: int, data: Any) -> tuple[
        np.ndarray, str]:
    """Pixels of a raw sensor_msgs/Image (sizes checked against the data first). -> (pixels, encoding)."""
    if encoding not in _RAW_ENCODINGS:
        raise ValueError(f"unsupported image encoding {encoding!r}")
    base, ch, enc = _RAW_ENCODINGS[encoding]
    bpp = ch * int(base[1])
    if height * width > MAX_IMAGE_PIXELS:
        raise ValueError(f"image declares {width}x{height} pixels (limit {MAX_IMAGE_PIXELS})")
    buf = np.frombuffer(memoryview(data), dtype=np.uint8)
    if step < width * bpp or buf.size < height * step:
        raise ValueError(f"image {width}x{height} {encoding} step {step}: only {buf.size} data bytes")
    rows = buf[:height * step].reshape(height, step)[:, :width * bpp]
    dt = np.dtype((">" if is_bigendian else "<") + base)
    px = np.ascontiguousarray(rows).view(dt).reshape((height, width, ch) if ch > 1 else (height, width))
    if ch == 4:
        px = px[:, :, :3]
    return np.ascontiguousarray(px.astype(dt.newbyteorder("="), copy=False)), enc


def _conv_image(o: Any, topic: str) -> list[m.Message]:
    px, enc = image_pixels(int(o.height), int(o.width), o.encoding, int(o.is_bigendian), int(o.step), o.data)
    return [m.Image(_stamp(o.header), _camera_name(topic, o.header.frame_id), enc, pixels=px,
                    frame_id=o.header.frame_id, topic=topic)]


def _conv_compressed(o: Any, topic: str) -> list[m.Message]:
    data = bytes(memoryview(o.data))
    fmt = str(o.format)
    enc = compressed_encoding(fmt, data)
    return [m.Image(_stamp(o.header), _camera_name(topic, o.header.frame_id), enc, data=data, format=fmt,
                    frame_id=o.header.frame_id, topic=topic)]


def pointcloud_xyz(height: int, width: int, point_step: int, row_step: int, fields: Iterable[Any],
                   is_bigendian: bool, data: Any) -> np.ndarray:
    """(N, 3) float32 x, y, z of a PointCloud2 with any point_step / field offsets; non-finite rows dropped."""
    fd = {f.name: f for f in fields}
    if not all(k in fd for k in "xyz"):
        raise ValueError(f"PointCloud2 lacks x/y/z fields (has {sorted(fd)})")
    n = int(height) * int(width)
    if n > MAX_POINTS:
        raise ValueError(f"PointCloud2 declares {n} points (limit {MAX_POINTS})")
    fmts, offs = [], []
    e = ">" if is_bigendian else "<"
    for k in "xyz":
        f = fd[k]
        if f.datatype == C.POINTFIELD_FLOAT32:
            fmts.append(e + "f4")
            size = 4
        elif f.datatype == C.POINTFIELD_FLOAT64:
            fmts.append(e + "f8")
            size = 8
        else:
            raise ValueError(f"PointCloud2 field {k} has datatype {f.datatype}, want FLOAT32 (7) or FLOAT64 (8)")
        if f.offset + size > point_step:
            raise ValueError(f"PointCloud2 field {k} at offset {f.offset} exceeds point_step {point_step}")
        offs.append(int(f.offset))
    buf = np.frombuffer(memoryview(data), dtype=np.uint8)
    if n == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if row_step < width * point_step or buf.size < height * row_step - (row_step - width * point_step):
        raise ValueError(f"PointCloud2 {width}x{height} step {point_step}/{row_step}: only {buf.size} bytes")
    if row_step != width * point_step:
        rows = [buf[r * row_step:r * row_step + width * point_step] for r in range(height)]
        buf = np.concatenate(rows)
    if fmts == ["<f4"] * 3 and point_step % 4 == 0 and offs[0] % 4 == 0 and offs[1] == offs[0] + 4 \
            and offs[2] == offs[0] + 8:
        # x, y, z adjacent little-endian float32 (depth cameras, Ouster, Velodyne): three columns of a view
        j = offs[0] // 4
        pts = np.array(buf[:n * point_step].view("<f4").reshape(n, point_step // 4)[:, j:j + 3], np.float32)
    else:
        dt = np.dtype({"names": ["x", "y", "z"], "formats": fmts, "offsets": offs, "itemsize": int(point_step)})
        arr = np.frombuffer(buf, dtype=dt, count=n)
        pts = np.empty((n, 3), dtype=np.float32)
        pts[:, 0], pts[:, 1], pts[:, 2] = arr["x"], arr["y"], arr["z"]
    fin = np.isfinite(pts)
    if fin.all():  # (one flat reduction; all(axis=1) over rows of 3 costs ~10x more)
        return pts
    return pts[fin.all(axis=1)]


def _conv_cloud(o: Any, topic: str) -> list[m.Message]:
    pts = pointcloud_xyz(int(o.height), int(o.width), int(o.point_step), int(o.row_step), o.fields,
                         bool(o.is_bigendian), o.data)
    return [m.PointCloud(_stamp(o.header), pts, o.header.frame_id, topic)]


def _converter(msgtype: str, topic: str) -> Callable[[Any, str], list[m.Message]] | None:
    if msgtype == C.T_ODOMETRY:
        return _conv_reference if topic == C.CONTROL_REFERENCE else _conv_odometry
    if msgtype == C.T_POSE_STAMPED:
        return _conv_goal if topic == C.PLANNER_GOAL else None
    return {
        C.T_POINTCLOUD2: _conv_cloud, C.T_RANGE: _conv_range, C.T_IMAGE: _conv_image,
        C.T_COMPRESSED_IMAGE: _conv_compressed, C.T_CAMERA_INFO: _conv_camera_info, C.T_TF: _conv_tf,
        C.T_TF_ROS1: _conv_tf, C.T_ATTITUDE_COMMAND: _conv_command, C.T_APRILTAG_ARRAY: _conv_apriltags,
    }.get(msgtype)


# =============================================================================================
# Compressed images


def _sniff(data: bytes) -> tuple[str, int, int, int, int] | None:
    """(kind, width, height, channels, bit depth) from a PNG or JPEG header, without decoding."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 26 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        depth, ctype = data[24], data[25]
        ch = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(ctype, 0)
        return "png", w, h, ch, depth
    if data[:2] == b"\xff\xd8":
        p = 2
        n = len(data)
        while p + 4 <= n:
            if data[p] != 0xFF:
                return None
            mk = data[p + 1]
            if mk == 0xFF:  # fill byte
                p += 1
                continue
            if mk in (0xD8, 0x01) or 0xD0 <= mk <= 0xD7:
                p += 2
                continue
            (seglen,) = struct.unpack(">H", data[p + 2:p + 4])
            if 0xC0 <= mk <= 0xCF and mk not in (0xC4, 0xC8, 0xCC):
                if p + 10 > n:
                    return None
                depth = data[p + 4]
                h, w = struct.unpack(">HH", data[p + 5:p + 9])
                return "jpeg", w, h, data[p + 9], depth
            p += 2 + seglen
    return None


def compressed_encoding(fmt: str, data: bytes) -> str:
    """Pixel encoding of a CompressedImage: the ``"rgb8; jpeg compressed bgr8"`` prefix or the header."""
    if ";" in fmt:
        return fmt.split(";", 1)[0].strip()
    s = _sniff(data)
    if s is None:
        return ""
    _, _, _, ch, depth = s
    if ch == 1:
        return "mono16" if depth == 16 else "mono8"
    return "rgb8" if ch >= 3 else ""


def decode_image(msg: m.Image, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Pixels of an internal Image: ``pixels`` as is, or ``data`` decoded with OpenCV.

    Returns (H, W) uint8/uint16 or (H, W, 3) uint8 **RGB**. The PNG/JPEG header is read first and
    an image declaring more than ``max_pixels`` pixels is rejected (:class:`BadInput`) before any
    decoding; formats whose header cannot be checked are rejected too.
    """
    if msg.pixels is not None:
        return msg.pixels
    if msg.data is None:
        raise BadInput(f"image {msg.camera}@{msg.stamp_ns}: no pixels and no data")
    s = _sniff(msg.data)
    if s is None:
        raise BadInput(f"image {msg.camera}@{msg.stamp_ns}: unsupported or corrupt compressed data "
                       f"(format {msg.format!r}; PNG and JPEG are read)")
    kind, w, h, _, _ = s
    if w == 0 or h == 0 or w * h > max_pixels:
        raise BadInput(f"image {msg.camera}@{msg.stamp_ns}: {kind} declares {w}x{h} pixels (limit {max_pixels})")
    import cv2

    img = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BadInput(f"image {msg.camera}@{msg.stamp_ns}: {kind} data do not decode")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


# =============================================================================================
# Sources


def _norm_type(name: str) -> str:
    """ROS 1 style ``pkg/Type`` -> ``pkg/msg/Type``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _same_definitions(ts: Any) -> frozenset[str]:
    """The types of ``_FAST_TYPES`` that typestore ``ts`` defines exactly as the contract does: the
    hand-written CDR decoders apply to those."""
    fast = set()
    for typ in _FAST_TYPES if ts is not None else ():
        try:
            if ts.generate_msgdef(typ, ros_version=2) == C.typestore().generate_msgdef(typ, ros_version=2):
                fast.add(typ)
        except Exception:  # noqa: BLE001 - not in the log's definitions
            pass
    return frozenset(fast)


class _Slab:
    """One chunk's message records ((M, 5) int64 rows: opcode, body offset, body length, channel id, log
    time) over its decompressed bytes ``data``, and the records' status (``replay.kernels.REC_*``)."""

    __slots__ = ("data", "offset", "recs", "status")

    def __init__(self, offset: int, data: bytes, recs: np.ndarray, status: int) -> None:
        self.offset, self.data, self.recs, self.status = offset, data, recs, status

    def records(self, rows: np.ndarray | None = None) -> Iterator[tuple[int, int, memoryview]]:
        """(channel id, log time, CDR bytes) of the records (of ``rows`` only, when given), in order."""
        r = self.recs if rows is None else self.recs[rows]
        mv = memoryview(self.data)
        for s0, n0, cid, t in zip(r[:, 1].tolist(), r[:, 2].tolist(), r[:, 3].tolist(), r[:, 4].tolist(),
                                  strict=True):
            yield cid, t, mv[s0 + 22:s0 + n0]

    def check(self, io: Any) -> None:
        """Raise ``McapDamage`` if the chunk's records end in damage (after its good records were read)."""
        from tunnelreport.replay import kernels as RK

        if self.status != RK.REC_OK:
            raise io.McapDamage(self.offset, RK.REC_WHAT[self.status])


class _McapSource:
    kind = "mcap"

    def __init__(self, path: Path) -> None:
        from tunnelreport.replay import mcapio

        self.path = path
        self._io = mcapio
        self.size = path.stat().st_size
        with open(path, "rb") as f:
            if f.read(8) != mcapio.MAGIC:
                raise LogError(f"{path}: not an MCAP file (bad magic)")
            self.summary = mcapio.read_summary(f, self.size)
        self._schemas: dict[int, Any] = {}
        self._channels: dict[int, Any] = {}
        self._store = None
        self._store_key: tuple = ()
        self._fast_types: frozenset[str] = frozenset()  # types with a hand-written CDR decoder in use
        if self.summary is not None:
            self._schemas.update(self.summary.schemas)
            self._channels.update(self.summary.channels)
        self._scan_result: dict | None = None

    # -- typestore from schemas --------------------------------------------------------------
    def typestore(self):
        key = tuple(sorted(self._schemas))
        if self._store is not None and key == self._store_key:
            return self._store
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

        typs = dict(C.typestore().fielddefs)
        self.bad_schemas: set[int] = set()
        for sid, s in self._schemas.items():
            try:
                text = bytes(s.data).decode("utf-8")
                if s.encoding in ("ros2msg", "ros1msg"):
                    typs.update(get_types_from_msg(text, _norm_type(s.name)))
                elif s.encoding in ("ros2idl", "omgidl"):
                    typs.update(get_types_from_idl(text))
            except Exception:  # noqa: BLE001 - a schema we cannot parse makes its channels unknown
                self.bad_schemas.add(sid)
        ts = get_typestore(Stores.EMPTY)
        ts.register(typs)
        self._fast_types = _same_definitions(ts)
        self._store, self._store_key = ts, key
        return ts

    def msgtype(self, cid: int) -> str:
        ch = self._channels.get(cid)
        if ch is None:
            return ""
        s = self._schemas.get(ch.schema_id)
        return _norm_type(s.name) if s is not None else ""

    def deserializer(self, cid: int):
        ch = self._channels[cid]
        ts = self.typestore()
        if ch.schema_id in getattr(self, "bad_schemas", ()):
            return None
        typ = self.msgtype(cid)
        if ch.message_encoding == "cdr":
            return lambda raw: ts.deserialize_cdr(raw, typ)
        if ch.message_encoding == "ros1":
            return lambda raw: ts.deserialize_ros1(raw, typ)
        return None

    # -- info ------------------------------------------------------------------------------
    def scan(self, allow_partial: bool, stats: ReadStats) -> dict:
        """Counts, times, metadata and attachments: from the summary, else by reading the file."""
        if self._scan_result is not None:
            return self._scan_result
        io = self._io
        res: dict = {"counts": {}, "start": None, "end": None, "metadata": [], "attachments": []}
        sm = self.summary
        with open(self.path, "rb") as f:
            if sm is not None and sm.statistics is not None:
                st = sm.statistics
                res["counts"] = dict(st.channel_message_counts)
                if st.message_count:
                    res["start"], res["end"] = st.message_start_time, st.message_end_time
                for mi in sm.metadata_indexes:
                    f.seek(mi.offset)
                    body = f.read(mi.length)[9:]
                    rec = io.parse_record(0x0C, body)
                    res["metadata"].append((rec.name, dict(rec.metadata)))
                for ai in sm.attachment_indexes:
                    res["attachments"].append(AttachmentInfo(ai.name, ai.media_type, ai.data_size, ai.log_time))
                self._scan_result = res
                return res
            counts: dict[int, int] = {}
            t0, t1, last_good = None, None, None
            scanner = io.RecordScanner(f, self.size)
            scanner.check_magic()
            try:
                for off, op, body in scanner:
                    if self._register(op, body):
                        continue
                    if op == 0x0C:
                        rec = io.parse_record(op, body)
                        res["metadata"].append((rec.name, dict(rec.metadata)))
                    elif op == 0x09:
                        a = io.parse_record(op, body)
                        res["attachments"].append(AttachmentInfo(a.name, a.media_type, len(a.data), a.log_time))
                    elif op in (0x05, 0x06):
                        for cid, t, _ in self._messages_of(off, op, body, None):
                            counts[cid] = counts.get(cid, 0) + 1
                            t0 = t if t0 is None else min(t0, t)
                            t1 = t if t1 is None else max(t1, t)
                            last_good = t1
                    elif op == 0x0F:  # data end: the summary follows
                        break
            except io.McapDamage as e:
                _damage(self.path, e.offset, last_good, e.what, allow_partial, stats)
        res.update(counts=counts, start=t0, end=t1)
        self._scan_result = res
        return res

    def attachment(self, name: str) -> bytes | None:
        io = self._io
        with open(self.path, "rb") as f:
            if self.summary is not None and self.summary.attachment_indexes:
                for ai in self.summary.attachment_indexes:
                    if ai.name == name:
                        f.seek(ai.offset)
                        return bytes(io.parse_record(0x09, f.read(ai.length)[9:]).data)
                return None
            scanner = io.RecordScanner(f, self.size)
            scanner.check_magic()
            try:
                for _, op, body in scanner:
                    if op == 0x09:
                        a = io.parse_record(op, body)
                        if a.name == name:
                            return bytes(a.data)
                    elif op == 0x0F:
                        break
            except io.McapDamage:
                return None
        return None

    def _register(self, op: int, body: bytes) -> bool:
        """Keep a schema (0x03) or channel (0x04) record; False for any other record."""
        if op == 0x03:
            s = self._io.parse_record(op, body)
            self._schemas[s.id] = s
        elif op == 0x04:
            c = self._io.parse_record(op, body)
            self._channels[c.id] = c
        else:
            return False
        return True

    # -- messages --------------------------------------------------------------------------
    def _chunk_messages(self, off: int, body: bytes, want: Callable[[int], bool] | None, t_lo: int | None,
                        t_hi: int | None) -> tuple[bytes, np.ndarray, int] | None:
        """A chunk record's decompressed bytes, its message records for the channels ``want`` takes ((M, 5)
        rows as ``replay.kernels.chunk_records``: opcode, body offset, body length, channel id, log time) and
        the records' status; the chunk's schemas and channels are registered first. None when the chunk's
        time range misses [t_lo, t_hi)."""
        io = self._io
        ch = io.parse_chunk(off, body)
        if t_lo is not None and ch.message_end_time < t_lo:
            return None
        if t_hi is not None and ch.message_start_time >= t_hi:
            return None
        data = io.decompress_chunk(ch)
        from tunnelreport.replay import kernels as RK

        recs, status = RK.chunk_records(data)  # (the records before any damage, and the damage)
        ops = recs[:, 0]
        for q in np.flatnonzero((ops == 0x03) | (ops == 0x04)).tolist():  # schemas and channels first
            s0, n0 = int(recs[q, 1]), int(recs[q, 2])
            self._register(int(ops[q]), bytes(data[s0:s0 + n0]))
        msg = recs[ops == 0x05]
        if want is not None and len(msg):
            ok = [c for c in np.unique(msg[:, 3]).tolist() if want(c)]
            msg = msg[np.isin(msg[:, 3], np.array(ok, np.int64))]
        return data, msg, status

    def _messages_of(self, off: int, op: int, body: bytes, want: Callable[[int], bool] | None,
                     t_lo: int | None = None, t_hi: int | None = None) -> Iterator[tuple[int, int, Any]]:
        """(channel id, log time, CDR bytes) of the message records of a message or chunk record, for the
        channels ``want`` takes (None: all); a chunk's schemas and channels are registered first."""
        if op == 0x05:
            cid, _, t, _ = struct.unpack_from("<HIQQ", body, 0)
            if want is None or want(cid):
                yield cid, t, memoryview(body)[22:]
            return
        got = self._chunk_messages(off, body, want, t_lo, t_hi)
        if got is None:
            return
        slab = _Slab(off, *got)
        yield from slab.records()
        slab.check(self._io)

    def iter_raw(self, want: Callable[[int], bool], t_lo: int | None, t_hi: int | None,
                 on_damage: Callable[[int, str], None]) -> Iterator[Any]:
        """(log_time, channel id, raw CDR) in file order; ``want(cid)`` filters channels. An indexed chunk
        whose records are in log-time order and end before the next chunk starts comes as one
        :class:`_Slab` instead (nothing read later can be older than its records, as the chunk index
        declares)."""
        io = self._io
        cache: dict[int, bool] = {}

        def keep(cid: int) -> bool:
            k = cache.get(cid)
            if k is None:
                k = cache[cid] = want(cid)
            return k

        with open(self.path, "rb") as f:
            try:
                sm = self.summary
                if sm is not None and sm.chunk_indexes:
                    idx = sorted(sm.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
                    for q, ci in enumerate(idx):
                        if t_lo is not None and ci.message_end_time < t_lo:
                            continue
                        if t_hi is not None and ci.message_start_time >= t_hi:
                            continue
                        if ci.message_index_offsets and not any(keep(c) for c in ci.message_index_offsets):
                            continue
                        f.seek(ci.chunk_start_offset)
                        head = f.read(9)
                        if len(head) < 9 or head[0] != 0x06:
                            raise io.McapDamage(ci.chunk_start_offset, "chunk index points at no chunk")
                        (length,) = struct.unpack_from("<Q", head, 1)
                        if length > self.size - ci.chunk_start_offset - 9:
                            raise io.McapDamage(ci.chunk_start_offset, "chunk runs past the end of the file")
                        body = f.read(length)
                        got = self._chunk_messages(ci.chunk_start_offset, body, keep, t_lo, t_hi)
                        if got is None:
                            continue
                        slab = _Slab(ci.chunk_start_offset, *got)
                        # a chunk in log-time order that ends before the next one starts: a slab
                        nxt = idx[q + 1].message_start_time if q + 1 < len(idx) else None
                        t_all = slab.recs[:, 4]
                        if len(t_all) and bool((t_all[1:] >= t_all[:-1]).all()) and \
                                (nxt is None or int(t_all[-1]) <= nxt):
                            yield slab
                        else:
                            for cid, t, raw in slab.records():
                                yield t, cid, raw
                        slab.check(io)
                    return
                scanner = io.RecordScanner(f, self.size)
                scanner.check_magic()
                for off, op, body in scanner:
                    if self._register(op, body):
                        continue
                    if op in (0x05, 0x06):
                        for cid, t, raw in self._messages_of(off, op, body, keep, t_lo, t_hi):
                            yield t, cid, raw
                    elif op == 0x0F:
                        return
            except io.McapDamage as e:
                on_damage(e.offset, e.what)

    def channels(self) -> dict[int, tuple[str, str]]:
        return {cid: (c.topic, self.msgtype(cid)) for cid, c in self._channels.items()}

    def close(self) -> None:
        pass


class _Rosbag2McapSource(_McapSource):
    """A rosbag2 folder stored as one uncompressed MCAP file (``ros2 bag record -s mcap``), read with this
    package's MCAP reader (the chunk-at-a-time paths and the hand-written decoders) instead of rosbags'; the
    folder's ``custom_data`` comes as metadata record ``rosbag2``."""

    kind = "rosbag2"

    def __init__(self, path: Path, custom: dict[str, str]) -> None:
        super().__init__(path)
        self._custom = custom

    def scan(self, allow_partial: bool, stats: ReadStats) -> dict:
        fresh = self._scan_result is None
        res = super().scan(allow_partial, stats)
        if fresh:  # (rosbag2's own "rosbag2" record repeats metadata.yaml: custom_data is what a bag carries)
            res["metadata"] = [e for e in res["metadata"] if e[0] != "rosbag2"]
            if self._custom:
                res["metadata"].insert(0, ("rosbag2", dict(self._custom)))
        return res


def _rosbag2_info(folder: Path) -> dict | None:
    """The ``rosbag2_bagfile_information`` of a rosbag2 folder's metadata.yaml, None if it does not parse
    (rosbags then reports what is wrong)."""
    try:
        from ruamel.yaml import YAML

        info = YAML(typ="safe").load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return info if isinstance(info, dict) else None
    except Exception:  # noqa: BLE001 - any failure: no information
        return None


def _custom_data(info: dict | None) -> dict[str, str]:
    c = (info or {}).get("custom_data") or {}
    return {str(k): str(v) for k, v in dict(c).items()} if isinstance(c, dict) else {}


def _rosbag2_mcap(folder: Path) -> tuple[Path, dict[str, str]] | None:
    """(the MCAP file, custom_data) of a rosbag2 folder whose metadata.yaml declares MCAP storage in one
    file without rosbag2 compression (which compresses whole files or messages: left to rosbags), else None."""
    info = _rosbag2_info(folder)
    if info is None:
        return None
    files = list(info.get("relative_file_paths") or [])
    if info.get("storage_identifier") != "mcap" or info.get("compression_mode") or len(files) != 1:
        return None
    f = folder / str(files[0])
    try:
        with open(f, "rb") as fh:
            if fh.read(8) != b"\x89MCAP0\r\n":
                return None
    except OSError:
        return None
    return f, _custom_data(info)


class _BagSource:
    """ROS 1 .bag / ROS 2 bag folder through rosbags' AnyReader."""

    def __init__(self, path: Path, kind: str) -> None:
        from rosbags.highlevel import AnyReader

        self.path = path
        self.kind = kind
        try:
            self.reader = AnyReader([path], default_typestore=C.typestore())
            self.reader.open()
        except Exception as e:  # noqa: BLE001 - rosbags raises several unrelated types for bad bags
            raise LogDamageError(path, None, None, f"cannot open {kind}: {type(e).__name__}: {e}") from None
        self._conns = {i: c for i, c in enumerate(self.reader.connections)}
        self._ids = {id(c): i for i, c in self._conns.items()}
        # ROS 2 bags carry CDR: the hand-written decoders apply where the bag's definition is ours
        self._fast_types = _same_definitions(getattr(self.reader, "typestore", None)) if kind == "rosbag2" \
            else frozenset()

    def channels(self) -> dict[int, tuple[str, str]]:
        return {i: (c.topic, c.msgtype) for i, c in self._conns.items()}

    def deserializer(self, cid: int):
        typ = self._conns[cid].msgtype
        r = self.reader
        return lambda raw: r.deserialize(raw, typ)

    def scan(self, allow_partial: bool, stats: ReadStats) -> dict:
        r = self.reader
        n = sum(c.msgcount for c in self._conns.values())
        start = end = None
        if n:
            start, end = r.start_time, r.end_time - 1  # rosbags reports end as last + 1 ns
        md: list = []
        custom = _custom_data(_rosbag2_info(self.path)) if self.kind == "rosbag2" else {}
        if custom:
            md.append(("rosbag2", custom))
        return {"counts": {i: c.msgcount for i, c in self._conns.items()}, "start": start, "end": end,
                "metadata": md, "attachments": []}

    def attachment(self, name: str) -> bytes | None:
        return None

    def iter_raw(self, want: Callable[[int], bool], t_lo: int | None, t_hi: int | None,
                 on_damage: Callable[[int, str], None]) -> Iterator[tuple[int, int, Any]]:
        conns = [c for i, c in self._conns.items() if want(i)]
        if not conns:
            return
        try:
            for c, t, raw in self.reader.messages(connections=conns, start=t_lo, stop=t_hi):
                yield t, self._ids[id(c)], raw
        except Exception as e:  # noqa: BLE001 - any rosbags read failure is damage of the bag
            on_damage(-1, f"{type(e).__name__}: {e}")

    def close(self) -> None:
        self.reader.close()


def _damage(path: Path, offset: int | None, last_good: int | None, what: str, allow_partial: bool,
            stats: ReadStats) -> None:
    off = None if offset is None or offset < 0 else offset
    err = LogDamageError(path, off, last_good, what)
    if not allow_partial:
        raise err
    stats.warnings.append(str(err))
    stats.damage = (off, last_good)


# =============================================================================================
# FlightLog


class FlightLog:
    """An opened flight log. Iterate :meth:`messages`; the file is read lazily and in streaming."""

    def __init__(self, path: Path, source: Any, topics_map: dict[str, str] | None, allow_partial: bool,
                 reorder_window_ns: int) -> None:
        self.path = path
        self._src = source
        self.kind: str = source.kind
        self.topics_map = dict(topics_map or {})
        self.allow_partial = allow_partial
        self.reorder_window_ns = int(reorder_window_ns)
        self.stats = ReadStats()

    # -- context -----------------------------------------------------------------------------
    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._src.close()

    # -- naming ------------------------------------------------------------------------------
    def _canonical(self, file_topic: str) -> str:
        return self.topics_map.get(file_topic, file_topic)

    def _check_map(self, file_topics: Iterable[str]) -> None:
        present = set(file_topics)
        for src, dst in self.topics_map.items():
            if src in present and dst in present and src != dst:
                raise BadInput(f"{self.path}: topic map sends {src} to {dst}, but the log also has {dst}")

    # -- info --------------------------------------------------------------------------------
    def _scan(self) -> dict:
        return self._src.scan(self.allow_partial, self.stats)

    def topics(self) -> list[TopicInfo]:
        """Topics in the file (contract names after remapping), with ROS type and message count."""
        res = self._scan()
        chans = self._src.channels()
        self._check_map(t for t, _ in chans.values())
        agg: dict[str, list] = {}
        for cid, (topic, typ) in chans.items():
            name = self._canonical(topic)
            e = agg.setdefault(name, [typ, 0, topic])
            e[1] += int(res["counts"].get(cid, 0))
        return sorted((TopicInfo(n, t, c, ft) for n, (t, c, ft) in agg.items()), key=lambda x: x.name)

    @property
    def start_ns(self) -> int | None:
        return self._scan()["start"]

    @property
    def end_ns(self) -> int | None:
        return self._scan()["end"]

    @property
    def duration_s(self) -> float:
        r = self._scan()
        if r["start"] is None or r["end"] is None or r["end"] < r["start"]:
            return 0.0
        return (r["end"] - r["start"]) / _NS

    def metadata(self) -> dict[str, dict[str, str]]:
        """MCAP metadata records by name (later records with the same name update earlier ones)."""
        out: dict[str, dict[str, str]] = {}
        for name, md in self._scan()["metadata"]:
            out.setdefault(name, {}).update(md)
        return out

    def attachments(self) -> list[AttachmentInfo]:
        return list(self._scan()["attachments"])

    def attachment(self, name: str) -> bytes:
        """Bytes of the attachment ``name``; :class:`LogError` if absent."""
        data = self._src.attachment(name)
        if data is None:
            have = ", ".join(a.name for a in self.attachments()) or "none"
            raise LogError(f"{self.path}: no attachment {name!r} (attachments: {have})")
        return data

    def require_topics(self, topics: Iterable[str]) -> None:
        """Raise :class:`LogError` naming the missing topics and listing those present."""
        present = {t.name for t in self.topics() if t.count > 0}
        missing = [t for t in topics if t not in present]
        if missing:
            raise LogError(f"{self.path}: missing required topic(s) {', '.join(missing)}; "
                           f"present: {', '.join(sorted(present)) or 'none'}")

    # -- messages ----------------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None,
                 keep: dict[str, Callable[[int], bool]] | None = None,
                 odometry_batches: bool = False) -> Iterator[tuple[int, m.Message]]:
        """(log_time_ns, internal message) in log-time order, for ``start_ns <= log_time < end_ns``.

        ``topics`` are contract names (after remapping); None means every known topic.
        ``keep``: per contract topic, a predicate of a record's log time, asked in file order before the
        record is decoded (or reordered); records it declines are skipped and counted in ``stats.thinned``
        (a caller that needs a high-rate topic only every so often saves the decoding). A predicate with a
        ``mask(times)`` method (an int64 array of log times in file order -> bool array, the same answers)
        is asked that way for a chunk at a time.

        ``odometry_batches``: the nav_msgs/Odometry records of an in-order MCAP chunk (see
        :meth:`_McapSource.iter_raw`) that share one byte layout come as one :class:`messages.OdometryBatch`
        per topic, after the chunk's other messages (log time: the batch's last record). A consumer that
        takes them must not depend on the order of odometry and other messages within a chunk (the replay
        engine processes events by stamp, not by arrival).
        """
        wanted = None if topics is None else set(topics)
        keep = keep or {}
        keep_of: dict[int, Callable[[int], bool] | None] = {}
        stats = self.stats
        src = self._src
        self._check_map(t for t, _ in src.channels().values())
        decoders: dict[int, Any] = {}

        def want(cid: int) -> bool:
            topic, _ = src.channels().get(cid, ("", ""))
            return wanted is None or self._canonical(topic) in wanted

        def decoder(cid: int):
            d = decoders.get(cid)
            if d is None:
                d = decoders[cid] = self._make_decoder(cid)
            return d

        damage: list[tuple[int, str]] = []
        heap: list = []
        W = self.reorder_window_ns
        n = 0
        max_seen = -(2**63)
        last_out = -(2**63)
        last_good: int | None = None
        lo = -(2**63) if start_ns is None else int(start_ns)
        hi = 2**63 if end_ns is None else int(end_ns)
        raw_iter = src.iter_raw(want, start_ns, end_ns, lambda off, what: damage.append((off, what)))

        def decode(t: int, cid: int, raw: bytes) -> list[m.Message]:
            kind, dec = decoders.get(cid) or decoder(cid)
            if kind == "unknown":
                stats.unknown += 1
                stats.unknown_types[dec] = stats.unknown_types.get(dec, 0) + 1
                return []
            try:
                return dec(raw)
            except _Skip as s:
                if s.kind == "nonfinite":
                    stats.nonfinite += 1
            except Exception as e:  # noqa: BLE001 - one bad message must not end a long replay
                stats.decode_errors += 1
                if stats.decode_errors <= 5:
                    stats.warnings.append(f"{self.path}: cannot decode a message at {t} ns: {e}")
            return []

        def keeper(cid: int) -> Callable[[int], bool] | None:
            k = keep_of.get(cid, 0)
            if k == 0:
                k = keep_of[cid] = keep.get(self._canonical(src.channels().get(cid, ("", ""))[0]))
            return k

        push, pop = heapq.heappush, heapq.heappop
        for item in raw_iter:
            if type(item) is _Slab:
                t_first = int(item.recs[0, 4])
                if t_first >= max_seen:
                    # nothing pending can come after the slab's records, nor anything read later before them
                    while heap:
                        t_out, _, c_out, r_out = pop(heap)
                        last_out = last_good = t_out
                        for msg in decode(t_out, c_out, r_out):
                            stats.messages += 1
                            yield t_out, msg
                    rows = self._slab_rows(item, lo, hi, keeper)
                    if len(rows):
                        last_out = last_good = max_seen = int(item.recs[rows[-1], 4])
                        yield from self._slab_messages(item, rows, decode, decoder, odometry_batches)
                    continue
                item = ((t, cid, raw) for cid, t, raw in item.records())
            else:
                item = (item,)
            for t, cid, raw in item:
                if not lo <= t < hi:
                    continue
                if keep:
                    k = keeper(cid)
                    if k is not None and not k(t):
                        stats.thinned += 1
                        continue
                if t < max_seen:
                    stats.reordered += 1
                else:
                    max_seen = t
                if t < last_out:
                    stats.late_dropped += 1
                    continue
                push(heap, (t, n, cid, bytes(raw)))
                n += 1
                edge = max_seen - W
                while heap and heap[0][0] <= edge:
                    t_out, _, c_out, r_out = pop(heap)
                    last_out = last_good = t_out
                    for msg in decode(t_out, c_out, r_out):
                        stats.messages += 1
                        yield t_out, msg
        while heap:
            t_out, _, c_out, r_out = pop(heap)
            last_good = t_out
            for msg in decode(t_out, c_out, r_out):
                stats.messages += 1
                yield t_out, msg
        if damage:
            off, what = damage[0]
            _damage(self.path, off, last_good, what, self.allow_partial, stats)

    def _slab_rows(self, slab: _Slab, lo: int, hi: int, keeper: Callable[[int], Any]) -> np.ndarray:
        """Indices of a slab's records inside [lo, hi) that the ``keep`` predicates take (asked in file
        order, by ``mask`` where they have one); the others are counted in ``stats.thinned``."""
        t = slab.recs[:, 4]
        ok = (t >= lo) & (t < hi)
        c = slab.recs[:, 3]
        for cid in np.unique(c[ok]).tolist():
            k = keeper(cid)
            if k is None:
                continue
            idx = np.flatnonzero(ok & (c == cid))
            mask = getattr(k, "mask", None)
            taken = np.asarray(mask(t[idx]), bool) if mask is not None else \
                np.fromiter((k(x) for x in t[idx].tolist()), bool, len(idx))
            self.stats.thinned += int(len(idx) - taken.sum())
            ok[idx[~taken]] = False
        return np.flatnonzero(ok)

    def _slab_messages(self, slab: _Slab, rows: np.ndarray, decode: Callable, decoder: Callable,
                       batches: bool) -> Iterator[tuple[int, m.Message]]:
        """The messages of a slab's ``rows`` in order; with ``batches``, each odometry channel whose records
        share one layout as an OdometryBatch after the others."""
        stats = self.stats
        out: list[m.OdometryBatch] = []
        if batches:
            c = slab.recs[rows, 3]
            for cid in np.unique(c).tolist():
                kind, dec = decoder(cid)
                if kind != "known" or getattr(dec, "odometry", None) is None:
                    continue
                sel = c == cid
                mine = rows[sel]
                b = dec.odometry.batch(slab.data, slab.recs[mine, 1] + 22, slab.recs[mine, 2] - 22,
                                       self._canonical(self._src.channels()[cid][0]))
                if b is None:  # not all in one layout: one at a time
                    continue
                stats.nonfinite += b[1]
                if len(b[0]):
                    out.append((int(slab.recs[mine[-1], 4]), b[0]))
                rows = rows[~sel]
                c = c[~sel]
        for cid, t, raw in slab.records(rows):
            for msg in decode(t, cid, bytes(raw)):
                stats.messages += 1
                yield t, msg
        for t, b in out:
            stats.messages += len(b)
            yield t, b

    def _make_decoder(self, cid: int) -> tuple[str, Any]:
        src = self._src
        topic, typ = src.channels()[cid]
        name = self._canonical(topic)
        conv = _converter(typ, name)
        des = src.deserializer(cid) if conv is not None else None
        if conv is None or des is None:
            return "unknown", typ or "(no schema)"
        if typ in src._fast_types and (src.kind == "rosbag2" if isinstance(src, _BagSource)
                                       else src._channels[cid].message_encoding == "cdr"):
            return "known", _fast_decoder(typ, name, conv, des)
        return "known", lambda raw: conv(des(raw), name)


_FAST_TYPES = (C.T_ODOMETRY, C.T_RANGE, C.T_CAMERA_INFO, C.T_ATTITUDE_COMMAND, C.T_POINTCLOUD2, C.T_POSE_STAMPED)


def _fast_decoder(typ: str, name: str, conv: Callable[[Any, str], list[m.Message]],
                  des: Callable[[bytes], Any]) -> Callable[[bytes], list[m.Message]]:
    """The hand-written CDR decoder of ``typ`` (replay/cdr.py; the same messages as ``conv(des(raw))``,
    tested field by field), falling back to rosbags for bytes it does not take."""
    from tunnelreport.replay import cdr

    if typ == C.T_ODOMETRY:
        odo = cdr.OdometryDecoder()

        def fast(raw: bytes) -> list[m.Message]:
            d = odo(raw)
            if d is None:
                return conv(des(raw), name)
            return [_odometry_from_values(d[0], d[1], d[2], d[3], name)]

        if name != C.CONTROL_REFERENCE:  # (references are nav_msgs/Odometry too, but become m.Reference)
            fast.odometry = odo  # its batch decoder (FlightLog._slab_messages)
    elif typ == C.T_RANGE:
        def fast(raw: bytes) -> list[m.Message]:
            d = cdr.decode_range(raw)
            if d is None:
                return conv(des(raw), name)
            if math.isnan(d[6]):
                raise _Skip("nonfinite")
            return [m.Range(d[0], _f32(d[6]), _f32(d[4]), _f32(d[5]), _f32(d[3]), d[1], name)]
    elif typ == C.T_POINTCLOUD2:
        def fast(raw: bytes) -> list[m.Message]:
            d = cdr.decode_pointcloud2(raw)
            if d is None:
                return conv(des(raw), name)
            return [m.PointCloud(d[0], pointcloud_xyz(d[2], d[3], d[6], d[7], d[4], d[5], d[8]), d[1], name)]
    elif typ == C.T_POSE_STAMPED:
        def fast(raw: bytes) -> list[m.Message]:
            d = cdr.decode_pose_stamped(raw)
            if d is None:
                return conv(des(raw), name)
            if not math.isfinite(sum(d[2])):
                raise _Skip("nonfinite")
            a = np.array(d[2])
            return [m.PlannerGoal(d[0], a[0:3], _yaw(a[3:7]), topic=name)]
    elif typ == C.T_ATTITUDE_COMMAND:
        def fast(raw: bytes) -> list[m.Message]:
            d = cdr.decode_attitude_command(raw)
            if d is None:
                return conv(des(raw), name)
            return [m.AttitudeCommand(d[0], d[2], d[3], d[4], d[5], name)]
    else:
        def fast(raw: bytes) -> list[m.Message]:
            d = cdr.decode_camera_info(raw)
            if d is None:
                return conv(des(raw), name)
            return [m.CameraInfo(d[0], _camera_name(name, d[1]), d[3], d[2], d[6], d[5], d[4], d[1], name)]
    return fast


def open_log(path: str | Path, topics_map: dict[str, str] | None = None, *, allow_partial: bool = False,
             reorder_window_ns: int = _NS) -> FlightLog:
    """Open a flight log: a bare ``.mcap``, a ROS 1 ``.bag``, or a ROS 2 bag folder (db3 or mcap).

    Parameters
    ----------
    topics_map : ``{file_topic: contract_topic}`` (see :func:`tunnelreport.replay.contract.load_topic_map`).
    allow_partial : on damage, keep what was read and add a warning to ``stats`` instead of raising.
    reorder_window_ns : how far out of log-time order records may be and still be put back in order.

    Raises :class:`LogError` (exit 2) for a missing or unrecognised file.
    """
    p = Path(path)
    if not p.exists():
        raise LogError(f"flight log not found: {p}")
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            m2 = _rosbag2_mcap(p)
            src = _Rosbag2McapSource(*m2) if m2 is not None else _BagSource(p, "rosbag2")
            return FlightLog(p, src, topics_map, allow_partial, reorder_window_ns)
        mcaps = sorted(p.glob("*.mcap"))
        if len(mcaps) == 1:
            p = mcaps[0]
        else:
            raise LogError(f"{p}: a folder but not a ROS 2 bag (no metadata.yaml)")
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError as e:
        raise LogError(f"{p}: cannot read: {e.strerror}") from None
    if head[:8] == b"\x89MCAP0\r\n":
        return FlightLog(p, _McapSource(p), topics_map, allow_partial, reorder_window_ns)
    if head.startswith(b"#ROSBAG V2.0"):
        return FlightLog(p, _BagSource(p, "rosbag1"), topics_map, allow_partial, reorder_window_ns)
    if head.startswith(b"SQLite format 3"):
        if (p.parent / "metadata.yaml").exists():
            return FlightLog(p.parent, _BagSource(p.parent, "rosbag2"), topics_map, allow_partial,
                             reorder_window_ns)
        raise LogError(f"{p}: a ROS 2 .db3 without metadata.yaml beside it; open its bag folder")
    if not head:
        raise LogError(f"{p}: empty file, not a flight log")
    raise LogError(f"{p}: not a flight log (expected MCAP, ROS 1 .bag or a ROS 2 bag folder)")
