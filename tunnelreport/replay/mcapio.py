"""Low-level MCAP I/O: a chunked writer that takes whole batches of message records as numpy byte
arrays, and a bounded-memory sequential record reader that reports where a file is damaged.

Why not ``mcap.writer.Writer.add_message``: it costs ~4 us per message in Python (measured 257k
msg/s with empty payloads, before any CDR encoding), which caps the simulator's bulk odometry path.
Here a chunk is assembled from pre-built message records with numpy; every other record (header,
schema, channel, metadata, attachment, chunk index, statistics, summary offsets, footer) is
serialised with the mcap library's own ``mcap.records`` classes, so the layout is the library's.
Files are checked with three independent readers in the tests (mcap, rosbags, Rerun).

Spec: https://mcap.dev/spec (records, chunk layout, summary section, footer CRC).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from io import BytesIO
from typing import BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "tunnelreport"
MESSAGE_RECORD_PREFIX = 31  # opcode u8, length u64, channel u16, sequence u32, log u64, publish u64
# Message record prefix as a packed structured dtype (the spec's field order).
_MSG_PREFIX_DTYPE = np.dtype({
    "names": ["op", "len", "chan", "seq", "log", "pub"],
    "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"],
    "offsets": [0, 1, 9, 11, 15, 23],
    "itemsize": MESSAGE_RECORD_PREFIX,
})
_FOOTER_LEN = 1 + 8 + 20  # opcode, length, summary_start u64, summary_offset_start u64, crc u32
# A chunk larger than this is treated as damage rather than allocated (sizes in headers are checked
# against the bytes present before allocating, DESIGN.md section 5).
MAX_CHUNK_UNCOMPRESSED = 1 << 30


def fill_message_prefix(rows: np.ndarray, channel_id: int, seq: np.ndarray, log_times: np.ndarray,
                        publish_times: np.ndarray) -> None:
    """Write MCAP message-record prefixes into the first 31 bytes of each ``(N, L)`` uint8 row."""
    n, L = rows.shape
    dt = np.dtype({"names": list(_MSG_PREFIX_DTYPE.names),
                   "formats": [_MSG_PREFIX_DTYPE.fields[k][0] for k in _MSG_PREFIX_DTYPE.names],
                   "offsets": [_MSG_PREFIX_DTYPE.fields[k][1] for k in _MSG_PREFIX_DTYPE.names],
                   "itemsize": L})
    v = rows.view(dt).reshape(n)
    v["op"] = Opcode.MESSAGE
    v["len"] = L - 9
    v["chan"] = channel_id
    v["seq"] = seq
    v["log"] = log_times
    v["pub"] = publish_times


def message_record(channel_id: int, seq: int, log_time: int, publish_time: int, payload: bytes) -> bytes:
    """One MCAP message record (prefix + payload)."""
    return struct.pack("<BQHIQQ", Opcode.MESSAGE, 22 + len(payload), channel_id, seq & 0xFFFFFFFF,
                       log_time, publish_time) + payload


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


class McapChunkWriter:
    """Writes an MCAP file (profile, chunked, indexed, with summary and CRCs) to a binary stream.

    Schemas and channels are written as top-level records in the data section when registered and
    repeated in the summary. Messages arrive as already-ordered batches of complete message records
    (:meth:`write_records`); chunks close when they exceed ``chunk_size`` bytes.
    """

    def __init__(self, stream: BinaryIO, compression: str = "zstd", chunk_size: int = 1 << 20,
                 profile: str = "ros2", zstd_level: int = 3) -> None:
        if compression not in ("zstd", "lz4", "none", ""):
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self._f = stream
        self._compression = "" if compression == "none" else compression
        if self._compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor(level=zstd_level).compress
        elif self._compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        self._chunk_size = int(chunk_size)
        self.incompressible: set[int] = set()  # channels of already-compressed payloads (JPEG, PNG)
        self._pos = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = {}
        self._n_messages = 0
        self._t_min: int | None = None
        self._t_max = 0
        # the chunk under construction
        self._parts: list[np.ndarray | bytes] = []
        self._part_bytes = 0
        self._c_log: list[np.ndarray] = []
        self._c_chan: list[np.ndarray] = []
        self._c_size: list[np.ndarray] = []
        self._write(MAGIC)
        rb = RecordBuilder()
        Header(profile=profile, library=LIBRARY).write(rb)
        self._write(rb.end())

    # -- plumbing ------------------------------------------------------------------------------
    def _write(self, b: bytes | memoryview) -> None:
        self._f.write(b)
        self._pos += len(b)

    @property
    def bytes_written(self) -> int:
        return self._pos + self._part_bytes

    def _emit(self, rec) -> None:
        rb = RecordBuilder()
        rec.write(rb)
        self._write(rb.end())

    # -- registration and top-level records ----------------------------------------------------
    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        s = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(s)
        self._emit(s)
        return s.id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int,
                    metadata: dict[str, str] | None = None) -> int:
        c = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                    schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(c)
        self._counts[c.id] = 0
        self._emit(c)
        return c.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rb = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(rb)
        b = rb.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(b), name=name))
        self._write(b)

    def add_attachment(self, name: str, data: bytes, media_type: str, log_time: int, create_time: int) -> None:
        rb = RecordBuilder()
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=bytes(data)).write(rb)
        b = rb.end()
        self._attachment_indexes.append(AttachmentIndex(
            offset=self._pos, length=len(b), create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))
        self._write(b)

    # -- messages ------------------------------------------------------------------------------
    def write_records(self, blob: np.ndarray | bytes, log_times: np.ndarray, channel_ids: np.ndarray,
                      sizes: np.ndarray) -> None:
        """Append ``len(sizes)`` complete message records stored back to back in ``blob``.

        ``log_times``/``channel_ids``/``sizes`` are per record, in the order of ``blob``.
        """
        n = len(sizes)
        if n == 0:
            return
        blob = np.frombuffer(blob, dtype=np.uint8) if isinstance(blob, bytes | bytearray) else blob
        log_times = np.asarray(log_times, dtype=np.int64)
        channel_ids = np.asarray(channel_ids, dtype=np.int64)
        sizes = np.asarray(sizes, dtype=np.int64)
        ends = np.cumsum(sizes)
        start = 0
        i = 0
        while i < n:
            room = self._chunk_size - self._part_bytes
            # messages [i, j) fit in the room; always take at least one
            j = int(np.searchsorted(ends, (ends[i - 1] if i else 0) + room, side="right"))
            j = min(max(j, i + 1), n)
            stop = int(ends[j - 1])
            self._parts.append(blob[start:stop])
            self._part_bytes += stop - start
            self._c_log.append(log_times[i:j])
            self._c_chan.append(channel_ids[i:j])
            self._c_size.append(sizes[i:j])
            start, i = stop, j
            if self._part_bytes >= self._chunk_size:
                self._finish_chunk()
        t0, t1 = int(log_times.min()), int(log_times.max())
        self._t_min = t0 if self._t_min is None else min(self._t_min, t0)
        self._t_max = max(self._t_max, t1)
        self._n_messages += n
        ids, cnt = np.unique(channel_ids, return_counts=True)
        for c, k in zip(ids.tolist(), cnt.tolist(), strict=True):
            self._counts[c] = self._counts.get(c, 0) + k

    def _finish_chunk(self) -> None:
        if not self._parts:
            return
        data = b"".join(p if isinstance(p, bytes) else p.data for p in self._parts)
        log = np.concatenate(self._c_log)
        chan = np.concatenate(self._c_chan)
        size = np.concatenate(self._c_size)
        self._parts, self._c_log, self._c_chan, self._c_size, self._part_bytes = [], [], [], [], 0
        crc = zlib.crc32(data)
        # A chunk that is mostly JPEG/PNG bytes is stored as is: zstd gains ~1-4 % on it at 2.5x the
        # CPU of the whole write path (benchmarks/mcap_write.py); the spec allows per-chunk compression.
        packed = sum(int(size[chan == c].sum()) for c in self.incompressible) if self.incompressible else 0
        cname_s = self._compression if packed < 0.9 * len(data) else ""
        comp = self._compress(data) if cname_s else data
        t0, t1 = int(log.min()), int(log.max())
        cname = cname_s.encode()
        body_head = struct.pack("<QQQI", t0, t1, len(data), crc) + struct.pack("<I", len(cname)) + cname
        head = struct.pack("<BQ", Opcode.CHUNK, len(body_head) + 8 + len(comp)) + body_head \
            + struct.pack("<Q", len(comp))
        chunk_start = self._pos
        self._write(head)
        self._write(comp)
        chunk_len = self._pos - chunk_start
        # message indexes: per channel, (log_time, offset into the uncompressed records)
        offs = np.concatenate(([0], np.cumsum(size)[:-1])).astype(np.uint64)
        mi_offsets: dict[int, int] = {}
        mi_start = self._pos
        for c in np.unique(chan).tolist():
            sel = chan == c
            pairs = np.empty((int(sel.sum()), 2), dtype="<u8")
            pairs[:, 0] = log[sel]
            pairs[:, 1] = offs[sel]
            body = struct.pack("<HI", c, pairs.nbytes) + pairs.tobytes()
            mi_offsets[c] = self._pos
            self._write(_record(Opcode.MESSAGE_INDEX, body))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=t0, message_end_time=t1, chunk_start_offset=chunk_start,
            chunk_length=chunk_len, message_index_offsets=mi_offsets,
            message_index_length=self._pos - mi_start, compression=cname_s,
            compressed_size=len(comp), uncompressed_size=len(data)))

    def flush(self) -> None:
        """Close the chunk under construction (if any) and flush the stream."""
        self._finish_chunk()
        self._f.flush()

    def finish(self) -> None:
        """Write the last chunk, the data end, the summary section and the footer."""
        self._finish_chunk()
        rb = RecordBuilder()
        DataEnd(data_section_crc=0).write(rb)
        self._write(rb.end())
        summary_start = self._pos
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, recs: list) -> None:
            if not recs:
                return
            g0 = sb.count
            for r in recs:
                r.write(sb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + g0,
                                         group_length=sb.count - g0))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._n_messages, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_min or 0, message_end_time=self._t_max,
            channel_message_counts=dict(self._counts))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        foot_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(foot_head, zlib.crc32(summary))
        self._write(summary)
        self._write(foot_head + struct.pack("<I", crc))
        self._write(MAGIC)
        self._f.flush()


# ---------------------------------------------------------------------------------------------
# Reading


class McapDamage(Exception):  # noqa: N818 - internal signal, converted to LogError by the reader
    """The file is truncated or corrupt at ``offset`` (byte offset of the first bad record)."""

    def __init__(self, offset: int, what: str) -> None:
        super().__init__(what)
        self.offset = offset
        self.what = what


@dataclass(frozen=True, slots=True)
class ChunkHeader:
    offset: int
    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data: bytes


def _parse(cls, body: bytes):
    return cls.read(ReadDataStream(BytesIO(body)))


def parse_chunk(offset: int, body: bytes) -> ChunkHeader:
    if len(body) < 32:
        raise McapDamage(offset, "chunk record too short")
    t0, t1, usize, crc, clen = struct.unpack_from("<QQQII", body, 0)
    p = 32 + clen
    if p + 8 > len(body):
        raise McapDamage(offset, "chunk record header corrupt")
    comp = body[32:p].decode("ascii", "replace")
    (rlen,) = struct.unpack_from("<Q", body, p)
    p += 8
    if p + rlen > len(body):
        raise McapDamage(offset, "chunk records exceed the chunk record")
    return ChunkHeader(offset, t0, t1, usize, crc, comp, body[p:p + rlen])


def decompress_chunk(ch: ChunkHeader) -> bytes:
    """Decompressed, CRC-checked records of a chunk; raises :class:`McapDamage` if they are bad."""
    if ch.uncompressed_size > MAX_CHUNK_UNCOMPRESSED:
        raise McapDamage(ch.offset, f"chunk declares {ch.uncompressed_size} bytes uncompressed (limit "
                         f"{MAX_CHUNK_UNCOMPRESSED})")
    try:
        if ch.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(ch.data, max_output_size=ch.uncompressed_size)
        elif ch.compression == "lz4":
            import lz4.frame

            d = lz4.frame.LZ4FrameDecompressor()
            data = d.decompress(ch.data, max_length=ch.uncompressed_size + 1)
        elif ch.compression == "":
            data = ch.data
        else:
            raise McapDamage(ch.offset, f"unsupported chunk compression {ch.compression!r}")
    except McapDamage:
        raise
    except Exception as e:  # noqa: BLE001 - any codec failure means the chunk is damaged
        raise McapDamage(ch.offset, f"chunk does not decompress: {e}") from None
    if len(data) != ch.uncompressed_size:
        raise McapDamage(ch.offset, "chunk decompressed size differs from its header")
    if ch.uncompressed_crc and zlib.crc32(data) != ch.uncompressed_crc:
        raise McapDamage(ch.offset, "chunk CRC mismatch")
    return data


def iter_chunk_records(ch: ChunkHeader, data: bytes) -> Iterator[tuple[int, memoryview]]:
    """(opcode, body) of the records inside decompressed chunk ``data``: the record-by-record reference of
    ``replay.kernels.chunk_records``, which the reader uses (tests/test_replay_roundtrip.py)."""
    mv = memoryview(data)
    n = len(mv)
    p = 0
    unpack = struct.unpack_from
    while p < n:
        if p + 9 > n:
            raise McapDamage(ch.offset, "record header cut inside chunk")
        op, length = unpack("<BQ", mv, p)
        p += 9
        if p + length > n:
            raise McapDamage(ch.offset, "record inside chunk runs past the chunk")
        yield op, mv[p:p + length]
        p += length


def read_footer(f: BinaryIO, size: int) -> tuple[int, int, int] | None:
    """(summary_start, summary_offset_start, summary_crc) when the file ends in a valid footer."""
    if size < 8 + 9 + _FOOTER_LEN + 8:
        return None
    f.seek(size - _FOOTER_LEN - 8)
    tail = f.read(_FOOTER_LEN + 8)
    if len(tail) != _FOOTER_LEN + 8 or tail[-8:] != MAGIC or tail[0] != Opcode.FOOTER:
        return None
    (length,) = struct.unpack_from("<Q", tail, 1)
    if length != 20:
        return None
    ss, sos, crc = struct.unpack_from("<QQI", tail, 9)
    if ss and not 8 <= ss <= size - _FOOTER_LEN - 8:
        return None
    return ss, sos, crc


class RecordScanner:
    """Sequential top-level record reader over an MCAP file with a byte-offset cursor.

    Each record's declared length is checked against the bytes left in the file before reading.
    Raises :class:`McapDamage` at the first record that is cut or malformed.
    """

    def __init__(self, f: BinaryIO, size: int, start: int = 0, stop: int | None = None) -> None:
        self.f = f
        self.size = size
        self.stop = size if stop is None else stop
        self.pos = start

    def check_magic(self) -> None:
        self.f.seek(0)
        if self.f.read(8) != MAGIC:
            raise McapDamage(0, "not an MCAP file (bad magic)")
        self.pos = 8

    def __iter__(self) -> Iterator[tuple[int, int, bytes]]:
        f = self.f
        f.seek(self.pos)
        while self.pos < self.stop:
            off = self.pos
            head = f.read(9)
            if len(head) < 9:
                raise McapDamage(off, "file ends inside a record header (truncated)")
            op, length = struct.unpack("<BQ", head)
            if length > self.stop - off - 9:
                raise McapDamage(off, f"record of {length} bytes runs past the end of the file (truncated)")
            body = f.read(length)
            if len(body) != length:
                raise McapDamage(off, "file ends inside a record (truncated)")
            self.pos = off + 9 + length
            yield off, op, body
            if op == Opcode.FOOTER:
                return
        if self.stop == self.size:
            raise McapDamage(self.pos, "file ends without a footer (truncated)")


@dataclass
class McapSummary:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics | None
    chunk_indexes: list[ChunkIndex]
    metadata_indexes: list[MetadataIndex]
    attachment_indexes: list[AttachmentIndex]


def read_summary(f: BinaryIO, size: int) -> McapSummary | None:
    """Parse the summary section when the file has a valid footer and a CRC-correct summary."""
    foot = read_footer(f, size)
    if foot is None or not foot[0]:
        return None
    ss, _, crc = foot
    footer_start = size - _FOOTER_LEN - 8
    f.seek(ss)
    summary = f.read(footer_start - ss)
    head = struct.pack("<BQQQ", Opcode.FOOTER, 20, ss, foot[1])
    if crc and zlib.crc32(head, zlib.crc32(summary)) != crc:
        return None
    out = McapSummary({}, {}, None, [], [], [])
    p = 0
    try:
        while p < len(summary):
            op, length = struct.unpack_from("<BQ", summary, p)
            body = summary[p + 9:p + 9 + length]
            if len(body) != length:
                return None
            p += 9 + length
            if op == Opcode.SCHEMA:
                s = _parse(Schema, body)
                out.schemas[s.id] = s
            elif op == Opcode.CHANNEL:
                c = _parse(Channel, body)
                out.channels[c.id] = c
            elif op == Opcode.STATISTICS:
                out.statistics = _parse(Statistics, body)
            elif op == Opcode.CHUNK_INDEX:
                out.chunk_indexes.append(_parse(ChunkIndex, body))
            elif op == Opcode.METADATA_INDEX:
                out.metadata_indexes.append(_parse(MetadataIndex, body))
            elif op == Opcode.ATTACHMENT_INDEX:
                out.attachment_indexes.append(_parse(AttachmentIndex, body))
    except (struct.error, UnicodeDecodeError, ValueError, EOFError):
        return None
    except Exception:  # noqa: BLE001 - mcap's EndOfFile and friends: treat as no usable summary
        return None
    return out


def parse_record(op: int, body: bytes):
    """Parse a top-level non-chunk record with the mcap library (Schema, Channel, Metadata, ...)."""
    cls = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata,
           Opcode.ATTACHMENT: Attachment, Opcode.FOOTER: Footer}.get(op)
    return None if cls is None else _parse(cls, body)
