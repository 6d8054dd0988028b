"""Flight-log writer: internal messages -> a bare ROS 2 MCAP file (profile ``ros2``, schema encoding
``ros2msg``, message encoding ``cdr``), following the topic contract of DESIGN.md section 3.

Times: ``header.stamp`` is the acquisition time (``stamp_ns``); the MCAP log time defaults to the
same value (the simulator "receives" a message when it is acquired) and publish time equals log
time. Messages may be handed over slightly out of order (a bulk odometry batch for a time window,
then that window's images): they wait in a reorder buffer and are merge-sorted by log time before
they reach a chunk, so the file is in log-time order as MCAP players and ``check_log`` expect.

The file is written beside the target under a temporary name and renamed on a clean close; on an
exception the temporary file is removed, so a partial log never carries the final name.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tunnelreport import messages as m
from tunnelreport.replay import contract as C
from tunnelreport.replay.cdr import AttitudeCommandLayout, OdometryLayout, RangeLayout
from tunnelreport.replay.mcapio import MESSAGE_RECORD_PREFIX, McapChunkWriter, fill_message_prefix, message_record

_NS = 1_000_000_000
# once a log is this large, merges use the numba kernel (2.4M rows/s measured, vs 0.36M rows/s for
# numpy's byte-index scatter); smaller logs never pay numba's load time
_NUMBA_MIN_BYTES = 2 << 20


@dataclass
class WriteStats:
    """Counters of a writer; ``late`` counts messages older than what had already been written."""

    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    late: int = 0


class _Block:
    """Pending message records of one channel: fixed-size rows ``(n, L)`` or one variable record."""

    __slots__ = ("log", "rows", "rec", "chan")

    def __init__(self, log: np.ndarray, chan: int, rows: np.ndarray | None = None, rec: bytes | None = None):
        self.log, self.chan, self.rows, self.rec = log, chan, rows, rec

    @property
    def nbytes(self) -> int:
        return self.rows.nbytes if self.rows is not None else len(self.rec)  # type: ignore[arg-type]


def _yaw_quat_xyzw(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(yaw / 2.0), np.cos(yaw / 2.0)])


class FlightLogWriter:
    """Write a flight log as a bare ``.mcap`` file. Use as a context manager.

    Parameters
    ----------
    path : target ``.mcap`` path (written atomically).
    metadata : ``str -> str`` items stored as the MCAP metadata record ``tunnelreport`` (preset, seed,
        effective config JSON, ...); ``version`` is added when absent.
    compression : ``"zstd"`` (default), ``"lz4"`` or ``"none"`` chunk compression.
    chunk_size : target uncompressed chunk size in bytes (mcap's default, 1 MiB).
    reorder_window_ns : how far (log time) a message may lag the newest message handed over and still
        be put in order; older ones are written anyway and counted in ``stats.late``.
    compress_images : encode images given as pixels as CompressedImage (JPEG for mono8/rgb8/bgr8, PNG
        for mono16) on ``/cameras/<name>/image_raw/compressed``; else raw sensor_msgs/Image.
    jpeg_quality : OpenCV JPEG quality (0-100).
    zstd_level : zstd level; 1 gives the same file size as 3 on flight logs (odometry 10.1 MB both,
        image log 188.8 vs 188.7 MB) at ~10 % less CPU (benchmarks/mcap_write.py).
    """

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, compression: str = "zstd",
                 *, chunk_size: int = 1 << 20, reorder_window_ns: int = 2 * _NS, compress_images: bool = True,
                 jpeg_quality: int = 90, zstd_level: int = 1) -> None:
        from tunnelreport import __version__
        from tunnelreport.atomic import atomic_path

        self.path = Path(path)
        self.compress_images = compress_images
        self.jpeg_quality = int(jpeg_quality)
        self.stats = WriteStats()
        self._window = int(reorder_window_ns)
        self._stack = contextlib.ExitStack()
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._tmp = tmp
        try:
            self._f = self._stack.enter_context(open(tmp, "wb"))  # noqa: SIM115 - closed by the ExitStack
            self._mcap = McapChunkWriter(self._f, compression=compression, chunk_size=chunk_size,
                                         zstd_level=zstd_level)
        except BaseException as e:
            self._stack.__exit__(type(e), e, e.__traceback__)  # removes the temporary file
            raise
        self._ts = C.typestore()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[int, int] = {}
        self._layouts: dict[tuple, Any] = {}
        self._pending: list[_Block] = []
        self._pending_bytes = 0
        self._newest = -(2**62)
        self._emitted_until = -(2**62)
        self._last_emit_at = -(2**62)
        self._closed = False
        md = {str(k): _as_str(k, v) for k, v in (metadata or {}).items()}
        md.setdefault("version", __version__)
        self._mcap.add_metadata("tunnelreport", md)

    # -- context manager ---------------------------------------------------------------------
    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort(exc_type, exc, tb)
        return False

    def close(self) -> None:
        """Write everything pending, the summary and footer, and rename onto the target path."""
        if self._closed:
            return
        try:
            self._emit(None)
            self._mcap.finish()
            # mkstemp creates 0600 files; a log is an ordinary output file (0666 minus the umask)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self._tmp, 0o666 & ~umask)
        except BaseException as e:
            self.abort(type(e), e, e.__traceback__)
            raise
        self._closed = True
        self._stack.close()

    def abort(self, exc_type=None, exc=None, tb=None) -> None:
        """Discard the log: close and remove the temporary file; the target path is not touched."""
        if self._closed:
            return
        self._closed = True
        self._stack.__exit__(exc_type or RuntimeError, exc or RuntimeError("log aborted"), tb)

    # -- registration --------------------------------------------------------------------------
    def _channel(self, topic: str, msgtype: str) -> int:
        got = self._channels.get(topic)
        if got is not None:
            if got[1] != msgtype:
                raise ValueError(f"topic {topic} already carries {got[1]}, cannot write {msgtype}")
            return got[0]
        sid = self._schemas.get(msgtype)
        if sid is None:
            sid = self._mcap.add_schema(msgtype, "ros2msg", C.msgdef(msgtype).encode())
            self._schemas[msgtype] = sid
        md = {"offered_qos_profiles": C.TF_STATIC_QOS_YAML} if topic == C.TF_STATIC else {}
        cid = self._mcap.add_channel(topic, "cdr", sid, md)
        if msgtype == C.T_COMPRESSED_IMAGE:
            self._mcap.incompressible.add(cid)
        self._channels[topic] = (cid, msgtype)
        self._seq[cid] = 0
        return cid

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """An MCAP metadata record; non-string values are stored as JSON text."""
        self._mcap.add_metadata(name, {str(k): _as_str(k, v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time_ns: int | None = None) -> None:
        """An MCAP attachment (e.g. ``ground_truth_defects.json``, ``tunnel.toml``)."""
        t = int(log_time_ns) if log_time_ns is not None else max(self._newest, 0)
        self._mcap.add_attachment(name, bytes(data), media_type, log_time=t, create_time=t)

    # -- pending buffer and merge --------------------------------------------------------------
    def _push(self, block: _Block) -> None:
        t_lo, t_hi = int(block.log[0]), int(block.log[-1])
        if t_lo < self._emitted_until:
            self.stats.late += int(np.count_nonzero(block.log < self._emitted_until))
        self._pending.append(block)
        self._pending_bytes += block.nbytes
        self._newest = max(self._newest, t_hi)
        # emit every quarter window of log time, or when the buffer grows large (256 MiB)
        if self._newest - self._last_emit_at >= self._window // 4 or self._pending_bytes > 1 << 28:
            self._last_emit_at = self._newest
            self._emit(None if self._pending_bytes > 1 << 28 else self._newest - self._window)

    def _emit(self, until_ns: int | None) -> None:
        """Merge-sort pending records with log time <= ``until_ns`` (all if None) into chunks."""
        if not self._pending:
            return
        out_blocks: list[tuple[_Block, int]] = []  # (block, number of leading records to emit)
        keep: list[_Block] = []
        for b in self._pending:
            k = len(b.log) if until_ns is None else int(np.searchsorted(b.log, until_ns, side="right"))
            if k:
                out_blocks.append((b, k))
            if k < len(b.log):
                keep.append(_Block(b.log[k:], b.chan, b.rows[k:]) if k else b)
        if not out_blocks:
            return
        logs = np.concatenate([b.log[:k] for b, k in out_blocks])
        sizes = np.concatenate([np.full(k, b.rows.shape[1] if b.rows is not None else len(b.rec))
                                for b, k in out_blocks])
        chans = np.concatenate([np.full(k, b.chan) for b, k in out_blocks])
        order = np.argsort(logs, kind="stable")
        sorted_sizes = sizes[order]
        dest = np.empty(len(order), dtype=np.int64)
        dest[order] = np.concatenate(([0], np.cumsum(sorted_sizes)[:-1]))
        blob = np.empty(int(sizes.sum()), dtype=np.uint8)
        if self._mcap.bytes_written + blob.size >= _NUMBA_MIN_BYTES:
            from tunnelreport.replay.kernels import scatter_rows
        else:  # small logs: do not load numba (~1.5 s per process, measured here)
            from tunnelreport.replay.kernels import scatter_rows_ref as scatter_rows
        i = 0
        for b, k in out_blocks:
            if b.rows is not None:
                scatter_rows(blob, b.rows[:k], dest[i:i + k])
            else:
                blob[dest[i]:dest[i] + len(b.rec)] = np.frombuffer(b.rec, dtype=np.uint8)
            i += k
        self._mcap.write_records(blob, logs[order], chans[order], sorted_sizes)
        self._emitted_until = max(self._emitted_until, int(logs.max()))
        self._pending = keep
        self._pending_bytes = sum(b.nbytes for b in keep)

    def flush(self, until_ns: int | None = None) -> None:
        """Write out pending messages up to log time ``until_ns`` (all when None)."""
        self._emit(until_ns)

    def _rows(self, topic: str, msgtype: str, rows: np.ndarray, log_ns: np.ndarray) -> None:
        """Fill record prefixes of pre-built ``(N, 31 + L)`` rows (sorted by ``log_ns``) and queue them."""
        n = len(log_ns)
        if n == 0:
            return
        cid = self._channel(topic, msgtype)
        s0 = self._seq[cid]
        self._seq[cid] = s0 + n
        seq = (np.arange(s0, s0 + n, dtype=np.int64) & 0xFFFFFFFF).astype(np.uint32)
        fill_message_prefix(rows, cid, seq, log_ns, log_ns)
        self._push(_Block(log_ns, cid, rows=rows))
        self.stats.messages += n
        self.stats.per_topic[topic] = self.stats.per_topic.get(topic, 0) + n

    def write_raw(self, topic: str, msgtype: str, cdr: bytes, log_time_ns: int) -> None:
        """Queue one already-serialised CDR message (publish time = log time)."""
        cid = self._channel(topic, msgtype)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        t = int(log_time_ns)
        if t < 0:
            raise ValueError(f"{topic}: log time must be >= 0 ns, got {t}")
        self._push(_Block(np.array([t], dtype=np.int64), cid, rec=message_record(cid, seq, t, t, bytes(cdr))))
        self.stats.messages += 1
        self.stats.per_topic[topic] = self.stats.per_topic.get(topic, 0) + 1

    def _serialize(self, topic: str, msgtype: str, obj: Any, log_time_ns: int) -> None:
        self.write_raw(topic, msgtype, self._ts.serialize_cdr(obj, msgtype), log_time_ns)

    # -- bulk paths ----------------------------------------------------------------------------
    @staticmethod
    def _order(stamps_ns: Any, log_times_ns: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        lg = st if log_times_ns is None else np.asarray(log_times_ns, dtype=np.int64).reshape(-1)
        if lg.shape != st.shape:
            raise ValueError("log_times_ns must have the same length as stamps_ns")
        if st.size and st.min() < 0:
            raise ValueError("stamps must be >= 0 ns")
        order = None if lg.size < 2 or np.all(lg[1:] >= lg[:-1]) else np.argsort(lg, kind="stable")
        return st, lg, order

    def write_odometry_batch(self, topic: str, stamps_ns: Any, positions: Any, quats_xyzw: Any,
                             lin_vel: Any, ang_vel: Any, frame_id: str = "odom",
                             child_frame_id: str = "base_link", log_times_ns: Any = None,
                             pose_covariance: Any = None, twist_covariance: Any = None) -> None:
        """N nav_msgs/Odometry messages encoded in bulk.

        Parameters
        ----------
        stamps_ns : (N,) int acquisition times (header.stamp; also the log time unless given).
        positions : (N, 3) m, child origin in ``frame_id``.
        quats_xyzw : (N, 4) child orientation in ``frame_id``.
        lin_vel, ang_vel : (N, 3) m/s and rad/s in the child frame.
        pose_covariance, twist_covariance : optional (36,) or (N, 36) row-major covariances.
        """
        st, lg, order = self._order(stamps_ns, log_times_ns)
        key = ("odom", frame_id, child_frame_id)
        lay = self._layouts.get(key) or self._layouts.setdefault(key, OdometryLayout(frame_id, child_frame_id))
        rows = lay.encode(st, positions, quats_xyzw, lin_vel, ang_vel, reserve=MESSAGE_RECORD_PREFIX,
                          pose_covariance=pose_covariance, twist_covariance=twist_covariance)
        if order is not None:
            rows, lg = rows[order], lg[order]
        self._rows(topic, C.T_ODOMETRY, rows, lg)

    def write_range_batch(self, topic: str, stamps_ns: Any, ranges_m: Any, min_range_m: float = 0.5,
                          max_range_m: float = 15.0, field_of_view_rad: float = 0.035,
                          frame_id: str = "rangefinder_link", radiation_type: int = C.RADIATION_INFRARED,
                          log_times_ns: Any = None) -> None:
        """N sensor_msgs/Range messages; ``ranges_m`` (N,) with +inf = no return, -inf = too close."""
        st, lg, order = self._order(stamps_ns, log_times_ns)
        key = ("range", frame_id, radiation_type)
        lay = self._layouts.get(key) or self._layouts.setdefault(key, RangeLayout(frame_id, radiation_type))
        rows = lay.encode(st, ranges_m, min_range_m, max_range_m, field_of_view_rad,
                          reserve=MESSAGE_RECORD_PREFIX)
        if order is not None:
            rows, lg = rows[order], lg[order]
        self._rows(topic, C.T_RANGE, rows, lg)

    def write_attitude_command_batch(self, topic: str, stamps_ns: Any, roll_rad: Any, pitch_rad: Any,
                                     yaw_rate_rad_s: Any, vertical_velocity_m_s: Any,
                                     frame_id: str = "base_link", log_times_ns: Any = None) -> None:
        """N tunnelreport_msgs/AttitudeCommand messages (each argument (N,))."""
        st, lg, order = self._order(stamps_ns, log_times_ns)
        key = ("cmd", frame_id)
        lay = self._layouts.get(key) or self._layouts.setdefault(key, AttitudeCommandLayout(frame_id))
        rows = lay.encode(st, roll_rad, pitch_rad, yaw_rate_rad_s, vertical_velocity_m_s,
                          reserve=MESSAGE_RECORD_PREFIX)
        if order is not None:
            rows, lg = rows[order], lg[order]
        self._rows(topic, C.T_ATTITUDE_COMMAND, rows, lg)

    # -- generic path --------------------------------------------------------------------------
    def write(self, msg: m.Message, log_time_ns: int | None = None) -> None:
        """Encode one internal message (tunnelreport.messages) on its topic."""
        lg = None if log_time_ns is None else [int(log_time_ns)]
        if isinstance(msg, m.Odometry):
            self.write_odometry_batch(msg.topic, [msg.stamp_ns], np.reshape(msg.position, (1, 3)),
                                      np.reshape(msg.quat_xyzw, (1, 4)), np.reshape(msg.linear_velocity, (1, 3)),
                                      np.reshape(msg.angular_velocity, (1, 3)), msg.frame_id,
                                      msg.child_frame_id, log_times_ns=lg)
        elif isinstance(msg, m.Range):
            self.write_range_batch(msg.topic, [msg.stamp_ns], [msg.range_m], msg.min_range_m, msg.max_range_m,
                                   msg.field_of_view_rad, msg.frame_id, log_times_ns=lg)
        elif isinstance(msg, m.AttitudeCommand):
            self.write_attitude_command_batch(msg.topic, [msg.stamp_ns], [msg.roll_rad], [msg.pitch_rad],
                                              [msg.yaw_rate_rad_s], [msg.vertical_velocity_m_s], log_times_ns=lg)
        elif isinstance(msg, m.Reference):
            # nav_msgs/Odometry: pose = reference position + yaw; twist.linear = reference velocity
            # expressed in odom (header.frame_id), not in the child frame (documented deviation).
            self.write_odometry_batch(msg.topic, [msg.stamp_ns], np.reshape(msg.position, (1, 3)),
                                      _yaw_quat_xyzw(msg.yaw_rad)[None], np.reshape(msg.velocity, (1, 3)),
                                      np.zeros((1, 3)), msg.frame_id, "reference", log_times_ns=lg)
        elif isinstance(msg, m.PointCloud):
            self._write_cloud(msg, lg)
        elif isinstance(msg, m.Image):
            self._write_image(msg, lg)
        elif isinstance(msg, m.CameraInfo):
            self._write_camera_info(msg, lg)
        elif isinstance(msg, m.TFMessage):
            self._write_tf(msg, lg)
        elif isinstance(msg, m.AprilTagDetection):
            self.write_apriltags([msg], log_time_ns)
        elif isinstance(msg, m.PlannerGoal):
            T = self._ts.types
            q = _yaw_quat_xyzw(msg.yaw_rad)
            obj = T["geometry_msgs/msg/PoseStamped"](header=self._header(msg.stamp_ns, msg.frame_id), pose=self._pose(
                msg.position, q))
            self._serialize(msg.topic, C.T_POSE_STAMPED, obj, lg[0] if lg else msg.stamp_ns)
        else:
            raise TypeError(f"FlightLogWriter.write: not an internal message: {type(msg).__name__}")

    def write_apriltags(self, detections: Sequence[m.AprilTagDetection], log_time_ns: int | None = None) -> None:
        """One AprilTagDetectionArray holding ``detections`` (same stamp, frame and topic)."""
        if not detections:
            return
        d0 = detections[0]
        T = self._ts.types
        dets = [T[C.T_APRILTAG](id=int(d.tag_id), size=float(d.size_m), pose=self._pose(d.position, d.quat_xyzw))
                for d in detections]
        obj = T[C.T_APRILTAG_ARRAY](header=self._header(d0.stamp_ns, d0.frame_id), detections=dets)
        self._serialize(d0.topic, C.T_APRILTAG_ARRAY, obj, d0.stamp_ns if log_time_ns is None else log_time_ns)

    # -- per-type encoders ---------------------------------------------------------------------
    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        T = self._ts.types
        s = int(stamp_ns)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s // _NS, nanosec=s % _NS),
                                        frame_id=frame_id)

    def _pose(self, position: Any, quat_xyzw: Any) -> Any:
        T = self._ts.types
        p = np.asarray(position, dtype=float).reshape(3)
        q = np.asarray(quat_xyzw, dtype=float).reshape(4)
        return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                           orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2],
                                                                                         w=q[3]))

    def _write_cloud(self, msg: m.PointCloud, lg: list[int] | None) -> None:
        T = self._ts.types
        pts = np.ascontiguousarray(msg.points, dtype="<f4").reshape(-1, 3)
        fields = [T["sensor_msgs/msg/PointField"](name=nm, offset=4 * i, datatype=C.POINTFIELD_FLOAT32, count=1)
                  for i, nm in enumerate("xyz")]
        obj = T[C.T_POINTCLOUD2](header=self._header(msg.stamp_ns, msg.frame_id), height=1, width=len(pts),
                                 fields=fields, is_bigendian=False, point_step=12, row_step=12 * len(pts),
                                 data=pts.view(np.uint8).reshape(-1), is_dense=bool(np.isfinite(pts).all()))
        self._serialize(msg.topic, C.T_POINTCLOUD2, obj, lg[0] if lg else msg.stamp_ns)

    def _write_image(self, msg: m.Image, lg: list[int] | None) -> None:
        T = self._ts.types
        frame = msg.frame_id or C.optical_frame(msg.camera)
        t = lg[0] if lg else msg.stamp_ns
        if msg.data is not None:
            fmt = msg.format or "jpeg"
            topic = msg.topic or C.camera_image_topic(msg.camera, compressed=True)
            obj = T[C.T_COMPRESSED_IMAGE](header=self._header(msg.stamp_ns, frame), format=fmt,
                                          data=np.frombuffer(msg.data, dtype=np.uint8))
            self._serialize(topic, C.T_COMPRESSED_IMAGE, obj, t)
            return
        if msg.pixels is None:
            raise ValueError(f"image {msg.camera}@{msg.stamp_ns}: neither pixels nor data set")
        px = np.ascontiguousarray(msg.pixels)
        enc = msg.encoding
        if self.compress_images:
            data, fmt = encode_image(px, enc, self.jpeg_quality)
            topic = msg.topic or C.camera_image_topic(msg.camera, compressed=True)
            obj = T[C.T_COMPRESSED_IMAGE](header=self._header(msg.stamp_ns, frame), format=fmt,
                                          data=np.frombuffer(data, dtype=np.uint8))
            self._serialize(topic, C.T_COMPRESSED_IMAGE, obj, t)
            return
        _check_pixels(px, enc)
        if px.dtype.itemsize > 1:
            px = px.astype(px.dtype.newbyteorder("<"), copy=False)
        topic = msg.topic or C.camera_image_topic(msg.camera, compressed=False)
        obj = T[C.T_IMAGE](header=self._header(msg.stamp_ns, frame), height=px.shape[0], width=px.shape[1],
                           encoding=enc, is_bigendian=0, step=px.strides[0],
                           data=px.view(np.uint8).reshape(-1))
        self._serialize(topic, C.T_IMAGE, obj, t)

    def _write_camera_info(self, msg: m.CameraInfo, lg: list[int] | None) -> None:
        T = self._ts.types
        K = np.asarray(msg.K, dtype=float).reshape(3, 3)
        P = np.zeros((3, 4))
        P[:, :3] = K  # monocular: P = [K | 0]
        obj = T[C.T_CAMERA_INFO](
            header=self._header(msg.stamp_ns, msg.frame_id or C.optical_frame(msg.camera)),
            height=int(msg.height), width=int(msg.width), distortion_model=msg.distortion_model,
            d=np.asarray(msg.D, dtype=float).reshape(-1), k=K.reshape(9), r=np.eye(3).reshape(9), p=P.reshape(12),
            binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        self._serialize(msg.topic or C.camera_info_topic(msg.camera), C.T_CAMERA_INFO, obj,
                        lg[0] if lg else msg.stamp_ns)

    def _write_tf(self, msg: m.TFMessage, lg: list[int] | None) -> None:
        T = self._ts.types
        tfs = []
        for tr in msg.transforms:
            t = np.asarray(tr.translation, dtype=float).reshape(3)
            q = np.asarray(tr.quat_xyzw, dtype=float).reshape(4)
            tfs.append(T["geometry_msgs/msg/TransformStamped"](
                header=self._header(tr.stamp_ns, tr.parent), child_frame_id=tr.child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))))
        topic = C.TF_STATIC if msg.static and msg.topic == C.TF else msg.topic
        if lg:
            t_log = lg[0]
        else:
            stamps = [tr.stamp_ns for tr in msg.transforms if tr.stamp_ns > 0]
            t_log = max(stamps) if stamps else max(self._newest, 0)
        self._serialize(topic, C.T_TF, T[C.T_TF](transforms=tfs), t_log)


def _as_str(key: Any, v: Any) -> str:
    if isinstance(v, str):
        return v
    try:
        return json.dumps(v, default=str)
    except (TypeError, ValueError) as e:
        raise ValueError(f"metadata {key!r}: cannot store {type(v).__name__}") from e


def _check_pixels(px: np.ndarray, encoding: str) -> None:
    want = {"mono8": (np.uint8, 2), "mono16": (np.uint16, 2), "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3)}
    if encoding not in want:
        raise ValueError(f"image encoding {encoding!r} not supported (mono8, mono16, rgb8, bgr8)")
    dt, nd = want[encoding]
    if px.dtype != dt or px.ndim != nd or (nd == 3 and px.shape[2] != 3):
        raise ValueError(f"image {encoding}: pixels dtype {px.dtype} shape {px.shape} do not match")


def encode_image(pixels: np.ndarray, encoding: str, jpeg_quality: int = 90) -> tuple[bytes, str]:
    """Compress pixels with OpenCV: JPEG for mono8/rgb8/bgr8, PNG for mono16. Returns (bytes, format)."""
    import cv2

    _check_pixels(pixels, encoding)
    if encoding == "mono16":
        ok, buf = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        fmt = "png"
    else:
        img = cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR) if encoding == "rgb8" else pixels
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        fmt = "jpeg"
    if not ok:
        raise ValueError(f"OpenCV could not encode a {encoding} image of shape {pixels.shape}")
    return buf.tobytes(), fmt
